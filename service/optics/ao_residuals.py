"""AO residual turbulence: the phase an AO loop leaves, on the instrument's pupil grid.

Two generators give the same thing, exposures of residual optical path difference (OPD, nm) on
the instrument's pupil grid (``pupil_px`` across D, zero outside the pupil):

* ``OopaoResiduals``: OOPAO (PyPI ``oopao``, GPL-3.0-or-later, the optional extra ``lowfc[ao]``),
  a closed AO loop: multi-layer frozen-flow von Karman atmosphere, a Shack-Hartmann of
  ``subapertures`` across, a Fried-geometry DM of ``subapertures + 1`` actuators across (Gaussian
  influence functions, 35 % coupling), a zonal interaction matrix, an integrator whose
  measurement of step k moves the DM at the end of step k + 1 (two frames of delay, as OOPAO's
  tutorial loop; leaky: ``loop_leak``; the reconstructor a truncated pseudo-inverse, condition
  number 10). OOPAO's pupil is the instrument's pupil
  rendered at ``subapertures * px_per_subaperture`` across; its residual is resampled onto the
  instrument's grid (bilinear, the pupil's edge extended outward first).
* ``IdealResiduals``: hcipy's infinite frozen-flow layers with an ideal AO: every spatial frequency
  the DM controls (|f_x|, |f_y| < subapertures / 2D, a square of the actuator grid's Nyquist) removed,
  nothing else (fitting error only: no servo lag, aliasing or noise). Fast; for unit tests and
  machines without OOPAO.

An exposure is ``exposure_steps`` AO steps of which ``samples_per_exposure`` evenly spaced screens are
kept. Exposures are consecutive in AO time. OPD is achromatic: a screen serves every band.
"""

from __future__ import annotations

import contextlib
import io
import os

import numpy as np

from .presets import AOResidualConfig

__all__ = ["single_threaded", "IdealResiduals", "OopaoResiduals", "make_residuals", "residual_psd", "oopao_available",
           "kept_steps", "von_karman_psd"]


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                     "NUMEXPR_NUM_THREADS", "NUMEXPR_MAX_THREADS")


def single_threaded() -> None:
    """One thread for OOPAO's numba, numexpr and BLAS: set before they are imported (a screen-making process
    runs one AO loop per core; their threads fighting over the cores made each 3-5 times slower)."""
    for var in _THREAD_VARIABLES:
        os.environ.setdefault(var, "1")


def oopao_available() -> bool:
    try:
        with _quiet():  # OOPAO prints a banner on import
            import OOPAO  # noqa: F401
    except ImportError:
        return False
    return True


def kept_steps(ao: AOResidualConfig) -> np.ndarray:
    """The AO steps (0 .. exposure_steps - 1) of an exposure whose screens are kept: evenly spaced, centred."""
    n, k = ao.exposure_steps, ao.samples_per_exposure
    return np.floor((np.arange(k) + 0.5) * n / k).astype(int)


class _Resampler:
    """A square map across D (pixel centres at (i + 1/2) D / n) resampled bilinearly to num_px across D, each
    pixel outside ``inside`` first taking its nearest inside pixel's value (so that the pupil's edge is not pulled
    toward zero): one sparse matrix, built once."""

    def __init__(self, inside: np.ndarray, num_px: int):
        from scipy.ndimage import distance_transform_edt
        from scipy.sparse import csr_matrix

        n = inside.shape[0]
        self.shape_in, self.num_px = inside.shape, int(num_px)
        nearest = distance_transform_edt(~inside, return_distances=False, return_indices=True)
        flat_nearest = (nearest[0] * n + nearest[1]).ravel()  # each pixel -> its nearest inside pixel
        u = (np.arange(num_px) + 0.5) * n / num_px - 0.5  # the new centres in the old pixel indices
        u = np.clip(u, 0.0, n - 1.0)
        i0 = np.minimum(np.floor(u).astype(int), n - 2)
        w1 = u - i0
        rows, cols, vals = [], [], []
        out = np.arange(num_px * num_px).reshape(num_px, num_px)
        for dy, wy in ((0, 1 - w1), (1, w1)):
            for dx, wx in ((0, 1 - w1), (1, w1)):
                src = (i0[:, None] + dy) * n + (i0[None, :] + dx)
                rows.append(out.ravel())
                cols.append(flat_nearest[src.ravel()])
                vals.append((wy[:, None] * wx[None, :]).ravel())
        self.matrix = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(num_px * num_px, n * n))

    def __call__(self, opd: np.ndarray) -> np.ndarray:
        return (self.matrix @ np.asarray(opd, dtype=np.float64).ravel()).reshape(self.num_px, self.num_px)


