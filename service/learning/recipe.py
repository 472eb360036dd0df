"""Tokyo Drift training data: the paper's recipe plus the domain randomisation an instrument needs.

One sample is a pair of frames and the DM change between them (the paper, "Model training"):

1. an initial error ``e1`` over the corrected modes (random direction, rms drawn from
   ``initial_rms_rad``, a fraction ``small_error_fraction`` log-uniform in ``small_rms_rad`` so
   the converged regime is well sampled);
2. the actuation an imperfect loop would make: the true correction ``-e1`` times a gain drawn
   in ``gain_range`` (over-correction included), plus an independent error; a fraction
   ``probe_fraction`` of the samples instead get a small random probe (the first step of a loop);
3. each mode's actuation sign flipped with probability ``sign_flip_probability``, so the
   network cannot copy signs from its input and the sign targets are balanced;
4. the current error ``e2 = e1 + actuation + jitter``; the target is ``e2``.

Domain randomisation (each a parameter; zero turns it off): static higher-order aberration
outside the corrected modes (Noll ``higher_order_noll``) present in both frames and a varying
part in the current frame only; pointing jitter (tip/tilt change not in the actuation);
photon, read and background noise over a range of flux, with a flux calibration error and
saturation at a full well;
bandwidth; Lyot-stop shifts and rotations and pupil shifts. A fraction ``ideal_fraction`` of the
samples gets none of it (the nominal instrument: noise-free, monochromatic, aligned, no higher
orders, no jitter), so that a randomised network still sees the unperturbed instrument often;
the ``mixed`` recipe of ``lowfc.learning.workflow`` is the randomised one with a quarter ideal.

On-policy data (``Generator.closed_loop_sample``): the same instruments and initial errors, but the
pairs are the steps of closed loops that a trained model steers (its estimate times a loop gain
is the next DM change), so that fine-tuning sees the states where that model's loop stalls.

Frames are stored as log10 of the pixel power over the unocculted, unaberrated peak (floored at
``log_floor``): the network's normalisation (``network.InputNormalisation``) maps them linearly.
Pure computation: ``lowfc.learning.dataset`` writes the shards.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["DataRecipe", "SampleBatch", "Generator"]

Range = tuple[float, float]


def _ordered(name: str, r: Range, lo: float | None = 0.0) -> None:
    if r[0] > r[1]:
        raise ValueError(f"{name}: the range ({r[0]}, {r[1]}) is reversed")
    if lo is not None and r[0] < lo:
        raise ValueError(f"{name}: the range starts at {r[0]}, below {lo}")


class DataRecipe(BaseModel):
    """Parameters of the training-data generator (saved beside the data and in the model card)."""

    model_config = ConfigDict(extra="forbid")

    initial_rms_rad: Range = Field((0.0, 3.8), description="uniform range of the initial error rms (rad)")
    small_error_fraction: float = Field(0.25, ge=0, le=1, description="samples with a log-uniform small error")
    small_rms_rad: Range = Field((0.005, 0.5), description="log-uniform range of the small errors (rad)")
    max_current_rms_rad: float = Field(4.5, gt=0, description="samples whose current error exceeds it are scaled down")
    gain_range: Range = Field((0.01, 1.99), description="gain of the imperfect correction")
    actuation_error_fraction: float = Field(0.3, ge=0, description="max independent actuation error, x initial rms")
    actuation_error_rms_rad: float = Field(0.05, ge=0, description="max independent actuation error, absolute (rad)")
    sparse_fraction: float = Field(0.0, ge=0, le=1, description="samples whose initial error lies in a few modes "
                                                                "only (a drift of one mode), not spread over all")
    sparse_max_modes: int = Field(3, ge=1, description="a sparse error's modes: 1 to this many, drawn at random")
    probe_fraction: float = Field(0.1, ge=0, le=1, description="samples whose actuation is a small probe")
    probe_rms_rad: Range = Field((0.02, 0.15), description="rms range of the probes (rad)")
    sign_flip_probability: float = Field(0.5, ge=0, le=1, description="per-mode actuation sign flip")
    jitter_rms_rad: float = Field(0.0, ge=0, description="max tip/tilt change between the frames (rad rms)")
    higher_order_rms_rad: Range = Field((0.0, 0.0), description="static rms outside the corrected modes (rad)")
    higher_order_varying_rms_rad: float = Field(0.0, ge=0, description="max varying part, current frame (rad)")
    higher_order_noll: tuple[int, int] = Field((22, 45), description="Noll range of the higher orders")
    noise_free_fraction: float = Field(1.0, ge=0, le=1, description="samples rendered without detector noise")
    photons_per_frame: Range = Field((1e5, 1e9), description="log-uniform photon range of the noisy samples")
    read_noise_e: Range = Field((0.0, 20.0), description="read-noise range (e- rms)")
    background_e_per_px: Range = Field((0.0, 10.0), description="background range (e-/px, subtracted)")
    flux_error: float = Field(0.0, ge=0, lt=1, description="max relative flux calibration error")
    full_well_e: float | None = Field(None, gt=0, description="pixels clip here (saturation); None: never")
    bandwidths: tuple[float, ...] = Field((0.0,), description="fractional bandwidths drawn from (0: monochromatic)")
    bandwidth_probabilities: tuple[float, ...] | None = Field(None, description="their probabilities (None: equal)")
    bandwidth_wavelengths: int = Field(3, ge=2, description="wavelengths of a polychromatic sample")
    lyot_shift_fraction: float = Field(0.0, ge=0, lt=0.2, description="max Lyot-stop shift per axis (fraction of D)")
    lyot_rotation_deg: float = Field(0.0, ge=0, description="max Lyot-stop rotation (deg)")
    pupil_shift_fraction: float = Field(0.0, ge=0, lt=0.2, description="max pupil shift per axis (fraction of D)")
    misaligned_fraction: float = Field(0.0, ge=0, le=1, description="samples with a misaligned stop and pupil")
    misalignment_bank: int = Field(64, ge=1, description="misaligned stops/pupils drawn per shard")
    ideal_fraction: float = Field(0.0, ge=0, le=1, description="samples with none of the randomisation")
    log_floor: float = Field(1e-7, gt=0, lt=1e-2, description="floor of the stored contrast")

    @model_validator(mode="after")
    def _check(self):
        _ordered("initial_rms_rad", self.initial_rms_rad)
        _ordered("small_rms_rad", self.small_rms_rad)
        if self.small_rms_rad[0] <= 0:
            raise ValueError("small_rms_rad must start above 0 (log-uniform)")
        _ordered("gain_range", self.gain_range)
        _ordered("probe_rms_rad", self.probe_rms_rad)
        _ordered("higher_order_rms_rad", self.higher_order_rms_rad)
        _ordered("photons_per_frame", self.photons_per_frame)
        if self.photons_per_frame[0] <= 0:
            raise ValueError("photons_per_frame must start above 0 (log-uniform)")
        _ordered("read_noise_e", self.read_noise_e)
        _ordered("background_e_per_px", self.background_e_per_px)
        if self.higher_order_noll[0] > self.higher_order_noll[1]:
            raise ValueError("higher_order_noll: the range is reversed")
        if any(b < 0 or b >= 1 for b in self.bandwidths) or not self.bandwidths:
            raise ValueError("bandwidths: fractions in [0, 1), at least one")
        if self.bandwidth_probabilities is not None:
            p = self.bandwidth_probabilities
            if len(p) != len(self.bandwidths) or any(x < 0 for x in p) or abs(sum(p) - 1) > 1e-6:
                raise ValueError("bandwidth_probabilities: one non-negative probability per bandwidth, summing to 1")
        if self.ideal_fraction > 0 and 0.0 not in self.bandwidths:
            raise ValueError("ideal_fraction needs 0.0 (monochromatic) among the bandwidths")
        return self

    @classmethod
    def mixed(cls, **overrides) -> "DataRecipe":
        """The randomised recipe with a quarter of the samples ideal (the unperturbed instrument)."""
        return cls.randomised(**{"ideal_fraction": 0.25, **overrides})

    @classmethod
    def randomised(cls, **overrides) -> "DataRecipe":
        """The domain randomisation of the shipped models (a real instrument, not the ideal case)."""
        base = dict(jitter_rms_rad=0.02, higher_order_rms_rad=(0.0, 0.3), higher_order_varying_rms_rad=0.03,
                    noise_free_fraction=0.3, photons_per_frame=(3e5, 3e9), flux_error=0.2, full_well_e=1e5,
                    bandwidths=(0.0, 0.1, 0.15), bandwidth_probabilities=(0.6, 0.2, 0.2),
                    lyot_shift_fraction=0.03, lyot_rotation_deg=2.0, pupil_shift_fraction=0.01,
                    misaligned_fraction=0.5)
        base.update(overrides)
        return cls(**base)


@dataclass
class SampleBatch:
    """A batch of training pairs (numpy), what a shard file holds.

    ``log_contrast`` (N, 2, ny, nx) float16: channel 0 the current frame, channel 1 the previous.
    ``actuation_rad`` (N, M): the DM change from the previous frame to the current one.
    ``target_rad`` (N, M): the error in the current frame over the corrected modes.
    The rest records what each sample was drawn with (the recipe's statistics are checked on it).
    """

    log_contrast: np.ndarray
    actuation_rad: np.ndarray
    target_rad: np.ndarray
    initial_rad: np.ndarray
    gain: np.ndarray
    probe: np.ndarray
    photons: np.ndarray  # 0: noise-free
    higher_order_rms_rad: np.ndarray
    bandwidth: np.ndarray
    misaligned: np.ndarray
    # (N, K) float32: the current frame's coefficients (rad) of the recipe's K higher-order modes, static
    # plus varying (K = 0 without higher orders): the aberration the frame holds outside the corrected modes.
    higher_order_rad: np.ndarray

    def arrays(self) -> dict:
        return dict(self.__dict__)


def _random_directions(rng: np.random.Generator, n: int, m: int, rms: np.ndarray) -> np.ndarray:
    c = rng.normal(size=(n, m))
    return c * (rms / np.maximum(np.linalg.norm(c, axis=1), 1e-300))[:, None]


def _sparse(e: np.ndarray, which: np.ndarray, rng: np.random.Generator, k_max: int, rms: np.ndarray) -> np.ndarray:
    """``e`` with the rows ``which`` redrawn in 1 to ``k_max`` random modes only, at the same rms."""
    out = e.copy()
    n, m = e.shape
    for i in np.flatnonzero(which):
        modes = rng.choice(m, size=int(rng.integers(1, k_max + 1)), replace=False)
        c = np.zeros(m)
        c[modes] = rng.normal(size=modes.size)
        out[i] = c * (rms[i] / max(np.linalg.norm(c), 1e-300))
    return out


def _log_uniform(rng: np.random.Generator, r: Range, n: int) -> np.ndarray:
    return np.exp(rng.uniform(np.log(r[0]), np.log(r[1]), n))


class Generator:
    """Draws samples of a recipe for one instrument (an ``Instrument``; its detector is not used).

    Built once per process (the propagators of the bandwidths); ``sample(n, rng)`` draws from
    the generator it is given, misaligned stops and pupils included, so a shard depends on its
    seed only.
    """

    def __init__(self, instrument, recipe: DataRecipe):
        from ..optics.propagator import BatchedPropagator
        from ..optics.system import band_wavelengths
        from ..optics.zernike import make_zernike_modes

        self.instrument, self.recipe = instrument, recipe
        self.policy = None  # closed_loop_sample's steering function, when a dataset has one
        sysm = instrument.system
        self.num_modes = instrument.num_modes
        self.peak = instrument.unocculted_peak
        lo, hi = recipe.higher_order_noll
        first = instrument.first_noll
        if lo < first + self.num_modes:
            raise ValueError(f"higher_order_noll starts at {lo}, inside the corrected modes (Noll {first}.."
                             f"{first + self.num_modes - 1})")
        if recipe.higher_order_rms_rad[1] > 0 or recipe.higher_order_varying_rms_rad > 0:
            # Orthonormal to the corrected modes: one basis from the first corrected mode up.
            allm = make_zernike_modes(hi - first + 1, sysm.pupil_grid, first)
            self.higher = torch.as_tensor(allm[lo - first:], dtype=torch.float32)
        else:
            self.higher = None
        self.propagators = {}
        for bw in recipe.bandwidths:
            if bw == 0 and len(sysm.wavelengths) == 1:
                self.propagators[bw] = instrument.propagator
            else:
                wl, w = band_wavelengths(bw, recipe.bandwidth_wavelengths if bw > 0 else 1)
                self.propagators[bw] = BatchedPropagator(dataclasses.replace(sysm, wavelengths=wl, weights=w))
        n = sysm.num_pupil_px
        self._nominal_pupil = torch.as_tensor(np.asarray(sysm.pupil_field).reshape(n, n), dtype=torch.float32)
        self._nominal_stop = (None if sysm.lyot_stop is None else
                              torch.as_tensor(np.asarray(sysm.lyot_stop).reshape(n, n), dtype=torch.float32))

    def _misalignment_bank(self, rng: np.random.Generator):
        """Shifted and rotated copies of the Lyot stop and the pupil (linear interpolation)."""
        from scipy import ndimage

        r, sysm = self.recipe, self.instrument.system
        n = sysm.num_pupil_px
        amp = np.asarray(sysm.pupil_field, dtype=np.float64).reshape(n, n)
        stop = None if sysm.lyot_stop is None else np.asarray(sysm.lyot_stop, dtype=np.float64).reshape(n, n)
        stops, pupils = [], []
        for _ in range(r.misalignment_bank):
            dy, dx = rng.uniform(-1, 1, 2) * r.lyot_shift_fraction * n
            rot = rng.uniform(-1, 1) * r.lyot_rotation_deg
            if stop is not None:
                s = ndimage.rotate(stop, rot, reshape=False, order=1, mode="constant") if rot else stop
                stops.append(np.clip(ndimage.shift(s, (dy, dx), order=1, mode="constant"), 0, 1))
            py, px = rng.uniform(-1, 1, 2) * r.pupil_shift_fraction * n
            pupils.append(np.clip(ndimage.shift(amp, (py, px), order=1, mode="constant"), 0, None))
        as_t = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32)  # noqa: E731
        return (as_t(stops) if stops else None), as_t(pupils)

    def draw_errors(self, n: int, rng: np.random.Generator) -> dict:
        """The modal part of n samples (no rendering): initial error, actuation, current error, and
        which samples are ideal (a recipe with no ideal fraction draws nothing for it)."""
        r, m = self.recipe, self.num_modes
        ideal = rng.random(n) < r.ideal_fraction if r.ideal_fraction > 0 else np.zeros(n, bool)
        small = rng.random(n) < r.small_error_fraction
        rms = np.where(small, _log_uniform(rng, r.small_rms_rad, n), rng.uniform(*r.initial_rms_rad, n))
        e1 = _random_directions(rng, n, m, rms)
        if r.sparse_fraction > 0:  # drawn only then: a recipe without it makes the samples it made before
            e1 = _sparse(e1, rng.random(n) < r.sparse_fraction, rng, min(r.sparse_max_modes, m), rms)
        gain = rng.uniform(*r.gain_range, n)
        err_rms = rng.uniform(0, 1, n) * (r.actuation_error_fraction * rms + r.actuation_error_rms_rad)
        act = -gain[:, None] * e1 + _random_directions(rng, n, m, err_rms)
        probe = rng.random(n) < r.probe_fraction
        if probe.any():
            act[probe] = _random_directions(rng, int(probe.sum()), m, rng.uniform(*r.probe_rms_rad, int(probe.sum())))
            gain[probe] = 0.0
        act *= np.where(rng.random((n, m)) < r.sign_flip_probability, -1.0, 1.0)
        jitter = np.zeros((n, m))
        if r.jitter_rms_rad > 0:
            k = min(2, m)  # Noll 2 and 3 when the modes start at tip
            jitter[:, :k] = _random_directions(rng, n, k, rng.uniform(0, r.jitter_rms_rad, n))
            jitter[ideal] = 0.0
        e2 = e1 + act + jitter
        scale = np.minimum(1.0, r.max_current_rms_rad / np.maximum(np.linalg.norm(e2, axis=1), 1e-300))
        e1, act, e2 = e1 * scale[:, None], act * scale[:, None], e2 * scale[:, None]
        return {"initial_rad": e1, "actuation_rad": act, "target_rad": e2, "gain": gain, "probe": probe,
                "ideal": ideal}

    def _noisy(self, power: torch.Tensor, photons: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        r = self.recipe
        n = power.shape[0]
        read = torch.as_tensor(rng.uniform(*r.read_noise_e, n), dtype=torch.float32).view(-1, 1, 1)
        bg = torch.as_tensor(rng.uniform(*r.background_e_per_px, n), dtype=torch.float32).view(-1, 1, 1)
        ph = torch.as_tensor(photons, dtype=torch.float32).view(-1, 1, 1)
        flux = torch.as_tensor(1 + rng.uniform(-1, 1, n) * r.flux_error, dtype=torch.float32).view(-1, 1, 1)
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        electrons = torch.poisson(power.clamp_min(0) * ph * flux + bg, generator=gen)
        electrons = electrons + read * torch.randn(power.shape, generator=gen)
        if r.full_well_e is not None:
            electrons = electrons.clamp(max=r.full_well_e)
        return (electrons - bg) / ph  # calibrated with the nominal flux: the flux error stays

    @property
    def num_higher_orders(self) -> int:
        return 0 if self.higher is None else int(self.higher.shape[0])

    def _higher_orders(self, n: int, ideal: np.ndarray, rng: np.random.Generator):
        """(static rms, max varying rms, static coefficients (n, K) rad) of n samples."""
        r, k = self.recipe, self.num_higher_orders
        if self.higher is None:
            return np.zeros(n), np.zeros(n), np.zeros((n, 0))
        ho_rms = np.where(ideal, 0.0, rng.uniform(*r.higher_order_rms_rad, n))
        vary_rms = np.where(ideal, 0.0, rng.uniform(0, r.higher_order_varying_rms_rad, n))
        return ho_rms, vary_rms, _random_directions(rng, n, k, ho_rms)

    def _varying(self, vary_rms: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One frame's varying higher-order coefficients (n, K) rad (rms up to ``vary_rms`` each)."""
        return _random_directions(rng, vary_rms.shape[0], self.num_higher_orders, vary_rms)

    def _higher_order_phases(self, coefficients: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(coefficients, dtype=torch.float32) @ self.higher

    def _optics(self, n: int, ideal: np.ndarray, rng: np.random.Generator) -> dict:
        """Each sample's bandwidth and (mis)aligned pupil and Lyot stop."""
        r = self.recipe
        bw_idx = rng.choice(len(r.bandwidths), size=n, p=r.bandwidth_probabilities)
        if ideal.any():
            bw_idx = np.where(ideal, r.bandwidths.index(0.0), bw_idx)
        misaligned = (rng.random(n) < r.misaligned_fraction) & ~ideal
        stops = pupils = None
        if misaligned.any():
            bank_stops, bank_pupils = self._misalignment_bank(rng)
            pick = torch.as_tensor(rng.integers(0, bank_pupils.shape[0], n))
            which = torch.as_tensor(misaligned).view(-1, 1, 1)
            pupils = torch.where(which, bank_pupils[pick], self._nominal_pupil)
            if bank_stops is not None:
                stops = torch.where(which, bank_stops[pick], self._nominal_stop)
        return {"bw_idx": bw_idx, "bandwidth": np.asarray(r.bandwidths)[bw_idx], "misaligned": misaligned,
                "pupils": pupils, "stops": stops}

    def _render(self, phases: torch.Tensor, optics: dict) -> torch.Tensor:
        """Noise-free frames (n, ny, nx) of pupil phases, each with its sample's optics."""
        ny, nx = self.instrument.frame_shape
        power = torch.empty((phases.shape[0], ny, nx), dtype=torch.float32)
        pupils, stops = optics["pupils"], optics["stops"]
        for b, bw in enumerate(self.recipe.bandwidths):
            sel = np.flatnonzero(optics["bw_idx"] == b)
            if sel.size == 0:
                continue
            idx = torch.as_tensor(sel)
            power[idx] = self.propagators[bw].images(phases[idx], True, None if pupils is None else pupils[idx],
                                                     None if stops is None else stops[idx])
        return power

    def _noise_plan(self, n: int, ideal: np.ndarray, rng: np.random.Generator):
        """(noisy, photons): which samples get detector noise, at what flux (0: noise-free)."""
        r = self.recipe
        noisy = (rng.random(n) >= r.noise_free_fraction) & ~ideal
        return noisy, np.where(noisy, _log_uniform(rng, r.photons_per_frame, n), 0.0)

    def _apply_noise(self, power: torch.Tensor, noisy: np.ndarray, photons: np.ndarray,
                     rng: np.random.Generator) -> None:
        """Detector noise on one frame of the noisy samples, in place."""
        if noisy.any():
            sel = np.flatnonzero(noisy)
            idx = torch.as_tensor(sel)
            power[idx] = self._noisy(power[idx], photons[sel], rng)

    def _log_contrast(self, power: torch.Tensor) -> np.ndarray:
        return torch.log10(torch.clamp(power / self.peak, min=self.recipe.log_floor)).to(torch.float16).numpy()

    def sample(self, n: int, rng: np.random.Generator) -> SampleBatch:
        """Draw and render n training pairs."""
        inst = self.instrument
        d = self.draw_errors(n, rng)
        phases = [inst.phases(d["target_rad"], include_extra=False), inst.phases(d["initial_rad"], include_extra=False)]
        ideal = d["ideal"]
        ho_rms, vary_rms, static = self._higher_orders(n, ideal, rng)
        current_ho = static
        if self.higher is not None:
            varying = self._varying(vary_rms, rng)
            static_phases = self._higher_order_phases(static)
            phases = [phases[0] + static_phases + self._higher_order_phases(varying), phases[1] + static_phases]
            current_ho = static + varying
        optics = self._optics(n, ideal, rng)
        power = torch.stack([self._render(phases[ch], optics) for ch in range(2)], dim=1)
        noisy, photons = self._noise_plan(n, ideal, rng)
        for ch in range(2):
            frame = power[:, ch].clone()
            self._apply_noise(frame, noisy, photons, rng)
            power[:, ch] = frame
        return SampleBatch(self._log_contrast(power), d["actuation_rad"].astype(np.float32),
                           d["target_rad"].astype(np.float32), d["initial_rad"].astype(np.float32),
                           d["gain"].astype(np.float32), d["probe"], photons.astype(np.float64),
                           ho_rms.astype(np.float32), optics["bandwidth"].astype(np.float32), optics["misaligned"],
                           current_ho.astype(np.float32))

    def closed_loop_sample(self, loops: int, steps: int, policy, gain_range: Range,
                           rng: np.random.Generator) -> SampleBatch:
        """``loops * steps`` pairs drawn along closed loops steered by ``policy`` (on-policy data).

        A network trained on random pairs meets other states in its own loop: the loop removes
        what it sees and keeps what it does not, so with higher orders or few photons it stalls on
        residuals its training rarely showed. Here each loop starts from an initial error of the
        recipe, with one instrument (static higher orders, optics, flux) drawn by the recipe for
        the whole loop; its first DM change is a probe (``probe_rms_rad``), every later one
        ``-gain * policy(frame, previous frame, change)`` with a gain drawn in ``gain_range`` per
        loop; jitter and the varying higher orders change every frame, and so does the detector
        noise. Each step is a sample: the frame and the one before it, the change between them
        and the error in the frame (``initial_rad`` the error in the previous one). ``policy``
        maps (current power, previous power, change) batches to estimates (loops, modes), rad.
        """
        r, inst, m = self.recipe, self.instrument, self.num_modes
        ideal = rng.random(loops) < r.ideal_fraction if r.ideal_fraction > 0 else np.zeros(loops, bool)
        small = rng.random(loops) < r.small_error_fraction
        rms = np.where(small, _log_uniform(rng, r.small_rms_rad, loops), rng.uniform(*r.initial_rms_rad, loops))
        error = _random_directions(rng, loops, m, rms)
        ho_rms, vary_rms, static = self._higher_orders(loops, ideal, rng)
        static_phases = None if self.higher is None else self._higher_order_phases(static)
        optics = self._optics(loops, ideal, rng)
        noisy, photons = self._noise_plan(loops, ideal, rng)
        gain = rng.uniform(*gain_range, loops)
        change = _random_directions(rng, loops, m, rng.uniform(*r.probe_rms_rad, loops))
        jitter_max = np.where(ideal, 0.0, r.jitter_rms_rad)

        def frame(err: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
            """A frame of the loops' errors, and its higher-order coefficients."""
            ph, ho = inst.phases(err, include_extra=False), static
            if self.higher is not None:
                varying = self._varying(vary_rms, rng)
                ph, ho = ph + static_phases + self._higher_order_phases(varying), static + varying
            power = self._render(ph, optics)
            self._apply_noise(power, noisy, photons, rng)
            return power, ho

        previous, _ = frame(error)
        parts = []
        for k in range(steps):
            jitter = np.zeros((loops, m))
            if r.jitter_rms_rad > 0:
                kk = min(2, m)
                jitter[:, :kk] = _random_directions(rng, loops, kk, rng.uniform(0, 1, loops) * jitter_max)
            before, error = error, error + change + jitter
            current, ho = frame(error)
            parts.append((self._log_contrast(torch.stack([current, previous], dim=1)), change.astype(np.float32),
                          error.astype(np.float32), before.astype(np.float32),
                          np.full(loops, 0.0 if k == 0 else 1.0, np.float32) * gain.astype(np.float32),
                          np.full(loops, k == 0), ho.astype(np.float32)))
            change = -gain[:, None] * np.asarray(policy(current, previous, change), dtype=np.float64)
            previous = current
        *cat, ho = [np.concatenate(x) for x in zip(*parts)]
        rep = lambda a: np.tile(a, steps)  # noqa: E731  (the per-loop draws of each step's samples)
        return SampleBatch(*cat, rep(photons.astype(np.float64)), rep(ho_rms.astype(np.float32)),
                           rep(optics["bandwidth"].astype(np.float32)), rep(optics["misaligned"]), ho)
