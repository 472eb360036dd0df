"""Fit the geometry between camera, pupil and DM (``lowfc.optics.geometry``) from frames of known DM pokes.

The frames are unocculted (the focal-plane mask out of the beam): a reference under no command and, for
each of N modes, one under +p and one under -p of that mode alone, 2N + 1 frames (``poke_plan``). Any
other set of known commands works as well; the model is the instrument's, rendered exactly for each
command, with nothing linearised.

What the frames determine, and how:

* the DM's modes as the camera sees them, A = T R(dm_rotation) (lowfc.optics.geometry): its handedness
  (the camera's flip, the DM having none), its angle and the actuation scale, from the pokes: a coarse scan
  of the angle for both handednesses, then a least-squares fit with the scale;
* the pupil as the camera sees it, T: the camera's rotation, from the pupil's diffraction in the frames (a
  scan of the angle over the reference frame, then a least-squares fit). A pupil with symmetries (the Keck
  hexagon's six-fold one, the point symmetry every F&F pupil has) leaves the rotation known only modulo
  them: every equivalent solution explains the frames as well, and all of them give the same loop. The fit
  reports the one with the smallest DM rotation (a DM is mounted nearly aligned) and lists the others.

The last step fits the camera rotation, the DM angle and scale together over every frame. Frames are
compared pixel by pixel, each weighted by its noise (the photon noise of its light and the detector's floor:
a least-squares fit that is the likelihood's), with one flux factor fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["GeometryFitError", "GeometryFit", "fit_geometry", "markdown_table", "poke_plan", "simulate_pokes"]

#: The fit is refused above this misfit (rms of the model's residual over the rms of the frames): the model does
#: not explain the frames.
MAX_MISFIT = 0.15


class GeometryFitError(ValueError):
    """A geometry fit that cannot be made or did not converge; the message says why."""


def poke_plan(num_modes: int, poke_rad: float) -> np.ndarray:
    """The 2N + 1 commands (rad): none, then +p and -p of each mode in turn."""
    if not poke_rad > 0:
        raise GeometryFitError(f"the poke amplitude must be positive, got {poke_rad}")
    plan = np.zeros((2 * num_modes + 1, num_modes))
    for k in range(num_modes):
        plan[1 + 2 * k, k], plan[2 + 2 * k, k] = poke_rad, -poke_rad
    return plan


@dataclass
class GeometryFit:
    """The fitted geometry (``GeometryConfig`` fields), how well it explains the frames, and its equivalents."""

    geometry: dict
    misfit: float  # rms of the model's residual over the rms of the frames
    reduced_chi2: float  # the noise-weighted residual per pixel (1: explained to the noise)
    camera_rotation_determined: bool  # False: a pupil without features (circular); only theta - alpha is known
    equivalent: list[dict] = field(default_factory=list)
    frames: int = 0
    evaluations: int = 0

    def as_set(self) -> list[str]:
        """``--set`` options that give an instrument this geometry (the camera's other fields reset, for an
        instrument that has them)."""
        full = {"camera_transpose": False, "camera_flip_y": False, **self.geometry}
        return [f"geometry.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in full.items()]


def _rotation(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])


def _flip(flip: bool) -> np.ndarray:
    return np.diag([-1.0, 1.0]) if flip else np.eye(2)


def _wrap(deg: float) -> float:
    """An angle in (-180, 180]."""
    return float(-((-deg + 180.0) % 360.0 - 180.0))


class _PokeModel:
    """The instrument with its focal-plane mask out (its Lyot stop in), rendering frames for a trial geometry."""

    def __init__(self, config, user_pupil=None, user_modes=None):
        from ..optics.geometry import transformed_grid
        from ..optics.instrument import Instrument
        from ..optics.modes import make_modes
        from ..optics.presets import InstrumentConfig

        doc = config.model_dump()
        doc["geometry"] = {}
        self.config = InstrumentConfig.model_validate(doc)
        self.inst = Instrument(self.config, user_pupil=user_pupil, user_modes=user_modes)
        sysm = self.inst.system
        self.n = n = sysm.num_pupil_px
        self.grid = sysm.pupil_grid
        self.dA = float(np.prod(sysm.pupil_grid.delta))
        self.sub = max(int(self.config.pupil.supersampling), 2)
        self._fine = self._fine_pupil(user_pupil)
        self._modes = lambda a: make_modes(self.config.dm, self.grid, evaluate_on=transformed_grid(self.grid, a),
                                           user_modes=user_modes)
        if self.config.dm.basis == "user":
            from ..optics.geometry import transform_array
            base = self.inst.modes.reshape(-1, n, n)
            self._modes = lambda a: transform_array(base, a, order=3).reshape(len(base), -1)
        self.evaluations = 0

    def _fine_pupil(self, user_pupil) -> np.ndarray:
        from ..optics.pupils import render_pupil

        m = self.n * self.sub
        return np.asarray(render_pupil(self.config.pupil, m, 2, user_pupil), dtype=np.float64).reshape(m, m)

    def pupil_and_stop(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The camera's pupil (amplitude in the propagator's units) and Lyot stop (None: none) for T."""
        from scipy.ndimage import map_coordinates

        from ..optics.geometry import _index_coords
        from ..optics.pupils import make_lyot_stop

        s = self.sub
        coords = _index_coords(self.n, t, sub=s) * s + (s - 1) / 2
        a = map_coordinates(self._fine, coords, order=1, cval=0.0).reshape(self.n, s, self.n, s).mean(axis=(1, 3))
        a = np.clip(a, 0.0, 1.0)
        c = self.config.coronagraph.lyot_stop
        shift = t @ np.array([c.shift_x_fraction, c.shift_y_fraction])
        stop = make_lyot_stop(c.kind, self.grid, a.ravel(), outer_diameter_fraction=c.outer_diameter_fraction,
                              inner_diameter_fraction=c.inner_diameter_fraction,
                              shift_fraction=(float(shift[0]), float(shift[1])),
                              exact=self.config.pupil.rendering == "exact")
        return a / np.sqrt(np.sum(a * a) * self.dA), None if stop is None else stop.reshape(self.n, self.n)

    def frames(self, flip: bool, theta: float, phi: float, scale: float, commands: np.ndarray,
               aberration: np.ndarray | None = None) -> np.ndarray:
        """Unocculted frames (K, ny, nx), pixel power, for the commands under (flip, camera rotation theta, DM
        angle phi as seen by the camera, scale)."""
        self.evaluations += 1
        f = _flip(flip)
        amplitude, stop = self.pupil_and_stop(_rotation(theta) @ f)
        dm = self._modes(_rotation(phi) @ f)
        phase = scale * (np.asarray(commands) @ dm)
        if aberration is not None:
            phase = phase + np.asarray(aberration) @ self.inst.modes
        amp = np.repeat(amplitude[None], len(phase), axis=0)
        stops = None if stop is None else np.repeat(stop[None], len(phase), axis=0)
        return self.inst.propagator.images(phase, coronagraph=False, pupil_amplitude=amp,
                                           lyot_stop=stops).numpy().astype(np.float64)


