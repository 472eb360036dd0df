"""A model-based sequential phase-diversity estimator, for any coronagraph (the vortex included).

It fits the modal coefficients c directly to the two most recent frames, the current one and
the previous one taken with the known DM change between them, through the instrument's own
optical model: no training and no symmetry assumption.

The model. For a scalar coronagraph the camera field is linear in the pupil field, so the
whole instrument (pupil, focal-plane mask, Lyot stop, camera) is one matrix P from the pupil
samples to the camera pixels, and a frame is ``|P (A exp(i Z c))|^2`` (Z the modes on the
pupil samples, A the pupil amplitude folded into P). P is built once by propagating each
pupil sample through the batched propagator, and kept as its low-rank factors U Wh (a camera
of F lambda/D behind a stop of area S D^2 has about F^2 S degrees of freedom: a few hundred for
a 64 x 64 frame), exact to ``rtol`` of the largest singular value. A vector vortex is two
such channels (charges +l and -l) plus its unconverted leak; a band is one channel per
wavelength (``polychromatic``), the phase scaled by lambda_0 / lambda.

The fit. Damped Gauss-Newton (Levenberg-Marquardt) on the noise-weighted misfit of both frames,
sum_j sum_p w_jp (p_jp - I_j(c + o_j))^2, with o_current = 0 and o_previous = -(DM change)
(residual = aberration + command). Weights are Poisson with a read-noise and model-error
floor: w = 1 / (p / N + sigma_read^2 / N^2 + (model_error * peak)^2). The analytic Jacobian,
dI/dc_k = 2 Re(conj(E) P (i Z_k A exp(i Z c))), is the expensive part (one product per mode);
the time per frame is bounded by a fixed budget: ``jacobians`` Jacobian evaluations of the
current frame, each followed by up to ``chord_steps`` damped steps that re-evaluate the misfit
but keep the Jacobian (a chord method). The previous frame's Jacobian is the one computed when
that frame was the current one (kept per stream), so a frame costs one Jacobian in a loop.

The start. The best, by the two-frame misfit, of: the previous estimate propagated through the
last DM change (c_prev + change), zero, any seeds given (Tokyo Drift's estimate in the hybrid),
the ``seeder``'s estimate of the same two frames, and, with no propagated estimate, the twins
of the seeds (even modes' signs flipped: the image of a point-symmetric system cannot tell
phi(r) from -phi(-r); the previous frame can). On an amplitude coronagraph (a classical Lyot, or
none) the seeder is 2F2F by default (``seed_with='auto'``): its sign equation is the F&F-style
sign choice of the even modes, which the frames alone leave ambiguous; a phase mask (the
vortex) has none. The least misfit at the start is not always the least at the end: when the
best start ends in a fit that explains nothing (reduced chi-square above ``hold_chi2``), the
runner-up is refined too, on a budget of its own, and the better fit kept. ``info['start']``
names the start that won. The first frame, or a DM that did
not move, cannot be measured: the estimate asks for a small diversity probe, as Tokyo Drift
does.

A poor fit. Far from the solution the fit can end in a wrong basin; correcting with it walks
the loop away (the error runs off to several radians). So when the fit does not explain the
frames (reduced chi-square above ``hold_chi2`` after the budget) the estimator does not
correct: it holds the DM at a fresh random diversity offset of ``hold_probe_rms_rad`` (a
strong, known diversity constrains a two-frame fit most, and a new one changes the misfit's
landscape) and goes on refining the estimate it carries to the next frame. The hybrid instead
falls back on Tokyo Drift's estimate (``hold=False``).

A saddle. A point-symmetric system (a classical Lyot) with no even diversity left (a converging
loop's DM change) sees its even modes only quadratically around a point with no odd part: the
Jacobian has no even column there and the fit cannot leave it, even when it explains nothing
(a loop that stalled at 0.15 rad of focus and astigmatism with a zero estimate). When no step
of the budget lowered the misfit and the reduced chi-square is above ``stuck_chi2``, the fit
tries the points ``saddle_step_rad`` away along each even mode, both signs, and refines from the
best if it fits better (``info['saddle_escape']``); the twin it may pick is told apart by the
next DM change.

The modes are the DM's: Zernike modes or disk harmonics (``dm.basis``; ``lowfc.optics.modes``), each
odd or even under r -> -r (which the twins and the saddle need). A user basis, a cube sampled on the
pupil grid only, cannot be carried on the coarser grid below: the fit refuses it.

Extra modes (``extra_noll``, Noll 22-45 say; Zernike modes only) are fitted beside the corrected ones so that
higher orders the DM does not correct do not bias them; they are reported in
``info['extra_rad']`` and not corrected (to correct them, give the DM those modes).

The pupil (amplitude with its segment gaps, the stop, the masks) is modelled at the instrument's
own sampling; the phasor exp(i Z c), smooth, is carried on a coarser grid (``pupil_px``, 64
across D by default: a quarter of the samples of a 128-px pupil) and interpolated bilinearly,
the interpolation folded into P. That bounds the time per frame at a model error that
vanishes with the aberration (resampling the pupil itself to 64 px instead, gaps and all, left
a bias well above this one, worst with higher orders present).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, replace

import hcipy
import numpy as np

from ..optics.modes import basis_name, make_modes, mode_parity
from ..optics.propagator import BatchedPropagator
from ..optics.zernike import make_zernike_modes, noll_parity
from .base import Estimator, ModalEstimate, diversity_probe

__all__ = ["FieldChannel", "FieldOperator", "ModelBased", "OPERATOR_BUILD", "SEED_WITH", "build_field_operator",
           "operator_key"]

SEED_WITH = ("auto", "2f2f", None)


def _symmetric_seeder(instrument, config, seed_with: str):
    """2F2F on the configuration (None for 'auto' on a phase mask, where it is not defined)."""
    from ..optics.instrument import Instrument
    from ..optics.system import PHASE_MASKS
    from .model import build_linear_model
    from .two_fast import TwoFastTwoFurious

    inst = instrument if instrument is not None else Instrument(config, seed=0)
    if seed_with == "auto" and inst.system.coronagraph in PHASE_MASKS:
        return None
    return TwoFastTwoFurious(build_linear_model(inst, "exact"))


@dataclass(frozen=True, eq=False)
class FieldChannel:
    """One incoherent channel of the image: weight * |U (Wh exp(i phase_scale Z c))|^2."""

    weight: float
    phase_scale: float
    U: np.ndarray  # (pixels, rank) complex64
    Wh: np.ndarray  # (rank, pupil samples) complex64

    @property
    def rank(self) -> int:
        return int(self.U.shape[1])


@dataclass(frozen=True, eq=False)
class FieldOperator:
    """The instrument's pupil-to-camera model on the pupil samples inside the aperture.

    Attributes
    ----------
    shape : camera frame shape
    Z : (pupil samples, modes) float32, corrected modes first, then the extra ones
    channels : incoherent channels summed into the image
    num_corrected : modes the DM corrects (the first of Z's columns)
    noll : Noll index of each column of Z in Zernike modes; in another basis, first_noll (2) + the
        column's index, as the wire counts the coefficients
    peak : unocculted, unaberrated peak pixel power (the model-error floor's unit)
    pupil_px : pupil samples across D of the model
    basis : the modes' basis as the wire names it (``lowfc.optics.modes.basis_name``)
    parity : 'odd' or 'even' under r -> -r, each column of Z
    binning : native detector pixels per side of a read-out pixel: the fields are on the native pixels,
        the images and Jacobians their power summed, as the camera bins charge
    """

    shape: tuple[int, int]
    Z: np.ndarray
    channels: tuple[FieldChannel, ...]
    num_corrected: int
    noll: tuple[int, ...]
    peak: float
    pupil_px: int
    basis: str
    parity: tuple[str, ...]
    binning: int = 1

    def _binned(self, a: np.ndarray) -> np.ndarray:
        """Rows of native pixels (ny b * nx b, ...) summed into the read-out pixels (ny * nx, ...)."""
        b = self.binning
        if b == 1:
            return a
        ny, nx = self.shape
        return a.reshape(ny, b, nx, b, *a.shape[1:]).sum(axis=(1, 3)).reshape(ny * nx, *a.shape[1:])

    @property
    def num_fitted(self) -> int:
        return int(self.Z.shape[1])

    @property
    def even(self) -> np.ndarray:
        """True for the modes even under r -> -r (their signs flip in the twin image)."""
        return np.array([p == "even" for p in self.parity])

    def fields(self, C: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per channel, camera fields E (native pixels, B) and pupil phasors f (samples, B) of coefficients C
        (B, modes).

        Batched: the factors are read from memory once for all B columns (a matrix-vector
        product here is bound by memory, not arithmetic).
        """
        phase = self.Z @ np.asarray(C, np.float32).T
        out = []
        for ch in self.channels:
            arg = phase if ch.phase_scale == 1.0 else phase * np.float32(ch.phase_scale)
            f = np.empty(arg.shape, np.complex64)
            f.real, f.imag = np.cos(arg), np.sin(arg)
            out.append((ch.U @ (ch.Wh @ f), f))
        return out

    def images(self, C: np.ndarray, fields=None) -> np.ndarray:
        """Model images (pixels, B), float64."""
        fields = self.fields(C) if fields is None else fields
        img = np.zeros(fields[0][0].shape, np.float64)
        for ch, (e, _) in zip(self.channels, fields):
            img += ch.weight * (e.real.astype(np.float64) ** 2 + e.imag.astype(np.float64) ** 2)
        return self._binned(img)

    def jacobian(self, fields, column: int) -> np.ndarray:
        """dI/dc (pixels, modes) of one column of ``fields``, float32: 2 w Re(conj(E) U Wh (i s Z f))."""
        J = None
        for ch, (e, f) in zip(self.channels, fields):
            zf = (1j * np.float32(ch.phase_scale) * f[:, column])[:, None] * self.Z
            D = ch.U @ (ch.Wh @ zf.astype(np.complex64))
            ec = e[:, column]
            part = (2.0 * ch.weight) * (ec.real[:, None] * D.real + ec.imag[:, None] * D.imag)
            J = part if J is None else J + part
        return self._binned(J)


def _low_rank(P: np.ndarray, rtol: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """P ~= U Wh, truncated at ``rtol`` of the largest singular value (randomised range finder)."""
    rng = np.random.default_rng(seed)
    k = min(512, *P.shape)
    while True:
        om = (rng.normal(size=(P.shape[1], k)) + 1j * rng.normal(size=(P.shape[1], k))).astype(np.complex64)
        Y = P @ om
        Y = P @ (P.conj().T @ Y)  # one power iteration: the spectrum falls off fast past the rank
        Q, _ = np.linalg.qr(Y)
        u, s, vh = np.linalg.svd((Q.conj().T @ P).astype(np.complex128), full_matrices=False)
        r = int(np.sum(s > rtol * s[0]))
        if r < 0.8 * k or k == min(P.shape):
            break
        k = min(2 * k, *P.shape)
    U = (Q.astype(np.complex128) @ (u[:, :r] * s[:r])).astype(np.complex64)
    return np.ascontiguousarray(U), np.ascontiguousarray(vh[:r].astype(np.complex64))


def _channel_matrix(system, samples: np.ndarray, block: int = 256) -> np.ndarray:
    """P (pixels, samples): the camera field of each pupil sample (with its pupil amplitude)."""
    prop = BatchedPropagator(system)
    n = system.num_pupil_px
    a = system.pupil_field.ravel()
    cols = []
    for i in range(0, len(samples), block):
        idx = samples[i:i + block]
        blk = np.zeros((len(idx), n * n), np.complex64)
        blk[np.arange(len(idx)), idx] = a[idx]
        cols.append(prop.fields(blk).numpy().reshape(len(idx), -1))
    return np.ascontiguousarray(np.concatenate(cols).T)


def _bilinear(fine_grid, samples: np.ndarray, coarse_grid):
    """Sparse (fine samples, coarse support) bilinear interpolation, and the coarse support's indices."""
    from scipy import sparse

    xc, yc = (np.asarray(v, np.float64) for v in coarse_grid.separated_coords)
    h = float(xc[1] - xc[0])
    x = np.asarray(fine_grid.x, np.float64)[samples]
    y = np.asarray(fine_grid.y, np.float64)[samples]
    fx, fy = (x - xc[0]) / h, (y - yc[0]) / h
    ix = np.clip(np.floor(fx).astype(int), 0, len(xc) - 2)
    iy = np.clip(np.floor(fy).astype(int), 0, len(yc) - 2)
    tx, ty = fx - ix, fy - iy
    rows = np.repeat(np.arange(len(samples)), 4)
    cols = np.stack([iy * len(xc) + ix, iy * len(xc) + ix + 1, (iy + 1) * len(xc) + ix,
                     (iy + 1) * len(xc) + ix + 1], axis=1).ravel()
    vals = np.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], axis=1).ravel()
    support, cols = np.unique(cols, return_inverse=True)
    return sparse.csr_matrix((vals, (rows, cols)), shape=(len(samples), len(support))), support


#: The field operator's build: bumped when build_field_operator changes what it computes, so that a
#: cached operator (``operator_key``) of an older build is not used.
OPERATOR_BUILD = 2  # 2: a binned camera's native pixels summed


def operator_key(config, **params) -> str:
    """The name of a configuration's field operator in a cache: a hash of the build, the configuration
    (``config_id``), the build's parameters and the hcipy that propagated it."""
    what = (OPERATOR_BUILD, config.config_id, sorted(params.items()), hcipy.__version__)
    return hashlib.sha256(repr(what).encode()).hexdigest()[:32]


def _check_basis(config) -> None:
    """The model-based fit's modal bases: Zernike and disk harmonics (functions it can evaluate on its grid)."""
    if config.dm.basis == "user":
        raise ValueError(f"the model-based fit evaluates its modes on its own, coarser grid; a user basis "
                         f"(dm.basis_path {config.dm.basis_path}) is sampled on the pupil grid only: use ff or 2f2f")


def _fitted_modes(config, n_fitted: int, grid, evaluate_on=None) -> np.ndarray:
    """The first ``n_fitted`` modes of the DM's basis on ``grid`` (or, normalised there, on ``evaluate_on``):
    the corrected ones (``make_modes``'s), and in Zernike modes the extra ones after them, one orthonormal set."""
    dm = config.dm
    if n_fitted == dm.num_modes:
        return make_modes(dm, grid, evaluate_on=evaluate_on)
    return make_zernike_modes(n_fitted, grid, dm.first_noll, evaluate_on=evaluate_on)


def build_field_operator(config, *, pupil_px: int | None = 64, extra_noll: tuple[int, int] | None = None,
                         polychromatic: bool = False, rtol: float = 1e-3, seed: int = 0) -> FieldOperator:
    """The FieldOperator of an InstrumentConfig, its DM in Zernike modes or disk harmonics (a user basis
    is refused: its cube is sampled on the pupil grid only).

    The pupil (amplitude, stop, masks) is modelled at the configuration's own sampling; the
    pupil phasor exp(i Z c), smooth, is carried on a coarser grid of ``pupil_px`` samples across
    D and interpolated bilinearly onto it (folded into P), which bounds the time per frame
    (None: no coarser grid). The modes there are the same functions with the pupil grid's
    normalisation (``make_modes``'s ``evaluate_on``), so that a coefficient is rad rms over the
    instrument's pupil either way. Built once, in seconds: one propagation per pupil sample and a
    low-rank factorisation. ``extra_noll`` (Zernike modes only) adds the Noll range to the fit.
    """
    from ..optics.grids import make_symmetric_pupil_grid
    from ..optics.instrument import build_optical_system

    if config.pupil.kind == "user":
        raise ValueError("a user pupil array is not supported by the model-based estimator yet")
    _check_basis(config)
    system = build_optical_system(config)
    fine = np.flatnonzero(system.pupil.ravel() > 0)
    first = config.dm.first_noll
    n_corr = config.dm.num_modes
    noll = list(range(first, first + n_corr))
    if extra_noll is not None:
        if config.dm.basis != "zernike":
            raise ValueError(f"extra_noll {extra_noll} names Zernike modes; this DM's modes are "
                             f"{basis_name(config.dm)}: fit no extra modes (extra_noll None)")
        lo, hi = int(extra_noll[0]), int(extra_noll[1])
        if lo > hi or lo < first + n_corr:
            raise ValueError(f"extra_noll {extra_noll}: the extra modes must follow the corrected Noll "
                             f"{first}-{first + n_corr - 1} and be an increasing range")
        noll += list(range(lo, hi + 1))
    pick = [j - first for j in noll]
    n_fitted = max(noll) - first + 1
    if pupil_px is None or int(pupil_px) >= system.num_pupil_px:
        interp, model_px = None, system.num_pupil_px
        Z = _fitted_modes(config, n_fitted, system.pupil_grid)[pick][:, fine]
    else:
        model_px = int(pupil_px)
        coarse = make_symmetric_pupil_grid(model_px)
        interp, support = _bilinear(system.pupil_grid, fine, coarse)
        Z = _fitted_modes(config, n_fitted, system.pupil_grid, evaluate_on=coarse)[pick][:, support]
    Z = np.ascontiguousarray(Z.T.astype(np.float32))
    if config.dm.basis == "zernike":
        parity = tuple(noll_parity(j) for j in noll)
    else:  # from the modes themselves, on the pupil grid, as the Instrument's
        parity = tuple(mode_parity(make_modes(config.dm, system.pupil_grid), tuple(system.pupil_grid.shape)))
    if polychromatic:
        bands = list(zip(np.asarray(system.wavelengths, float), np.asarray(system.weights, float)))
    else:
        bands = [(1.0, 1.0)]
    kind = system.coronagraph
    parts = []  # (weight, system) per incoherent part, before the wavelengths
    if kind == "vector-vortex":
        leak = system.vvc_leakage
        parts += [(0.5 * (1 - leak), replace(system, coronagraph="vortex", charge=q)) for q in (system.charge, -system.charge)]
        if leak > 0:
            parts.append((leak, replace(system, coronagraph="none")))
    else:
        parts.append((1.0, system))
    channels = []
    for w_part, sys_part in parts:
        for s, w_band in bands:
            mono = replace(sys_part, wavelengths=np.array([s]), weights=np.ones(1))
            P = _channel_matrix(mono, fine)
            if interp is not None:
                P = np.ascontiguousarray((interp.T @ P.T).T.astype(np.complex64))
            U, Wh = _low_rank(P, rtol, seed)
            channels.append(FieldChannel(float(w_part * w_band), float(1.0 / s), U, Wh))
    mono = replace(system, wavelengths=np.ones(1), weights=np.ones(1))
    flat = BatchedPropagator(mono).images(np.zeros((1, system.pupil_grid.size)), coronagraph=False)
    return FieldOperator(shape=tuple(system.camera_shape), Z=Z, channels=tuple(channels), num_corrected=n_corr,
                         noll=tuple(noll), peak=float(flat.max()), pupil_px=model_px, basis=basis_name(config.dm),
                         parity=parity, binning=system.binning)


@dataclass
class _Stream:
    """What the estimator keeps of the last frame of one loop (keyed by that frame)."""

    frame: np.ndarray
    c: np.ndarray  # full estimate (corrected + extra) in that frame
    jacobian: np.ndarray | None  # its weighted Jacobian rows (pixels, modes), or None
    hold_offset: np.ndarray | None = None  # the diversity offset the DM holds while the fit is poor


@dataclass(frozen=True, eq=False)
class _FramePair:
    """The two frames of one fit, as the misfit sees them."""

    data: np.ndarray  # (pixels, 2) pixel power of the current and the previous frame
    weights: np.ndarray  # (pixels, 2) 1 / sigma of each pixel (0 where masked)
    offsets: np.ndarray  # (2, fitted modes) rad: each frame's phase from the current one (0, -DM change)
    n_data: int  # pixels with a nonzero weight, both frames (at least 1): the reduced chi-square's divisor


@dataclass(frozen=True, eq=False)
class Fit:
    """One point of the fit: a start, or where a refinement ended.

    Attributes
    ----------
    coefficients_rad : (fitted modes,) rad rms, corrected modes then extra ones, in the current frame
    cost : the noise-weighted misfit of both frames (chi-square, dimensionless)
    residuals : (pixels, 2) noise-weighted residuals (data - model) of the current and previous frame
    fields : per channel, the camera fields and pupil phasors of both frames (FieldOperator.fields's columns)
    jacobian : (pixels, modes) the current frame's weighted Jacobian rows last evaluated, or None (a start)
    iterations : Jacobian evaluations spent (summed over the refinements this fit was chosen among)
    steps : damped steps tried (summed likewise)
    accepted : damped steps of this fit's own refinement that lowered the misfit
    """

    coefficients_rad: np.ndarray
    cost: float
    residuals: np.ndarray
    fields: list
    jacobian: np.ndarray | None = None
    iterations: int = 0
    steps: int = 0
    accepted: int = 0

    def charged_with(self, other: Fit) -> Fit:
        """This fit, its budget (``iterations``, ``steps``) summed with ``other``'s: a refinement it was chosen over."""
        return replace(self, iterations=self.iterations + other.iterations, steps=self.steps + other.steps)


class ModelBased(Estimator):
    """Fit of both frames through the full optical model (see the module's docstring).

    Parameters
    ----------
    operator : FieldOperator
    photons_per_frame, read_noise_e : float
        The noise model of the weights (the camera's; frames are in pixel power).
    model_error : float
        Floor of the weights' standard deviation, in units of the unocculted peak.
    jacobians, chord_steps : int
        The iteration budget of one frame.
    streams : int
        Loops whose last frame is remembered (one in the service; one per trial in a campaign).
    seeder : Estimator or None
        An estimator of the same loop whose estimate of each frame pair is one more start
        (``from_instrument``'s ``seed_with``).
    """

    name = "model"

    def __init__(self, operator: FieldOperator, *, photons_per_frame: float = 1e8, read_noise_e: float = 0.0,
                 model_error: float = 1e-4, jacobians: int = 1, chord_steps: int = 3, streams: int = 16,
                 probe_rms_rad: float = 0.1, probe_seed: int = 0, min_diversity_rad: float = 1e-6,
                 max_step_rad: float = 0.5, max_jacobians: int = 6, poor_fit_chi2: float = 2.0,
                 hold_chi2: float | None = 10.0, hold_probe_rms_rad: float = 0.8, stuck_chi2: float = 1.2,
                 saddle_step_rad: float = 0.1, seeder: Estimator | None = None):
        super().__init__(operator.shape, operator.num_corrected, operator.noll[0])
        if seeder is not None and (tuple(seeder.frame_shape) != tuple(operator.shape)
                                   or seeder.num_modes != operator.num_corrected):
            raise ValueError(f"the seeder ({seeder.frame_shape}, {seeder.num_modes} modes) and the model "
                             f"({operator.shape}, {operator.num_corrected} modes) do not describe the same loop")
        self.seeder = seeder
        if jacobians < 1 or chord_steps < 1:
            raise ValueError(f"jacobians and chord_steps must be at least 1, got {jacobians} and {chord_steps}")
        if photons_per_frame <= 0:
            raise ValueError(f"photons_per_frame must be positive, got {photons_per_frame}")
        self.op = operator
        self.photons = float(photons_per_frame)
        self.hold_chi2 = None if hold_chi2 is None else float(hold_chi2)
        self.hold_probe_rms_rad = float(hold_probe_rms_rad)
        self._rng = np.random.default_rng(probe_seed)
        self.floor = (read_noise_e / self.photons) ** 2 + (model_error * operator.peak) ** 2
        self.jacobians = int(jacobians)
        self.chord_steps = int(chord_steps)
        self.max_streams = int(streams)
        self.probe = diversity_probe(self.num_modes, probe_rms_rad, probe_seed)
        self.min_diversity_rad = float(min_diversity_rad)
        self._even = operator.even
        self.damping = 1e-3
        self.max_step_rad = float(max_step_rad)
        self.max_jacobians = max(int(max_jacobians), self.jacobians)
        self.poor_fit_chi2 = float(poor_fit_chi2)
        self.stuck_chi2, self.saddle_step_rad = float(stuck_chi2), float(saddle_step_rad)
        self._streams: OrderedDict[int, _Stream] = OrderedDict()

    @classmethod
    def from_instrument(cls, instrument, *, pupil_px: int | None = 64, extra_noll=None, polychromatic: bool = False,
                        rtol: float = 1e-3, config=None, seed_with: str | None = "auto", operator_store=None,
                        **options) -> "ModelBased":
        """Built on the instrument's configuration (or ``config``: what the estimator believes).

        ``seed_with``: 'auto' seeds every fit with 2F2F's estimate where 2F2F is defined (an amplitude
        coronagraph or none; not a phase mask), '2f2f' insists on it, None seeds with nothing.
        ``operator_store``: where the field operator (tens of seconds to build) is kept between runs, an
        object with ``get(key)`` and ``put(key, operator)`` (``lowfc.files.operator_store``), keyed by
        ``operator_key``.
        """
        if seed_with not in SEED_WITH:
            raise ValueError(f"seed_with must be one of {SEED_WITH}, got {seed_with!r}")
        cfg = instrument.config if config is None else config
        _check_basis(cfg)
        params = dict(pupil_px=pupil_px, extra_noll=extra_noll, polychromatic=polychromatic, rtol=rtol)
        key = None if operator_store is None else operator_key(cfg, **params)
        op = None if key is None else operator_store.get(key)
        if op is None:
            op = build_field_operator(cfg, **params)
            if key is not None:
                operator_store.put(key, op)
        det = cfg.detector
        options.setdefault("photons_per_frame", det.photons_per_frame)
        options.setdefault("read_noise_e", det.read_noise_e)
        if seed_with is not None:
            options.setdefault("seeder", _symmetric_seeder(instrument if config is None else None, cfg, seed_with))
        return cls(op, **options)

    # -- streams -------------------------------------------------------------------------
    def memory(self):
        return {"streams": OrderedDict(self._streams), "rng": self._rng.bit_generator.state}

    def restore_memory(self, memory) -> None:
        self._streams = OrderedDict(memory["streams"])
        self._rng.bit_generator.state = memory["rng"]

    @staticmethod
    def _key(frame) -> bytes:
        # a digest, not hash(): the same in every process, so that a checkpoint's streams are found again
        return hashlib.blake2b(np.ascontiguousarray(frame, dtype=np.float64).tobytes(), digest_size=16).digest()

    def _take(self, previous) -> _Stream | None:
        """The stream whose last frame is ``previous`` (by content: a loop may pass a copy)."""
        if previous is None:
            return None
        s = self._streams.pop(self._key(previous), None)
        if s is not None and np.array_equal(s.frame, previous):
            return s
        return None

    def remember(self, frame, c_full: np.ndarray, jacobian=None, hold_offset=None) -> None:
        """Keep ``frame``'s estimate so the next frame of its loop starts from it (the hybrid's hook)."""
        f = np.array(frame, dtype=np.float64)
        self._streams[self._key(f)] = _Stream(f, np.asarray(c_full, np.float64), jacobian, hold_offset)
        while len(self._streams) > self.max_streams:
            self._streams.popitem(last=False)

    def full(self, c: np.ndarray) -> np.ndarray:
        """Corrected coefficients padded with zeros for the extra modes."""
        out = np.zeros(self.op.num_fitted)
        out[:self.num_modes] = c
        return out

    # -- the fit -------------------------------------------------------------------------
    def _sigma_inv(self, p: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
        w = 1.0 / np.sqrt(np.maximum(p, 0.0) / self.photons + self.floor)
        if keep is not None:
            w = np.where(keep, w, 0.0)
        return w

    def _trust(self, step: np.ndarray) -> np.ndarray:
        """A step no longer than ``max_step_rad`` (rms): a step that lowers the misfit may still jump basins."""
        n = float(np.linalg.norm(step))
        return step if n <= self.max_step_rad else step * (self.max_step_rad / n)

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None, seeds=(), hold: bool = True) -> ModalEstimate:
        """The estimate of the module's docstring; ``seeds`` are extra starts, ``hold=False`` (the hybrid) returns
        a poor fit as it is, flagged ``info['poor_fit']``, instead of holding the DM."""
        p, prev, d = self.check_inputs(frame, previous, dm_change_rad)
        stream = self._take(previous)
        if prev is None or (stream is None and np.linalg.norm(d) < self.min_diversity_rad):
            # Nothing to start from and no diversity: ask for a probe. (With a stream, a DM that did
            # not move is no problem: the propagated estimate carries the signs.)
            return self._ask_for_probe(frame)
        pair = self._frame_pair(p, prev, d, mask)
        starts = self._start_points(pair, p, prev, d, mask, seeds, stream)
        start, fit = self._best_refinement(pair, starts, None if stream is None else stream.jacobian)
        fit, escaped = self._escape_saddle(pair, fit)
        n = pair.n_data
        poor = self.hold_chi2 is not None and fit.cost / n > self.hold_chi2
        info = {"chi2": fit.cost / n, "start_chi2": starts[0][1].cost / n, "start": start, "jacobians": fit.iterations,
                "steps": fit.steps, "poor_fit": poor, "saddle_escape": escaped}
        if poor and hold:
            return self._hold(frame, fit, info, stream)
        return self._corrected(frame, pair, fit, info)

    def _ask_for_probe(self, frame) -> ModalEstimate:
        """No estimate: a small diversity probe, and a zero estimate remembered for the next frame."""
        self.remember(frame, np.zeros(self.op.num_fitted))
        return ModalEstimate(np.zeros(self.num_modes), 0.0, False, self.name, {"probe": True},
                             probe_rad=self.probe.copy())

    def _frame_pair(self, p: np.ndarray, prev: np.ndarray, d: np.ndarray, mask) -> _FramePair:
        """The current frame ``p`` and the previous one ``prev``, taken ``d`` (rad) of DM change before."""
        keep = None if mask is None else ~np.asarray(mask, dtype=bool).ravel()
        data = np.stack([p.ravel(), prev.ravel()], axis=1)  # (pixels, 2): current, previous
        w = np.stack([self._sigma_inv(data[:, 0], keep), self._sigma_inv(data[:, 1], keep)], axis=1)
        offsets = np.stack([np.zeros(self.op.num_fitted), -self.full(d)])  # phase of each frame from the current
        return _FramePair(data, w, offsets, max(int(np.count_nonzero(w)), 1))

    def _misfit(self, pair: _FramePair, cands: np.ndarray):
        """Misfits (B,) of candidate coefficients (B, modes), both frames in one batched evaluation; with the
        weighted residuals (pixels, 2B) and the fields, columns (candidate, frame)."""
        cands = np.atleast_2d(cands)
        C = (cands[:, None, :] + pair.offsets[None]).reshape(-1, self.op.num_fitted)  # columns: (cand, frame)
        fields = self.op.fields(C)
        B = len(cands)
        r = np.tile(pair.weights, (1, B)) * (np.tile(pair.data, (1, B)) - self.op.images(C, fields))  # (pixels, 2B)
        return np.sum(r * r, axis=0).reshape(B, 2).sum(axis=1), r, fields

    def _ranked(self, pair: _FramePair, cands: np.ndarray) -> list[tuple[int, Fit]]:
        """The candidates (B, modes) by misfit, least first: (index in ``cands``, the candidate as a Fit) each."""
        costs, r, fields = self._misfit(pair, cands)
        return [(b, Fit(cands[b], float(costs[b]), r[:, 2 * b:2 * b + 2],
                        [(e[:, 2 * b:2 * b + 2], f[:, 2 * b:2 * b + 2]) for e, f in fields]))
                for b in np.argsort(costs, kind="stable")]

    def _start_points(self, pair: _FramePair, p, prev, d, mask, seeds, stream: _Stream | None) -> list[tuple[str, Fit]]:
        """The starts by misfit, least first, each with its label: the propagated previous estimate, the seeds
        (and the seeder's estimate) and zero; without a propagated estimate (a loop's first frames), each
        seed's twin too (even modes' signs flipped)."""
        seeds = list(seeds)
        if self.seeder is not None:
            seeds.append(self.seeder.estimate(p, prev, d, mask).coefficients_rad)
        cands = [self.full(np.asarray(s_, np.float64)) for s_ in seeds]
        labels = ["seed"] * len(cands)
        if stream is not None:
            cands.insert(0, stream.c + self.full(d))
            labels.insert(0, "propagated")
        else:
            cands += [np.where(self._even, -c_, c_) for c_ in cands]
            labels += ["twin"] * len(seeds)
        cands = np.array(cands + [np.zeros(self.op.num_fitted)])
        labels.append("zero")
        return [(labels[b], start) for b, start in self._ranked(pair, cands)]

    def _refine(self, pair: _FramePair, start: Fit, J_prev: np.ndarray | None) -> Fit:
        """Levenberg-Marquardt from ``start``: ``jacobians`` Jacobians, and more (up to ``max_jacobians``)
        while the fit is poor (reduced chi-square above ``poor_fit_chi2``): a converged loop's frames stay
        cheap. ``J_prev``: the previous frame's weighted Jacobian rows at the start, if known."""
        c, cost, resid, flds, lam = start.coefficients_rad, start.cost, start.residuals, start.fields, self.damping
        w = pair.weights
        J_cur, k, steps, accepted = None, 0, 0, 0
        while k < self.jacobians or (k < self.max_jacobians and cost / pair.n_data > self.poor_fit_chi2):
            J_cur = w[:, :1] * self.op.jacobian(flds, 0)  # weighted Jacobian rows
            if J_prev is None or k > 0:
                J_prev = w[:, 1:] * self.op.jacobian(flds, 1)
            k += 1
            J = np.concatenate([J_cur, J_prev]).astype(np.float64)
            H = J.T @ J
            dH = np.diag(H) + 1e-12 * np.trace(H) / len(H) + 1e-30
            for _ in range(self.chord_steps):
                g = J.T @ np.concatenate([resid[:, 0], resid[:, 1]])
                trial = c + self._trust(np.linalg.solve(H + lam * np.diag(dH), g))
                tc, tr, tf = self._misfit(pair, trial)
                steps += 1
                if tc[0] < cost:
                    c, cost, lam, resid, flds = trial, float(tc[0]), max(lam / 3, 1e-9), tr, tf
                    accepted += 1
                else:
                    lam *= 4
        return Fit(c, cost, resid, flds, J_cur, k, steps, accepted)

    def _best_refinement(self, pair: _FramePair, starts: list[tuple[str, Fit]], J_stream) -> tuple[str, Fit]:
        """The best start refined, and the runner-up too where the best ends in a fit that explains nothing:
        the better fit, with the label of its start."""
        start, fit = starts[0][0], self._refine(pair, starts[0][1], J_stream)
        if self.hold_chi2 is not None and fit.cost / pair.n_data > self.hold_chi2 and len(starts) > 1:
            # The best start led to a basin that explains nothing; the least misfit at the start is
            # not the least at the end (a 2F2F seed close in misfit but across a ridge): refine from
            # the runner-up too, on the same budget, and keep the better fit.
            second = self._refine(pair, starts[1][1], J_stream)
            if second.cost < fit.cost:
                start, fit = starts[1][0], second.charged_with(fit)
            else:
                fit = fit.charged_with(second)
        return start, fit

    def _escape_saddle(self, pair: _FramePair, fit: Fit) -> tuple[Fit, bool]:
        """The fit, or a better one refined from a step off the even saddle; and whether it escaped."""
        if fit.accepted == 0 and fit.cost / pair.n_data > self.stuck_chi2 and self._even.any():
            # Stuck: no step lowered the misfit, which does not explain the frames. With no even
            # diversity left (a converging loop's DM change), a point-symmetric system's frames
            # depend on the even modes only quadratically around a point with no odd part: the
            # Jacobian has no even column there, and Gauss-Newton cannot leave that saddle. Try
            # the points a step away along each even mode (both signs: the twins) and refine
            # from the best one if it fits better.
            E = np.eye(self.op.num_fitted)[self._even] * self.saddle_step_rad
            _, off = self._ranked(pair, np.concatenate([fit.coefficients_rad + E, fit.coefficients_rad - E]))[0]
            if off.cost < fit.cost:
                return self._refine(pair, off, None).charged_with(fit), True
        return fit, False

    def _hold(self, frame, fit: Fit, info: dict, stream: _Stream | None) -> ModalEstimate:
        """A poor fit: no correction, the DM held at a fresh diversity offset, the fit carried over."""
        # The fit does not explain the frames: a wrong basin, or one not reached yet. Correcting with it
        # would walk the loop away. Hold the DM instead, at a fresh random diversity offset of
        # ``hold_probe_rms_rad`` (strong, known diversity constrains the fit most; a new one each
        # frame changes the misfit's landscape), and go on refining the estimate, carried over.
        old = np.zeros(self.num_modes) if stream is None or stream.hold_offset is None else stream.hold_offset
        new = self._rng.normal(size=self.num_modes)
        new *= self.hold_probe_rms_rad / np.linalg.norm(new)
        self.remember(frame, fit.coefficients_rad, fit.jacobian, hold_offset=new)
        return ModalEstimate(np.zeros(self.num_modes), 0.0, True, self.name, {**info, "hold": True},
                             probe_rad=new - old)

    def _corrected(self, frame, pair: _FramePair, fit: Fit, info: dict) -> ModalEstimate:
        """The fit's corrected modes as the estimate (the extra ones in ``info['extra_rad']``), remembered."""
        c = fit.coefficients_rad
        self.remember(frame, c, fit.jacobian)
        if self.op.num_fitted > self.num_modes:
            info["extra_rad"] = c[self.num_modes:].round(5).tolist()
        signal = float(np.sum((pair.weights * pair.data) ** 2))
        return ModalEstimate(c[:self.num_modes].copy(), max(0.0, 1.0 - fit.cost / max(signal, 1e-300)), True,
                             self.name, info)
