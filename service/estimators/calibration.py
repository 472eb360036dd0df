"""A real camera frame made into what the estimators take: the same steps online (the daemon) and
offline (``lowfc replay``).

1. dark / background: a frame or a level (ADU) subtracted; a flat divided;
2. bad pixels (a boolean map, True bad): each replaced by the mean of its good neighbours (3 x 3)
   and masked for the estimators (after the centring's shift, every pixel a tenth or more of whose
   value came from bad pixels);
3. centring: the PSF's centre (the centroid of the light within ``centroid_radius_px`` of it,
   iterated from the brightest smoothed pixel) against the point the estimators' frames are centred on, between
   the four central pixels of an even crop. ``centre='reference'`` shifts every frame by one
   offset, measured once (on a reference PSF or the first frame): the loop's tip and tilt stay in
   the frames, where the estimators read them. ``centre='each'`` registers every frame (tip and
   tilt then lost), ``'none'`` crops about the frame's centre as it is. The offset is reported.
   A frame with no PSF (its peak under ``min_peak_snr`` times the noise) or one too close to the
   edge for the crop is refused with the reason;
4. crop to the estimator's ``frame_px``;
5. normalisation, named and stored with every estimate: ``'total'`` (the crop's sum made the
   model's: the fraction of the pupil's light the model puts in the crop), ``'reference-peak'``
   (a reference PSF's peak made the model's unaberrated peak), ``'photons'`` (divided by the
   photons per frame, as ``FrameCalibration``), ``'peak'`` (each frame's own peak made the model's
   unaberrated peak: the Keck focal-plane wavefront-sensing software's; the frame's Strehl is then
   not in its scale, ``strehl_ratio`` reads it).

``strehl_ratio(image, reference)``: the Strehl of a PSF against a reference PSF, each as its peak
(band-limited, subpixel) over its light within a radius of it: independent of the frame's
normalisation and of light beyond that radius (the definition of the Keck runs' metadata).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import FrameError

__all__ = ["CENTRING", "NORMALISATIONS", "CalibratedFrame", "CameraCalibration", "psf_centre", "strehl_ratio"]

NORMALISATIONS = ("total", "reference-peak", "photons", "peak")
CENTRING = ("reference", "each", "none")
_SHIFT_PAD_PX = 4  # the margin about a crop that its subpixel shift reads


@dataclass(frozen=True)
class CalibratedFrame:
    power: np.ndarray  # (frame_px, frame_px) pixel power
    mask: np.ndarray | None  # True where a pixel is bad (for the estimators), None when none is
    offset_px: tuple[float, float]  # the PSF's centre from the estimators' centre before the shift (y, x)
    scale: float  # power = scale * (calibrated ADU)
    normalisation: str


def _smoothed(a: np.ndarray) -> np.ndarray:
    p = np.pad(a, 1, mode="edge")
    return sum(p[1 + dy:1 + dy + a.shape[0], 1 + dx:1 + dx + a.shape[1]] for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9


def psf_centre(image: np.ndarray, radius_px: float = 4.0, iterations: int = 20,
               smoothed: np.ndarray | None = None) -> tuple[float, float]:
    """(y, x) of the PSF's centre in pixel coordinates: the centroid of the light within ``radius_px``
    of the centre, the window moved onto the centroid until it stays (a symmetric PSF's centre, not the
    bias of a window about its brightest pixel); it starts on the brightest pixel of the 3 x 3 smoothed
    image (``smoothed``, where the caller has it)."""
    a = np.asarray(image, dtype=np.float64)
    s = _smoothed(a) if smoothed is None else smoothed
    cy, cx = (float(v) for v in np.unravel_index(int(np.argmax(s)), a.shape))
    h = int(np.ceil(radius_px)) + 2  # the window moves within a box about the start: computed there only
    y0, x0 = max(int(cy) - 2 * h, 0), max(int(cx) - 2 * h, 0)
    box = np.clip(a[y0:int(cy) + 2 * h + 1, x0:int(cx) + 2 * h + 1], 0.0, None)
    yy, xx = np.indices(box.shape, dtype=np.float64)
    yy += y0
    xx += x0
    for _ in range(iterations):
        w = box * ((yy - cy) ** 2 + (xx - cx) ** 2 <= radius_px**2)
        total = w.sum()
        if total <= 0:
            break
        ny, nx = float((w * yy).sum() / total), float((w * xx).sum() / total)
        moved = max(abs(ny - cy), abs(nx - cx))
        cy, cx = ny, nx
        if moved < 1e-4:
            break
    return cy, cx


def _ramp(shape: tuple[int, int], dy: float, dx: float) -> np.ndarray:
    ky = np.fft.fftfreq(shape[0])[:, None]
    kx = np.fft.fftfreq(shape[1])[None, :]
    return np.exp(-2j * np.pi * (ky * dy + kx * dx))


_RAMPS: dict = {}  # the last few shifts' phase ramps: a loop centred on a reference shifts every frame alike


def _fourier_shift(a: np.ndarray, dy: float, dx: float) -> np.ndarray:
    """``a`` moved by (dy, dx) pixels (a band-limited, subpixel shift)."""
    key = (a.shape, float(dy), float(dx))
    ramp = _RAMPS.get(key)
    if ramp is None:
        if len(_RAMPS) >= 8:
            _RAMPS.clear()
        ramp = _RAMPS[key] = _ramp(a.shape, dy, dx)
    return np.real(np.fft.ifft2(np.fft.fft2(a) * ramp))


def subpixel_peak(image: np.ndarray, box_px: int = 16, upsample: int = 8) -> float:
    """The peak of a PSF between its pixels: the maximum of a band-limited (zero-padded Fourier)
    interpolation, ``upsample`` times finer, of a ``box_px`` box about its brightest pixel."""
    a = np.asarray(image, dtype=np.float64)
    h = min(box_px, *a.shape) // 2
    iy, ix = np.unravel_index(int(np.argmax(a)), a.shape)
    iy, ix = min(max(iy, h), a.shape[0] - h), min(max(ix, h), a.shape[1] - h)
    box = a[iy - h:iy + h, ix - h:ix + h]
    n = 2 * h
    spectrum = np.zeros((n * upsample, n * upsample), complex)
    o = (n * upsample - n) // 2
    spectrum[o:o + n, o:o + n] = np.fft.fftshift(np.fft.fft2(box))
    return float(np.real(np.fft.ifft2(np.fft.ifftshift(spectrum))).max() * upsample**2)


def strehl_ratio(image: np.ndarray, reference: np.ndarray, radius_px: float = 20.0) -> float:
    """(peak / light within ``radius_px`` of the brightest pixel) of ``image`` over the same of ``reference``,
    both free of background; peaks from ``subpixel_peak``."""

    def ratio(a):
        a = np.asarray(a, dtype=np.float64)
        cy, cx = np.unravel_index(int(np.argmax(a)), a.shape)
        yy, xx = np.indices(a.shape)
        light = float(a[(yy - cy) ** 2 + (xx - cx) ** 2 < radius_px**2].sum())
        if not light > 0:
            raise FrameError("empty", f"no light within {radius_px:g} px of the peak")
        return subpixel_peak(a) / light

    return float(ratio(image) / ratio(reference))


@dataclass
class CameraCalibration:
    """The steps of the module docstring for frames of one camera; ``apply`` runs them on a frame."""

    frame_px: int
    model_peak: float  # the estimators' unaberrated peak pixel power (Instrument.unocculted_peak)
    model_total: float  # the pixel power the model puts in the crop, unaberrated
    dark: np.ndarray | float | None = None
    flat: np.ndarray | None = None
    bad_pixels: np.ndarray | None = None
    centre: str = "reference"
    normalisation: str = "total"
    reference: np.ndarray | None = None  # a reference PSF (the raw frame's shape): the offset and its peak
    photons_per_frame: float | None = None
    noise_adu: float | None = None  # one pixel's noise, for the no-PSF check (default: from the frame's edge)
    min_peak_snr: float = 10.0
    centroid_radius_px: float = 4.0

    def __post_init__(self):
        if self.centre not in CENTRING:
            raise ValueError(f"centre must be one of {', '.join(CENTRING)}, got {self.centre!r}")
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {', '.join(NORMALISATIONS)}, got {self.normalisation!r}")
        if self.normalisation == "reference-peak" and self.reference is None:
            raise ValueError("normalisation 'reference-peak' needs a reference PSF")
        if self.normalisation == "photons" and not (self.photons_per_frame or 0) > 0:
            raise ValueError("normalisation 'photons' needs photons_per_frame > 0")
        if self.frame_px < 8 or self.frame_px % 2:
            raise ValueError(f"frame_px must be even and at least 8, got {self.frame_px}")
        self._ref_origin: tuple[float, float] | None = None
        self._ref_peak: float | None = None
        if self.reference is not None:
            ref = self._clean(self.reference, "the reference PSF")
            self._ref_origin = (self._origin_of(ref, "the reference PSF") if self.centre != "none"
                                else self._central(ref.shape))
            self._ref_peak = float(self._cut(ref, self._ref_origin, "the reference PSF").max())
        self._origin = self._ref_origin
        self._mask_at: tuple[tuple[float, float], np.ndarray | None] | None = None  # (origin, bad-pixel mask)

    @property
    def digest(self) -> str:
        """16 hex digits of sha256 over every setting and array of the calibration: what a record names, so that
        a replay is calibrated as the loop was."""
        import hashlib

        h = hashlib.sha256()
        for v in (self.frame_px, self.centre, self.normalisation, self.photons_per_frame, self.noise_adu,
                  self.min_peak_snr, self.centroid_radius_px):
            h.update(repr(v).encode())
        for a in (self.dark, self.flat, self.bad_pixels, self.reference):
            h.update(b"-" if a is None else np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
        return h.hexdigest()[:16]

    def forget_registration(self) -> None:
        """``centre='reference'`` without a reference PSF: the next frame sets the offset again."""
        self._origin = self._ref_origin

    # -- steps ---------------------------------------------------------------------------------
    def _clean(self, raw, what: str) -> np.ndarray:
        a = np.asarray(raw, dtype=np.float64)
        if a.ndim != 2 or min(a.shape) < self.frame_px:
            raise FrameError("shape", f"{what} has shape {a.shape}: the crop needs at least "
                                      f"{self.frame_px} x {self.frame_px} pixels")
        bad = int(a.size - np.count_nonzero(np.isfinite(a)))
        if bad:
            raise FrameError("non-finite", f"{what} contains {bad} NaN or infinite pixel(s)")
        for name, arr in (("dark", self.dark), ("flat", self.flat), ("bad-pixel map", self.bad_pixels)):
            if arr is not None and np.ndim(arr) == 2 and np.shape(arr) != a.shape:
                raise FrameError("shape", f"the {name} has shape {np.shape(arr)}, {what} {a.shape}")
        if self.dark is not None:
            a = a - self.dark
        if self.flat is not None:
            a = a / np.where(np.asarray(self.flat) > 0, self.flat, 1.0)
        if self.bad_pixels is not None and np.any(self.bad_pixels):
            bad = np.asarray(self.bad_pixels, dtype=bool)
            good = np.pad(np.where(bad, 0.0, a), 1)
            ok = np.pad(~bad, 1)
            ys, xs = np.nonzero(bad)  # each bad pixel: the mean of its good 3 x 3 neighbours
            total = sum(good[ys + 1 + dy, xs + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
            count = sum(ok[ys + 1 + dy, xs + 1 + dx].astype(np.float64) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
            a = a.copy()
            a[ys, xs] = total / np.maximum(count, 1.0)
        return a

    def _origin_of(self, a: np.ndarray, what: str) -> tuple[float, float]:
        """The (fractional) raw-pixel origin of the crop that puts the PSF's centre between its four
        central pixels; a FrameError when there is no PSF or the crop would leave the frame."""
        noise = self.noise_adu if self.noise_adu is not None else float(np.std(np.concatenate(
            [a[:2].ravel(), a[-2:].ravel(), a[:, :2].ravel(), a[:, -2:].ravel()])))
        smoothed = _smoothed(a)
        peak = float(smoothed.max() - np.median(a))
        if not peak > self.min_peak_snr * max(noise, 1e-12):
            raise FrameError("no-psf", f"{what}: no PSF (its brightest smoothed pixel, {peak:.3g} over the frame's "
                                       f"median, is under {self.min_peak_snr:g} times the noise {noise:.3g})")
        cy, cx = psf_centre(a, self.centroid_radius_px, smoothed=smoothed)
        return cy - (self.frame_px / 2 - 0.5), cx - (self.frame_px / 2 - 0.5)

    def _cut(self, a: np.ndarray, origin: tuple[float, float], what: str) -> np.ndarray:
        """The crop at ``origin``: an integer window, then the subpixel rest of the shift. The window is the
        crop and ``_SHIFT_PAD_PX`` pixels about it (zeros beyond the frame, which is background-free), so
        that the subpixel shift wraps none of the crop's own light. A frame already of the crop's size is
        shifted round (by at most a quarter of it)."""
        n, pad = self.frame_px, _SHIFT_PAD_PX
        iy, ix = int(np.floor(origin[0])), int(np.floor(origin[1]))
        fy, fx = origin[0] - iy, origin[1] - ix
        if (iy >= 0 and ix >= 0 and iy + n + (fy > 0) <= a.shape[0] and ix + n + (fx > 0) <= a.shape[1]
                and a.shape != (n, n)):
            window = np.pad(a, pad)[iy:iy + n + 2 * pad, ix:ix + n + 2 * pad]
            return _fourier_shift(window, -fy, -fx)[pad:pad + n, pad:pad + n]
        if a.shape == (n, n) and max(abs(origin[0]), abs(origin[1])) <= n // 4:
            return _fourier_shift(a, -origin[0], -origin[1])
        raise FrameError("psf-at-edge", f"{what}: the PSF centred at ({origin[0] + n / 2 - 0.5:.1f}, "
                                        f"{origin[1] + n / 2 - 0.5:.1f}) px is too close to the edge of the "
                                        f"{a.shape[0]} x {a.shape[1]} frame for a {n} px crop")

    def _central(self, shape) -> tuple[float, float]:
        """The origin of the crop about the frame's own centre (no registration)."""
        return float((shape[0] - self.frame_px) // 2), float((shape[1] - self.frame_px) // 2)

    def apply(self, raw, what: str = "frame", masked: np.ndarray | None = None) -> CalibratedFrame:
        """The frame in pixel power, cropped and centred as the estimators need; a FrameError if it
        cannot be (shape, no PSF, PSF at the edge). ``offset_px``: the PSF's centre this frame from the
        point the crop is centred on, before the shift. ``masked``: more pixels of this frame (raw
        shape, True) to mask as the bad ones are, without interpolating them (saturated pixels)."""
        a = self._clean(raw, what)
        measured = self._origin_of(a, what)
        if self.centre == "none":
            origin = self._central(a.shape)
        elif self.centre == "each" or self._origin is None:
            origin = measured
        else:
            origin = self._origin
        crop = self._cut(a, origin, what)
        if self.centre == "reference" and self._origin is None:
            self._origin = origin  # the first frame that calibrates sets the offset, kept for the others
        central = self._central(a.shape)
        offset = (measured[0] - central[0], measured[1] - central[1])
        mask = None
        bad = None if self.bad_pixels is None else np.asarray(self.bad_pixels, dtype=bool)
        if masked is not None and np.any(masked):
            bad = np.asarray(masked, dtype=bool) if bad is None else bad | np.asarray(masked, dtype=bool)
        if bad is not None and bad.any():
            # moved by the frame's own shift: a pixel is masked where a tenth of its value or more came
            # from bad pixels (the bad-pixel map's alone, at one origin, is kept: the same each frame)
            static = masked is None or not np.any(masked)
            if static and self._mask_at is not None and self._mask_at[0] == origin:
                mask = None if self._mask_at[1] is None else self._mask_at[1].copy()
            else:
                moved = self._cut(bad.astype(np.float64), origin, what)
                mask = np.abs(moved) >= 0.1
                mask = mask if mask.any() else None
                if static:
                    self._mask_at = (origin, mask)
        if self.normalisation == "total":
            total = float(crop.sum())
            if not total > 0:
                raise FrameError("empty", f"{what}: no light in the crop (it sums to {total:.3g})")
            scale = self.model_total / total
        elif self.normalisation == "reference-peak":
            scale = self.model_peak / self._ref_peak
        elif self.normalisation == "peak":
            peak = float(crop.max())
            if not peak > 0:
                raise FrameError("empty", f"{what}: no light in the crop (its peak is {peak:.3g})")
            scale = self.model_peak / peak
        else:
            scale = 1.0 / float(self.photons_per_frame)
        return CalibratedFrame(crop * scale, mask, (float(offset[0]), float(offset[1])), float(scale),
                               self.normalisation)