class _Residuals:
    """Common part: the instrument's pupil, exposures as (samples, pupil_px**2) float32 OPD in nm."""

    def __init__(self, ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, seed: int):
        self.ao = ao
        self.diameter_m = float(telescope_diameter_m)
        self.pupil = np.asarray(pupil, dtype=np.float64).ravel()
        self.num_px = int(round(np.sqrt(self.pupil.size)))
        if self.num_px ** 2 != self.pupil.size:
            raise ValueError(f"the pupil must be square, got {self.pupil.size} samples")
        self.inside = self.pupil > 0
        self.seed = int(seed)
        self.dt_s = 1.0 / ao.loop_rate_hz
        self._keep = set(kept_steps(ao).tolist())
        self._warm = False

    def _advance(self, steps: int, keep: bool) -> np.ndarray | None:
        """Run ``steps`` AO steps; the last one's residual OPD (m, this generator's grid) when ``keep``."""
        raise NotImplementedError

    def exposures(self, count: int):
        """Yields ``count`` consecutive exposures, each (samples_per_exposure, pupil_px**2) float32 OPD in nm."""
        if not self._warm:
            self._advance(self.ao.warmup_steps, keep=False)
            self._warm = True
        for _ in range(count):
            out = []
            for s in range(self.ao.exposure_steps):
                opd_m = self._advance(1, keep=s in self._keep)
                if opd_m is not None:
                    out.append(self._on_pupil(opd_m))
            yield np.stack(out).astype(np.float32)

    def _on_pupil(self, opd_m: np.ndarray) -> np.ndarray:
        """An OPD map (m) on this generator's grid -> nm on the instrument's pupil grid, zero outside, piston
        removed over the pupil."""
        nm = 1e9 * opd_m.ravel()
        nm = nm - np.sum(nm * self.pupil) / np.sum(self.pupil)
        return np.where(self.inside, nm, 0.0)


