"""Batched Fraunhofer / coronagraph propagation in torch (float32, many screens at once).

The same physics as ``lowfc.optics.reference`` (hcipy, one wavefront at a time):

* camera:  E_cam(k) = (1 / (i s)) sum_x E(x) exp(-2 pi i k.x / s) dA_pupil, pixel power
  |E_cam|^2 dA_camera, with s = lambda / lambda_0 and the camera grid in lambda_0/D; a binned camera's
  read-out pixel sums the power of its native pixels (``OpticalSystem.binning``);
* classical Lyot (Soummer et al. 2007, the Babinet form of hcipy's ``LyotCoronagraph``):
  E_lyot = E - B_s[spot * F_s[E]] on a small grid that covers the spot;
* vortex: hcipy's multi-scale masks (``MultiScaleCoronagraph``) reused as they are: one FFT
  filter level and several windowed MFT levels, applied to the whole batch. The vortex is
  achromatic in lambda/D, so every wavelength shares the same masks;
* vector vortex: the two circular polarisations see charges +l and -l; an unpolarised
  source gives their mean intensity, plus the unconverted (leaked) fraction unocculted.

How it is fast on a CPU: the batch is folded into the rows of each GEMM, so every matrix
Fourier transform is a few large complex64 GEMMs; transforms onto small focal grids (the
Lyot spot, the fine vortex levels, a camera of a few lambda/D) go through low-rank factors of
their matrices (``_SeparableMFT``), exact to 1e-7; the pupil field is built from cos and sin
(torch.polar is 5x slower); the vortex FFT level runs in scipy's threaded pocketfft. All
matrices are built in the constructor; a call allocates only its batch.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
import torch
from hcipy import VortexCoronagraph

from .reference import make_lyot_mask_transmission
from .system import OpticalSystem, bin_pixels

__all__ = ["BatchedPropagator"]

_CHUNK_PUPIL_SAMPLES = 32 * 128 * 128


def _coords(grid) -> tuple[np.ndarray, np.ndarray]:
    x, y = grid.separated_coords
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


def _mft_pair(in_grid, out_grid, scale: float, weight: float, sign: int = -1):
    """Matrices (My, Mx) with F = My @ E @ Mx = weight * sum E(x) exp(sign 2 pi i k.x / scale)."""
    xi, yi = _coords(in_grid)
    xo, yo = _coords(out_grid)
    my = np.exp(sign * 2j * np.pi * np.outer(yo, yi) / scale) * weight
    mx = np.exp(sign * 2j * np.pi * np.outer(xi, xo) / scale)
    return my, mx


def _gemm2(x: torch.Tensor, a_t: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(a @ x @ b) transposed, for a batch, as two large GEMMs.

    x (L, M, p, q) contiguous, a_t = a^T (L, p, s), b (L, q, t) -> contiguous (L, M, t, s)
    holding (a x b)^T. Folding the batch into the GEMM rows keeps the matrices large, which
    is what makes a batch fast on a CPU; returning the transpose saves a copy per transform.
    """
    L, M, p, q = x.shape
    y = torch.bmm(x.reshape(L, M * p, q), b)
    t = y.shape[-1]
    y = y.view(L, M, p, t).transpose(-1, -2).reshape(L, M * t, p)
    return torch.bmm(y, a_t).view(L, M, t, -1)


