"""Batched Fraunhofer / coronagraph propagation in torch (float32, many screens at once).

The same physics as ``service.optics.reference`` (hcipy, one wavefront at a time):

* camera:  E_cam(k) = (1 / (i s)) sum_x E(x) exp(-2 pi i k.x / s) dA_pupil, pixel power
  |E_cam|^2 dA_camera, with s = lambda / lambda_0 and the camera grid in lambda_0/D;
* classical Lyot (Soummer et al. 2007, the Babinet form of hcipy's ``LyotCoronagraph``):
  E_lyot = E - B_s[spot * F_s[E]] on a small grid that covers the spot;
* vortex: hcipy's multi-scale masks (``MultiScaleCoronagraph``) reused as they are: one FFT
  filter level and several windowed MFT levels, applied to the whole batch. The vortex is
  achromatic in lambda/D, so every wavelength shares the same masks;
* vector vortex: the two circular polarisations see charges +l and -l; an unpolarised
  source gives their mean intensity, plus the unconverted (leaked) fraction unocculted.

How it is fast on a CPU: the batch is folded into the rows of each GEMM, so every matrix
Fourier transform is two large complex64 GEMMs; the pupil field is built from cos and sin
(torch.polar is 5x slower); the vortex FFT level runs in scipy's threaded pocketfft. All
matrices are built in the constructor; a call allocates only its batch.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
import torch
from hcipy import VortexCoronagraph

from .reference import make_lyot_mask_transmission
from .system import OpticalSystem

__all__ = ["BatchedPropagator"]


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


def _sep_mft(field: torch.Tensor, my: torch.Tensor, mx: torch.Tensor) -> torch.Tensor:
    """``my @ field @ mx`` for a batch, as two large GEMMs per leading index.

    field (L, M, n, m), my (L, ky, n), mx (L, m, kx) -> (L, M, ky, kx). Folding the batch
    into the GEMM rows keeps the matrices large, which is what makes a batch fast on a CPU.
    """
    L, M, n, m = field.shape
    a = torch.bmm(field.reshape(L, M * n, m), mx)  # (L, M*n, kx)
    kx = a.shape[-1]
    a = a.view(L, M, n, kx).transpose(-1, -2).reshape(L, M * kx, n)
    b = torch.bmm(a, my.transpose(-1, -2))  # (L, M*kx, ky)
    return b.view(L, M, kx, -1).transpose(-1, -2)


class BatchedPropagator:
    """Propagates batches of pupil phases through an ``OpticalSystem``.

    Parameters
    ----------
    system : OpticalSystem
    chunk_fields : int
        Monochromatic fields (phase screens x wavelengths) propagated together; bounds the
        memory of a call and keeps the working set in cache.
    device : str
        torch device ('cpu' here; any device torch offers).
    fft_workers : int or None
        Threads of the vortex FFT level on the CPU (scipy.fft); None: torch's thread count.
    """

    def __init__(self, system: OpticalSystem, chunk_fields: int = 16, device: str = "cpu",
                 fft_workers: int | None = None):
        self.system = system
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
        dA_cam = float(np.prod(system.camera_grid.delta))
        # Camera: the 1/(i s) factor of the Fraunhofer integral is a global phase; only its
        # modulus 1/s matters for the power.
        pairs = [_mft_pair(system.pupil_grid, system.camera_grid, sk, dA_pupil * np.sqrt(dA_cam) / sk) for sk in s]
        self._cam_y, self._cam_x = self._stack(pairs)
        self._lyot_stop = None if system.lyot_stop is None else self._tensor(system.lyot_stop.reshape(n, n), torch.float32)
        if system.coronagraph == "lyot":
            mask = make_lyot_mask_transmission(system.fpm_radius_lod, system.fpm_px_per_lod)
            dA_mask = float(np.prod(mask.grid.delta))
            self._to_mask = self._stack([_mft_pair(system.pupil_grid, mask.grid, sk, dA_pupil) for sk in s])
            # Inverse transform, exp(+2 pi i k.x / s) weighted by the mask cell area / s^2.
            back = [_mft_pair(mask.grid, system.pupil_grid, sk, dA_mask / sk**2, sign=+1) for sk in s]
            self._from_mask = self._stack(back)
            self._spot = self._tensor(1.0 - np.asarray(mask).reshape(mask.grid.shape), torch.float32)
        elif system.coronagraph in ("vortex", "vector-vortex"):
            charges = [system.charge] if system.coronagraph == "vortex" else [system.charge, -system.charge]
            self._vortex = [self._vortex_levels(c, dA_pupil) for c in charges]

    # -- construction -------------------------------------------------------------------
    def _tensor(self, a, dtype=torch.complex64) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=self.device)

    def _stack(self, pairs):
        return self._tensor(np.stack([p[0] for p in pairs])), self._tensor(np.stack([p[1] for p in pairs]))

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
            fwd = self._stack([_mft_pair(sysm.pupil_grid, grid, 1.0, dA_pupil)])
            bwd = self._stack([_mft_pair(grid, sysm.pupil_grid, 1.0, dA, sign=+1)])
            levels.append((fwd, bwd, self._tensor(np.asarray(mask).reshape(grid.shape))))
        return (shape, tf0, self._tensor(tf0)), levels

    # -- propagation --------------------------------------------------------------------
    def _fft_filter(self, field: torch.Tensor, shape, tf_np: np.ndarray, tf_t: torch.Tensor) -> torch.Tensor:
        # A circular convolution on the zero-padded grid commutes with circular shifts, so
        # the pupil may sit at the origin of the padded grid instead of hcipy's centred
        # cutout: the cropped result is identical.
        n = self._n
        if self.device.type == "cpu":  # scipy's pocketfft with threads beats torch's CPU FFT here
            workers = self.fft_workers or torch.get_num_threads()
            padded = np.zeros(field.shape[:-2] + shape, dtype=np.complex64)
            padded[..., :n, :n] = field.numpy()
            spec = scipy.fft.fft2(padded, workers=workers, overwrite_x=True)
            spec *= tf_np
            return torch.from_numpy(scipy.fft.ifft2(spec, workers=workers, overwrite_x=True)[..., :n, :n])
        padded = field.new_zeros(field.shape[:-2] + shape)
        padded[..., :n, :n] = field
        return torch.fft.ifft2(torch.fft.fft2(padded) * tf_t)[..., :n, :n]

    def _apply_vortex(self, field: torch.Tensor, vortex) -> torch.Tensor:
        (shape, tf_np, tf_t), levels = vortex
        W, B, n, _ = field.shape
        flat = field.reshape(1, W * B, n, n)  # achromatic: all wavelengths share the masks
        lyot = self._fft_filter(flat, shape, tf_np, tf_t)
        for (fy, fx), (by, bx), m in levels:
            lyot = lyot + _sep_mft(_sep_mft(flat, fy, fx) * m, by, bx)
        return lyot.reshape(W, B, n, n)

    def _camera_power(self, field: torch.Tensor) -> torch.Tensor:
        if self._lyot_stop is not None:
            field = field * self._lyot_stop
        e = _sep_mft(field, self._cam_y, self._cam_x)
        return e.real.square() + e.imag.square()

    def _propagate_chunk(self, phase: torch.Tensor, coronagraph: bool) -> torch.Tensor:
        # phase (B, n, n), rad at lambda_0 -> fields (W, B, n, n); cos/sin beat torch.polar.
        arg = phase[None] * self._inv_s
        field = torch.complex(self._amplitude * torch.cos(arg), self._amplitude * torch.sin(arg))
        kind = self.system.coronagraph if coronagraph else "none"
        if kind == "lyot":
            (fy, fx), (by, bx) = self._to_mask, self._from_mask
            power = self._camera_power(field - _sep_mft(_sep_mft(field, fy, fx) * self._spot, by, bx))
        elif kind == "vortex":
            power = self._camera_power(self._apply_vortex(field, self._vortex[0]))
        elif kind == "vector-vortex":
            leak = self.system.vvc_leakage
            power = sum(self._camera_power(self._apply_vortex(field, v)) for v in self._vortex) * (0.5 * (1 - leak))
            if leak > 0:
                power = power + leak * self._camera_power(field)
        else:
            power = self._camera_power(field)
        return (power * self._weights).sum(dim=0)

    @torch.no_grad()
    def images(self, phase, coronagraph: bool = True) -> torch.Tensor:
        """Camera images (pixel power, fraction of the pupil power) for a batch of phases.

        Parameters
        ----------
        phase : array-like or Tensor, (B, num_pupil_px**2) or (B, n, n)
            Pupil phases in radians at lambda_0.
        coronagraph : bool
            False gives the unocculted images (Lyot stop kept).

        Returns
        -------
        Tensor, float32, (B, ny, nx)
        """
        n = self._n
        ph = torch.as_tensor(phase, dtype=torch.float32, device=self.device).reshape(-1, n, n)
        out = [self._propagate_chunk(ph[i:i + self.chunk_size], coronagraph) for i in range(0, ph.shape[0], self.chunk_size)]
        return torch.cat(out, dim=0)