class IdealResiduals(_Residuals):
    """hcipy frozen-flow layers with every DM-controlled spatial frequency removed (see the module)."""

    def __init__(self, ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, seed: int = 0):
        super().__init__(ao, telescope_diameter_m, pupil, seed)
        import hcipy

        n, d = self.num_px, self.diameter_m
        self._big = 2 * n  # the layers span 2 D so that the filter's periodic wrap falls outside the pupil
        grid = hcipy.make_pupil_grid(self._big, 2 * d)
        cn2 = hcipy.Cn_squared_from_fried_parameter(ao.r0_m, 500e-9)
        self._layers = []
        for i, layer in enumerate(ao.layers):  # layer i from (seed, i): its screen and the rows it adds as it moves
            a = np.deg2rad(layer.wind_direction_deg)
            v = layer.wind_speed_m_s * np.array([np.cos(a), np.sin(a)])
            self._layers.append(hcipy.InfiniteAtmosphericLayer(grid, cn2 * layer.fractional_r0, ao.L0_m, v,
                                                               layer.altitude_m, use_interpolation=True,
                                                               seed=np.random.default_rng([self.seed, i])))
        f = np.fft.fftfreq(self._big, d=2 * d / self._big)  # cycles per metre
        fc = ao.subapertures / (2 * d)
        fy, fx = np.meshgrid(f, f, indexing="ij")
        self._highpass = ~((np.abs(fx) < fc) & (np.abs(fy) < fc))
        self._t = 0.0

    def _advance(self, steps: int, keep: bool) -> np.ndarray | None:
        self._t += steps * self.dt_s
        if not keep:
            return None
        opd = np.zeros((self._big, self._big))
        for layer in self._layers:
            layer.evolve_until(self._t)
            # 500 nm phase -> OPD
            opd += np.asarray(layer.phase_for(500e-9)).reshape(self._big, self._big) * 500e-9 / (2 * np.pi)
        filtered = np.real(np.fft.ifft2(np.fft.fft2(opd) * self._highpass))
        n = self.num_px
        return filtered[n // 2: n // 2 + n, n // 2: n // 2 + n]


@contextlib.contextmanager
def _quiet():
    """OOPAO prints its set-up and warnings and draws with matplotlib: kept off the terminal."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    with contextlib.redirect_stdout(io.StringIO()):
        yield


class OopaoResiduals(_Residuals):
    """OOPAO's closed AO loop (see the module). ImportError with the install line when OOPAO is missing."""

    def __init__(self, ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, seed: int = 0):
        super().__init__(ao, telescope_diameter_m, pupil, seed)
        if not oopao_available():
            raise ImportError("the AO residuals of simulator 'oopao' need OOPAO: pip install 'lowfc[ao]' (OOPAO is "
                              "GPL-3.0-or-later), or set conditions.ao.simulator: ideal")
        res = ao.subapertures * ao.px_per_subaperture
        if res % 2:
            raise ValueError(f"subapertures x px_per_subaperture must be even, got {res}")
        # the instrument's pupil as OOPAO's (binary: OOPAO's pupil is a mask), resampled to OOPAO's sampling
        n = self.num_px
        oopao_pupil = _Resampler(self.inside.reshape(n, n), res)(self.pupil) > 0.5
        self._to_instrument = _Resampler(oopao_pupil, n)
        with _quiet():
            from OOPAO.Atmosphere import Atmosphere
            from OOPAO.DeformableMirror import DeformableMirror
            from OOPAO.ShackHartmann import ShackHartmann
            from OOPAO.Source import Source
            from OOPAO.Telescope import Telescope
            from OOPAO.calibration.InteractionMatrix import InteractionMatrix

            tel = Telescope(resolution=res, diameter=self.diameter_m, samplingTime=self.dt_s, centralObstruction=0.0,
                            pupil=oopao_pupil)
            ngs = Source(optBand=ao.wfs_band, magnitude=ao.guide_star_magnitude)
            ngs * tel
            atm = Atmosphere(telescope=tel, r0=ao.r0_m, L0=ao.L0_m,
                             windSpeed=[layer.wind_speed_m_s for layer in ao.layers],
                             fractionalR0=[layer.fractional_r0 for layer in ao.layers],
                             windDirection=[layer.wind_direction_deg for layer in ao.layers],
                             altitude=[layer.altitude_m for layer in ao.layers])
            atm.fft_workers = 1
            atm.initializeAtmosphere(tel)
            atm.generateNewPhaseScreen(self.seed)  # layer i from seed + i
            dm = DeformableMirror(telescope=tel, nSubap=ao.subapertures, mechCoupling=0.35, nJobs=1, nThreads=1)
            wfs = ShackHartmann(nSubap=ao.subapertures, telescope=tel, lightRatio=0.5)
            m2c = np.eye(dm.nValidAct)
            calib = InteractionMatrix(ngs=ngs, tel=tel, dm=dm, wfs=wfs, M2C=m2c, stroke=1e-8, nMeasurements=50,
                                      noise="off")
            dm.coefs = np.zeros(dm.nValidAct)  # the calibration leaves its last pushes on the DM
            tel + atm
            ngs ** atm * tel * dm * wfs
        self._tel, self._ngs, self._atm, self._dm, self._wfs = tel, ngs, atm, dm, wfs
        self._reconstructor = _truncated_inverse(np.asarray(calib.D, dtype=np.float64), _CONDITION)
        self._signal = np.asarray(wfs.signal, dtype=np.float64).copy()

    def _advance(self, steps: int, keep: bool) -> np.ndarray | None:
        opd = None
        with _quiet():
            for _ in range(steps):
                self._atm.update()
                self._ngs ** self._atm * self._tel * self._dm * self._wfs
                opd = np.asarray(self._ngs.OPD, dtype=np.float64).copy()
                # the DM moves on the previous step's measurement: two frames of delay
                self._dm.coefs = (self.ao.loop_leak * self._dm.coefs
                                  - self.ao.loop_gain * (self._reconstructor @ self._signal))
                self._signal = np.asarray(self._wfs.signal, dtype=np.float64).copy()
        if not keep:
            return None
        return self._to_instrument(opd)


# The reconstructor keeps the modes whose singular value is above the largest / 10: with / 30 the weakly seen
# modes take up aliased noise, and over thousands of steps the loop runs away (measured: 185 nm to 3 um rms).
_CONDITION = 10.0


def _truncated_inverse(d: np.ndarray, condition: float) -> np.ndarray:
    """The pseudo-inverse of an interaction matrix without its modes the WFS barely sees (actuators at the
    pupil's edge, waffle), which a full inverse makes the loop diverge on."""
    u, s, vt = np.linalg.svd(d, full_matrices=False)
    keep = s > s[0] / condition
    return (vt[keep].T / s[keep]) @ u[:, keep].T


def make_residuals(ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, seed: int = 0) -> _Residuals:
    """The generator ``ao.simulator`` names, for the instrument's pupil (its transmission on the pupil grid)."""
    if ao.simulator == "oopao":
        return OopaoResiduals(ao, telescope_diameter_m, pupil, seed)
    return IdealResiduals(ao, telescope_diameter_m, pupil, seed)


def von_karman_psd(f_per_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """The von Karman phase PSD (rad^2 m^2 at 500 nm) at spatial frequencies f (cycles per metre)."""
    return 0.023 * r0_m ** (-5.0 / 3.0) * (np.asarray(f_per_m) ** 2 + L0_m ** -2.0) ** (-11.0 / 6.0)


def residual_psd(screens_nm: np.ndarray, pupil: np.ndarray, diameter_m: float):
    """The azimuthally averaged spatial PSD of screens (N, n*n) inside a pupil: (f cycles/m, PSD rad^2 m^2 at
    500 nm). A periodogram of the pupil-windowed screens, normalised by the pupil's area, so that for a pupil
    filled with von Karman turbulence it approaches ``von_karman_psd``."""
    n = int(round(np.sqrt(pupil.size)))
    w = np.asarray(pupil, dtype=np.float64).reshape(n, n)
    pad = 2 * n
    dx = diameter_m / n
    phase = np.asarray(screens_nm, dtype=np.float64).reshape(-1, n, n) * 2 * np.pi / 500.0
    acc = np.zeros((pad, pad))
    for p in phase:
        p = (p - np.sum(p * w) / np.sum(w)) * w
        acc += np.abs(np.fft.fft2(p, s=(pad, pad))) ** 2
    acc *= dx ** 2 / (len(phase) * np.sum(w * w))  # |continuous FT|^2 = dx^4 |FFT|^2, over the area sum(w^2) dx^2
    f = np.fft.fftfreq(pad, d=dx)
    fy, fx = np.meshgrid(f, f, indexing="ij")
    fr = np.hypot(fx, fy).ravel()
    df = 1.0 / (pad * dx)
    edges = np.arange(0.5, pad // 2) * df
    idx = np.digitize(fr, edges)
    centres, values = [], []
    for k in range(1, len(edges)):
        sel = idx == k
        if sel.any():
            centres.append(0.5 * (edges[k - 1] + edges[k]))
            values.append(acc.ravel()[sel].mean())
    return np.asarray(centres), np.asarray(values)