class _Step:
    """One separable transform y = a @ x @ b on arrays stored either way round.

    A stored array X holds x itself or its transpose (``transposed``); each step flips the
    storage order, never copying to restore it: with x^T stored, y = (b^T x^T a^T)^T is the
    same two GEMMs with the roles of the matrices exchanged.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, tensor):
        self.a_t = tensor(np.swapaxes(a, -1, -2))  # (L, p, s)
        self.b = tensor(b)  # (L, q, t)

    def __call__(self, x: torch.Tensor, transposed: bool) -> tuple[torch.Tensor, bool]:
        if transposed:
            return _gemm2(x, self.b, self.a_t), False
        return _gemm2(x, self.a_t, self.b), True


def _low_rank(m: np.ndarray, rtol: float) -> tuple[np.ndarray, np.ndarray]:
    """m ~= a @ b with the singular values above ``rtol`` of the largest kept."""
    u, sv, vh = np.linalg.svd(m, full_matrices=False)
    r = max(1, int(np.sum(sv > rtol * sv[0])))
    return u[:, :r] * sv[:r], vh[:r]


def _pad_rank(factors):
    """Stack per-wavelength factors (a_i, b_i) whose ranks differ, padding with zeros."""
    r = max(a.shape[1] for a, _ in factors)
    return (np.stack([np.pad(a, [(0, 0), (0, r - a.shape[1])]) for a, _ in factors]),
            np.stack([np.pad(b, [(0, r - b.shape[0]), (0, 0)]) for _, b in factors]))


class _SeparableMFT:
    """``My @ E @ Mx`` for a batch, directly or through low-rank factors when cheaper.

    A matrix Fourier transform between two finite grids has a space-bandwidth product
    (extent_in x extent_out) that bounds its numerical rank: the transform onto a small focal
    grid (a Lyot spot, a fine vortex level, a camera of a few lambda/D) is of low rank. With
    My = Ay By and Mx = Ax Bx (SVD truncated at ``rtol``), E -> Ay (By E Ax) Bx costs far fewer
    multiplications and is exact to the truncation (1e-7 of the largest singular value by
    default, below the float32 round-off of the result).

    Called with a stored array and its storage order (see ``_Step``), it returns the result
    and its storage order.
    """

    def __init__(self, my: np.ndarray, mx: np.ndarray, tensor, rtol: float = 1e-7):
        # my: (L, ky, ny), mx: (L, nx, kx)
        ky, ny = my.shape[1:]
        nx, kx = mx.shape[1:]
        ay, by = _pad_rank([_low_rank(m, rtol) for m in my])  # ay (L, ky, ry), by (L, ry, ny)
        ax, bx = _pad_rank([_low_rank(m, rtol) for m in mx])  # ax (L, nx, rx), bx (L, rx, kx)
        ry, rx = by.shape[1], ax.shape[2]
        full_cost = ny * nx * kx + ky * ny * kx
        factored_cost = ny * nx * rx + ry * ny * rx + ry * rx * kx + ky * ry * kx
        self.factored = factored_cost < 0.8 * full_cost
        self._steps = [_Step(by, ax, tensor), _Step(ay, bx, tensor)] if self.factored else [_Step(my, mx, tensor)]

    def __call__(self, x: torch.Tensor, transposed: bool = False) -> tuple[torch.Tensor, bool]:
        for step in self._steps:
            x, transposed = step(x, transposed)
        return x, transposed


def _natural(x: torch.Tensor, transposed: bool) -> torch.Tensor:
    return x.transpose(-1, -2) if transposed else x


class BatchedPropagator:
    """Propagates batches of pupil phases through an ``OpticalSystem``.

    Parameters
    ----------
    system : OpticalSystem
    chunk_fields : int or None
        Monochromatic fields (phase screens x wavelengths) propagated together; bounds the
        memory of a call and keeps the working set in cache. None: 32 fields of 128 x 128
        pupil samples, fewer for larger pupils (measured best on 2 cores, see
        ``lowfc bench propagate``).
    device : str
        torch device ('cpu' here; any device torch offers).
    fft_workers : int or None
        Threads of the vortex FFT level on the CPU (scipy.fft); None: torch's thread count.
    """

    def __init__(self, system: OpticalSystem, chunk_fields: int | None = None, device: str = "cpu",
                 fft_workers: int | None = None):
        self.system = system
        if chunk_fields is None:
            chunk_fields = max(1, _CHUNK_PUPIL_SAMPLES // system.pupil_grid.size)
        self.chunk_size = max(1, int(chunk_fields) // len(system.wavelengths))
        self.device = torch.device(device)
        self.fft_workers = fft_workers
        n = system.num_pupil_px
        self._n = n
        s = np.asarray(system.wavelengths, dtype=np.float64)
        self._amplitude = self._tensor(system.pupil_field.reshape(n, n), torch.float32)
        self._inv_s = self._tensor(1.0 / s, torch.float32).view(-1, 1, 1, 1)
        self._weights = self._tensor(system.weights, torch.float32).view(-1, 1, 1, 1)
        dA_pupil = float(np.prod(system.pupil_grid.delta))
        dA_cam = float(np.prod(system.detector_grid.delta))
        # Camera: the 1/(i s) factor of the Fraunhofer integral is a global phase; only its
        # modulus 1/s matters for the power. Propagated to the native pixels, binned in _camera_power.
        pairs = [_mft_pair(system.pupil_grid, system.detector_grid, sk, dA_pupil * np.sqrt(dA_cam) / sk) for sk in s]
        self._to_camera = self._separable(pairs)
        self._lyot_stop = None if system.lyot_stop is None else self._tensor(system.lyot_stop.reshape(n, n), torch.float32)
        if system.coronagraph == "lyot":
            mask = make_lyot_mask_transmission(system.fpm_radius_lod, system.fpm_px_per_lod)
            dA_mask = float(np.prod(mask.grid.delta))
            self._to_mask = self._separable([_mft_pair(system.pupil_grid, mask.grid, sk, dA_pupil) for sk in s])
            # Inverse transform, exp(+2 pi i k.x / s) weighted by the mask cell area / s^2.
            back = [_mft_pair(mask.grid, system.pupil_grid, sk, dA_mask / sk**2, sign=+1) for sk in s]
            self._from_mask = self._separable(back)
            spot = 1.0 - np.asarray(mask).reshape(mask.grid.shape)
            self._spot = {False: self._tensor(spot, torch.float32), True: self._tensor(spot.T, torch.float32)}
        elif system.coronagraph in ("vortex", "vector-vortex"):
            charges = [system.charge] if system.coronagraph == "vortex" else [system.charge, -system.charge]
            self._vortex = [self._vortex_levels(c, dA_pupil) for c in charges]

    # -- construction -------------------------------------------------------------------
    def _tensor(self, a, dtype=torch.complex64) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=self.device)

    def _separable(self, pairs) -> _SeparableMFT:
        return _SeparableMFT(np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs]), self._tensor)

    def _vortex_levels(self, charge: int, dA_pupil: float):
        sysm = self.system
        vc = VortexCoronagraph(sysm.pupil_grid, charge, q=sysm.vortex_q, scaling_factor=sysm.vortex_scaling_factor,
                               window_size=sysm.vortex_window_size)
        ff = vc.props[0]
        shape = tuple(int(k) for k in ff.internal_grid.shape)
        tf0 = np.fft.ifftshift(np.asarray(vc.focal_masks[0]).reshape(shape)).astype(np.complex64)
        levels = []
        for mask in vc.focal_masks[1:]:
            grid = mask.grid
            dA = float(np.prod(grid.delta))
            fwd = self._separable([_mft_pair(sysm.pupil_grid, grid, 1.0, dA_pupil)])
            bwd = self._separable([_mft_pair(grid, sysm.pupil_grid, 1.0, dA, sign=+1)])
            m = np.asarray(mask).reshape(grid.shape)
            levels.append((fwd, bwd, {False: self._tensor(m), True: self._tensor(m.T)}))
        return (shape, tf0, self._tensor(tf0)), levels

    # -- propagation --------------------------------------------------------------------
    def _fft_filter(self, field: torch.Tensor, shape, tf_np: np.ndarray, tf_t: torch.Tensor) -> torch.Tensor:
        """hcipy's FourierFilter level: zero-pad, FFT, multiply by the mask, inverse FFT, crop.

        A circular convolution on the padded grid commutes with circular shifts, so the pupil
        may sit at the origin of the padded grid instead of hcipy's centred cutout: the cropped
        result is identical. On the CPU the padding is pruned: columns are transformed only
        where the pupil has data, and the inverse row transform only keeps the pupil columns
        (a quarter fewer 1-D FFTs than a full 2-D FFT pair), in scipy's threaded pocketfft.
        """
        n = self._n
        ny, nx = shape
        if self.device.type == "cpu":
            workers = self.fft_workers or torch.get_num_threads()
            a = scipy.fft.fft(field.numpy(), n=ny, axis=-2, workers=workers)
            a = scipy.fft.fft(a, n=nx, axis=-1, workers=workers, overwrite_x=True)
            np.multiply(a, tf_np, out=a)
            a = scipy.fft.ifft(a, axis=-1, workers=workers, overwrite_x=True)[..., :n]
            return torch.from_numpy(scipy.fft.ifft(a, axis=-2, workers=workers)[..., :n, :])
        padded = field.new_zeros(field.shape[:-2] + shape)
        padded[..., :n, :n] = field
        return torch.fft.ifft2(torch.fft.fft2(padded) * tf_t)[..., :n, :n]

    def _apply_vortex(self, field: torch.Tensor, vortex) -> torch.Tensor:
        (shape, tf_np, tf_t), levels = vortex
        W, B, n, _ = field.shape
        flat = field.reshape(1, W * B, n, n)  # achromatic: all wavelengths share the masks
        lyot = self._fft_filter(flat, shape, tf_np, tf_t).contiguous()
        for fwd, bwd, m in levels:
            f, t = fwd(flat)
            lyot.add_(_natural(*bwd(f * m[t], t)))
        return lyot.view(W, B, n, n)

    def _camera_field(self, field: torch.Tensor) -> torch.Tensor:
        if self._lyot_stop is not None:
            field = field * self._lyot_stop
        return _natural(*self._to_camera(field))

    def _camera_power(self, field: torch.Tensor, stop: torch.Tensor | None = None) -> torch.Tensor:
        stop = self._lyot_stop if stop is None else stop
        if stop is not None:
            field = field * stop
        e, t = self._to_camera(field)
        return _natural(bin_pixels(e.real.square() + e.imag.square(), self.system.binning), t)

    def _lyot_plane(self, field: torch.Tensor, kind: str) -> torch.Tensor:
        """Field after a scalar coronagraph ('none', 'lyot' or 'vortex'), before the stop."""
        if kind == "lyot":
            m, t = self._to_mask(field)
            return field - _natural(*self._from_mask(m * self._spot[t], t))
        if kind == "vortex":
            return self._apply_vortex(field, self._vortex[0])
        return field

    def _propagate_chunk(self, phase: torch.Tensor, coronagraph: bool, amplitude: torch.Tensor | None = None,
                         stop: torch.Tensor | None = None) -> torch.Tensor:
        # phase (B, n, n), rad at lambda_0 -> fields (W, B, n, n); cos/sin beat torch.polar.
        arg = phase[None] * self._inv_s
        amp = self._amplitude if amplitude is None else amplitude
        field = torch.complex(amp * torch.cos(arg), amp * torch.sin(arg))
        kind = self.system.coronagraph if coronagraph else "none"
        if kind == "vector-vortex":
            leak = self.system.vvc_leakage
            power = sum(self._camera_power(self._apply_vortex(field, v), stop) for v in self._vortex) * (0.5 * (1 - leak))
            if leak > 0:
                power = power + leak * self._camera_power(field, stop)
        else:
            power = self._camera_power(self._lyot_plane(field, kind), stop)
        return (power * self._weights).sum(dim=0)

    @torch.no_grad()
    def lyot_fields(self, pupil_fields) -> torch.Tensor:
        """Complex Lyot-plane fields, after the focal-plane mask and before the Lyot stop."""
        kind = self.system.coronagraph
        if kind == "vector-vortex":
            raise ValueError("a vector vortex has two polarisation channels: it has no single Lyot-plane field")
        n = self._n
        f = torch.as_tensor(pupil_fields, dtype=torch.complex64, device=self.device).reshape(-1, n, n)
        return torch.cat([self._lyot_plane(f[i:i + self.chunk_size][None].contiguous(), kind)[0]
                          for i in range(0, f.shape[0], self.chunk_size)], dim=0)

    @torch.no_grad()
    def fields(self, pupil_fields, coronagraph: bool = True) -> torch.Tensor:
        """Complex camera fields for complex pupil fields (monochromatic, scalar coronagraphs).

        The propagation is linear in the pupil field: this is what the estimators use to build
        exact linear responses (a mode's field response is ``fields(1j * pupil * Z_k)``).
        Fields are normalised like ``images``: |E|^2 is pixel power when the pupil field is
        ``system.pupil_field`` times a phasor. They are on the detector's native pixels
        (``system.detector_shape``): a binned camera's read-out pixel is the sum of its native
        pixels' |E|^2 (``lowfc.optics.system.bin_pixels``).

        Parameters
        ----------
        pupil_fields : array-like or Tensor, complex, (B, num_pupil_px**2) or (B, n, n)
        """
        if len(self.system.wavelengths) != 1:
            raise ValueError("fields() needs a monochromatic system; build one at lambda_0")
        kind = self.system.coronagraph if coronagraph else "none"
        if kind == "vector-vortex":
            raise ValueError("a vector vortex has two polarisation channels: it has no single camera field")
        n = self._n
        f = torch.as_tensor(pupil_fields, dtype=torch.complex64, device=self.device).reshape(-1, n, n)
        out = []
        for i in range(0, f.shape[0], self.chunk_size):
            chunk = f[i:i + self.chunk_size][None].contiguous()
            out.append(self._camera_field(self._lyot_plane(chunk, kind))[0])
        return torch.cat(out, dim=0)

    @torch.no_grad()
    def images(self, phase, coronagraph: bool = True, pupil_amplitude=None, lyot_stop=None) -> torch.Tensor:
        """Camera images (pixel power, fraction of the pupil power) for a batch of phases.

        Parameters
        ----------
        phase : array-like or Tensor, (B, num_pupil_px**2) or (B, n, n)
            Pupil phases in radians at lambda_0.
        coronagraph : bool
            False gives the unocculted images (Lyot stop kept).
        pupil_amplitude, lyot_stop : array-like or Tensor, (B, n, n), optional
            Per-image entrance-pupil amplitude (in ``system.pupil_field`` units) and Lyot-stop
            transmission, in place of the system's: misaligned pupils and stops (training data).

        Returns
        -------
        Tensor, float32, (B, ny, nx)
        """
        n = self._n
        ph = torch.as_tensor(phase, dtype=torch.float32, device=self.device).reshape(-1, n, n)
        per = [None if a is None else torch.as_tensor(a, dtype=torch.float32, device=self.device).reshape(-1, n, n)
               for a in (pupil_amplitude, lyot_stop)]
        for a, what in zip(per, ("pupil_amplitude", "lyot_stop")):
            if a is not None and a.shape[0] != ph.shape[0]:
                raise ValueError(f"{what} has {a.shape[0]} images for {ph.shape[0]} phases")
        c = self.chunk_size
        out = [self._propagate_chunk(ph[i:i + c], coronagraph, *(None if a is None else a[i:i + c] for a in per))
               for i in range(0, ph.shape[0], c)]
        return torch.cat(out, dim=0)