def _noise_sigma(frames: np.ndarray, photons_per_frame: float, pixel_noise: float) -> np.ndarray:
    """Each pixel's noise (pixel power): photon noise of its own light, and the detector's floor."""
    return np.sqrt(np.clip(frames, 0.0, None) / photons_per_frame + pixel_noise ** 2)


def _check_inputs(frames, commands, num_modes: int, frame_shape) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(frames, dtype=np.float64)
    c = np.asarray(commands, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != num_modes:
        raise GeometryFitError(f"the commands must be a (frames, {num_modes}) array of the instrument's modes, got "
                               f"shape {c.shape}")
    if f.ndim != 3 or f.shape[1:] != tuple(frame_shape):
        raise GeometryFitError(f"the frames must be a cube of {frame_shape[0]} x {frame_shape[1]} frames (the "
                               f"instrument's), got shape {f.shape}")
    if len(f) != len(c):
        raise GeometryFitError(f"{len(f)} frames for {len(c)} commands: one command per frame")
    if len(c) < 3:
        raise GeometryFitError(f"a geometry fit needs at least 3 frames (a reference and pokes), got {len(c)}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(c))):
        raise GeometryFitError("the frames or the commands contain NaN or infinite values")
    if not np.any(np.all(c == 0, axis=1)):
        raise GeometryFitError("no frame under a zero command: the reference frame (the pupil's rotation) is missing")
    if np.all(c == 0):
        raise GeometryFitError("every command is zero: the DM's geometry needs pokes")
    return f, c


def fit_geometry(config, frames, commands, user_pupil=None, user_modes=None, angle_step_deg: float = 3.0,
                 photons_per_frame: float | None = None, pixel_noise: float | None = None,
                 saturated: np.ndarray | None = None, progress=None) -> GeometryFit:
    """Fit a ``GeometryConfig`` (camera flip and rotation, DM rotation and actuation scale) to unocculted frames
    (K, ny, nx, pixel power: ``FrameCalibration.to_power`` of the camera's ADU) taken under known DM commands
    (K, N, rad). The frames are weighted by their noise: photon noise from ``photons_per_frame`` and the
    detector's ``pixel_noise`` (pixel power; defaults: the instrument's detector); one flux factor is fitted.
    ``saturated`` (K, ny, nx, bool): pixels left out (saturated or bad)."""
    from scipy.optimize import least_squares, minimize_scalar

    from ..estimators import FrameCalibration

    model = _PokeModel(config, user_pupil, user_modes)
    f, c = _check_inputs(frames, commands, model.inst.num_modes, model.inst.frame_shape)
    calib = FrameCalibration.from_detector_config(config.detector)
    sigma = _noise_sigma(f, photons_per_frame or calib.photons_per_frame,
                         calib.pixel_noise if pixel_noise is None else pixel_noise)
    weight = 1.0 / sigma
    if saturated is not None:
        saturated = np.asarray(saturated, dtype=bool)
        if saturated.shape != f.shape:
            raise GeometryFitError(f"the saturation mask has shape {saturated.shape}, the frames {f.shape}")
        if saturated.mean() > 0.25:
            raise GeometryFitError(f"{saturated.mean():.0%} of the pixels are saturated or bad: take the frames "
                                   "with less light")
        weight = np.where(saturated, 0.0, weight)
    ref = np.flatnonzero(np.all(c == 0, axis=1))[:1]
    tick = progress or (lambda *a: None)

    def residual(flip, theta, phi, scale, rows=slice(None)):
        m, d, w = model.frames(flip, theta, phi, scale, c[rows]), f[rows], weight[rows]
        flux = np.sum(w * w * m * d) / np.sum(w * w * m * m)  # the one flux factor, by least squares
        return ((flux * m - d) * w).ravel()

    def cost(*args, rows=slice(None)):
        return float(np.sum(residual(*args, rows=rows) ** 2))

    # 1. the DM as the camera sees it: handedness and angle (the pupil turned with it), scan then fit with scale
    angles = np.arange(0.0, 360.0, angle_step_deg)
    low = np.flatnonzero(np.all(c == 0, axis=1) | np.any(c[:, :6] != 0, axis=1))  # the reference, the first modes'
    scan = [(cost(flip, a, a, 1.0, rows=low), flip, a) for flip in (False, True) for a in angles]
    tick("dm scan")
    _, flip, phi0 = min(scan)
    fit = least_squares(lambda x: residual(flip, x[0], x[0], x[1]), [phi0, 1.0], x_scale=[1.0, 0.1],
                        diff_step=[1e-3, 1e-3], max_nfev=60)
    phi, scale = float(fit.x[0]), float(fit.x[1])
    tick("dm fit")
    # 2. the camera's rotation from the reference frame's diffraction, with the DM's fixed
    scan = np.array([cost(flip, a, phi, scale, rows=ref) for a in angles])
    tick("camera scan")
    # equivalent: explained as well as the best (a pupil symmetry): within the noise of the reference frame's
    # chi^2, or within 1 % of the range the scan spans (the renderer's own error, a pixelised circular pupil)
    spread = scan.max() - scan.min()
    tolerance = 3.0 * np.sqrt(2.0 * ref.size * f[0].size) + 0.01 * spread
    determined = bool(spread > 10 * tolerance)  # a circular pupil: every rotation explains the frame
    minima = [i for i in range(len(angles)) if scan[i] <= scan[i - 1] and scan[i] <= scan[(i + 1) % len(angles)]
              and scan[i] <= scan.min() + 2 * tolerance + 0.05 * spread]
    refined = []
    for i in (minima if determined else []):
        r = minimize_scalar(lambda a: cost(flip, a, phi, scale, rows=ref), bounds=(angles[i] - angle_step_deg,
                            angles[i] + angle_step_deg), method="bounded", options={"xatol": 0.02})
        refined.append((float(r.fun), float(r.x)))
    best = min((v for v, _ in refined), default=0.0)
    candidates = sorted((abs(_dm_rotation(flip, theta, phi)), theta) for v, theta in refined if v <= best + tolerance)
    theta = candidates[0][1] if determined else phi  # undetermined: the DM aligned, theta = phi
    tick("camera fit")
    # 3. everything together over every frame (without a camera rotation to fit: the DM's angle and scale)
    if determined:
        fit = least_squares(lambda x: residual(flip, x[0], x[1], x[2]), [theta, phi, scale],
                            x_scale=[1.0, 1.0, 0.1], diff_step=[1e-3, 1e-3, 1e-3], max_nfev=80)
        theta, phi, scale = (float(v) for v in fit.x)
    else:
        fit = least_squares(lambda x: residual(flip, x[0], x[0], x[1]), [phi, scale], x_scale=[1.0, 0.1],
                            diff_step=[1e-3, 1e-3], max_nfev=60)
        theta = phi = float(fit.x[0])
        scale = float(fit.x[1])
    tick("joint fit")
    chi2 = float(np.sum(fit.fun ** 2) / fit.fun.size)
    used = weight.ravel() > 0
    unexplained = float(np.sqrt(np.sum((fit.fun[used] / weight.ravel()[used]) ** 2) / np.sum(f.ravel()[used] ** 2)))
    if not fit.success or unexplained > MAX_MISFIT or not 0.05 < scale <= 20:
        raise GeometryFitError(f"the geometry fit did not converge: the best model leaves {unexplained:.1%} of the "
                               f"frames' light unexplained (limit {MAX_MISFIT:.0%}; scale {scale:.3g}): check that "
                               "the frames are unocculted, that the commands are those of the frames, in the "
                               "instrument's modes, and the instrument's sampling")
    found = _geometry(flip, theta, phi, scale)
    others = [] if not determined else [_geometry(flip, t + (theta - candidates[0][1]), phi, scale)
                                        for _, t in candidates[1:]]
    return GeometryFit(found, unexplained, chi2, determined, others, frames=len(c), evaluations=model.evaluations)


def _dm_rotation(flip: bool, theta: float, phi: float) -> float:
    """The DM's rotation on the pupil, from the camera's (theta) and the DM's as the camera sees it (phi):
    A = T R(alpha) = R(theta) F R(alpha) = R(theta -+ alpha) F."""
    return _wrap(theta - phi if flip else phi - theta)


def _geometry(flip: bool, theta: float, phi: float, scale: float) -> dict:
    return {"camera_flip_x": bool(flip), "camera_rotation_deg": round(float(theta % 360.0), 3),
            "dm_rotation_deg": round(_dm_rotation(flip, theta, phi), 3) + 0.0,
            "dm_actuation_scale": round(float(scale), 4)}


def simulate_pokes(config, truth: dict, poke_rad: float, aberration_rms_rad: float = 0.0, seed: int = 0,
                   noise: bool = True, pupil_px: int | None = None, user_pupil=None, user_modes=None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The poke frames (2N + 1, ny, nx, pixel power with the detector's noise), their commands and their
    saturated pixels, of the instrument with the ``truth`` geometry (``GeometryConfig`` fields) and a random
    static aberration, the focal-plane mask out; the DM's modes turned exactly (not projected on the basis),
    rendered on ``pupil_px`` pupil samples (default: twice the instrument's, so that the fit's renderer is not
    the one that made the frames)."""
    from ..estimators import FrameCalibration
    from ..optics.detector import Detector
    from ..optics.geometry import camera_matrix, dm_matrix
    from ..optics.presets import GeometryConfig, InstrumentConfig

    if config.dm.basis == "user":
        raise GeometryFitError("--simulate renders on twice the pupil samples, where a user basis's cube does not "
                               "exist: simulate with a Zernike or disk-harmonic basis")
    try:
        g = GeometryConfig.model_validate(truth)
        cfg = InstrumentConfig.model_validate({**config.model_dump(), "pupil_px": int(pupil_px or 2 * config.pupil_px)})
    except ValueError as e:
        raise GeometryFitError(f"the simulated geometry is not valid: {' '.join(str(e).split())}") from None
    model = _PokeModel(cfg, user_pupil, user_modes)
    (flip, theta), (_, phi) = _canonical(camera_matrix(g)), _canonical(dm_matrix(g))
    rng = np.random.default_rng(seed)
    aberration = model.inst.random_aberration(aberration_rms_rad, rng) if aberration_rms_rad > 0 else None
    plan = poke_plan(model.inst.num_modes, poke_rad)
    images = model.frames(flip, theta, phi, g.dm_actuation_scale, plan, aberration)
    if not noise:
        return images, plan, np.zeros(images.shape, bool)
    detector = Detector.from_config(cfg.detector, rng=rng)
    raw = np.array([detector.expose(im) for im in images])
    calib = FrameCalibration.from_detector_config(cfg.detector)
    return calib.to_power(raw), plan, calib.saturated(raw)


def _canonical(m: np.ndarray) -> tuple[bool, float]:
    """An orthogonal 2 x 2 map as R(theta) F: (flipped, theta in deg)."""
    flip = bool(np.linalg.det(m) < 0)
    r = m @ _flip(flip)
    return flip, float(np.degrees(np.arctan2(r[1, 0], r[0, 0])) % 360.0)


_FIELDS = ("camera_flip_x", "camera_rotation_deg", "dm_rotation_deg", "dm_actuation_scale")


def markdown_table(doc: dict) -> str:
    """A ``geometry.json`` of ``lowfc calibrate geometry`` as a markdown table (``lowfc report``)."""
    h = doc["header"]
    src = h["source"]
    what = (f"simulated, {src['aberration_rms_rad']} rad static aberration, seed {src['seed']}, "
            f"{h['poke_rad']} rad pokes" if "simulated" in src else f"{src['frames']}, {src['commands']}")
    extra = "".join(f" --set {s}" for s in h.get("set") or [])
    lines = [f"`{h['instrument']}{extra}`: {h['frames']} frames of {h['modes']} modes ({what}); misfit "
             f"{doc['misfit']:.2%}, reduced chi2 {doc['reduced_chi2']:.2f}; {h['seconds']} s"
             + ("" if doc["camera_rotation_determined"] else "; the pupil fixes no camera rotation"), ""]
    truth, errors = doc.get("compared_truth") or src.get("simulated"), doc.get("errors")
    head = ["field", "fitted"] + (["true", "error"] if truth else [])
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k in _FIELDS:
        row = [k, str(doc["geometry"][k])]
        if truth:
            e = errors[k]
            row += [str(truth[k]), "not measured" if e is None else
                    f"{e:.2g}" + (" (fraction)" if k == "dm_actuation_scale" else "")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)
