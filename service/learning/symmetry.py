"""Symmetries of an instrument that map one training pair onto another, found numerically.

A pupil symmetric under a flip or a half turn (Keck's hexagons, a circular Lyot stop, a charge-2
vortex...) makes some transforms of the pupil phase show up as a plain flip of the camera frame:

- a half turn of the phase, phi(-x), gives the frame turned by half a turn;
- the conjugate field of a flipped phase, -phi(-x, y), gives the frame flipped along the other
  axis (conjugation inverts the focal plane), and the same for y.

Each such transform maps the corrected modes onto themselves with a sign per mode (Zernike
parity), and it maps the DM change in the same way. A training pair (frames, actuation, target)
then has up to three twins that are exactly as valid: the frames flipped, the actuation and the
target multiplied by the mode signs. ``find_symmetries`` keeps the transforms that hold for the
given instrument: its frames must agree to ``rtol`` of the peak for random aberrations, and the
mode map must be a signed identity. What breaks a symmetry for one sample (a shifted Lyot stop,
a pupil shift) is randomised symmetrically by the recipe, so the twins stay in the distribution.
Training uses them as augmentation (``train.TrainSettings.augment``); the card lists them.
"""

from __future__ import annotations


import numpy as np
import torch

from ..estimators.td_inference import FrameSymmetry

__all__ = ["find_symmetries", "apply_symmetries", "training_symmetries", "invisible_sign_flip",
           "training_flip_group"]


# Pupil transforms on the (y, x) pupil array, and the camera flips they may show up as.
_PUPIL = {
    "half turn": lambda p: p[::-1, ::-1],
    "conjugate, x flip": lambda p: -p[:, ::-1],
    "conjugate, y flip": lambda p: -p[::-1, :],
    "x flip": lambda p: p[:, ::-1],
    "y flip": lambda p: p[::-1, :],
    "conjugate": lambda p: -p,
}
_FRAME_FLIPS = ((0,), (1,), (0, 1))  # axes of a (ny, nx) frame: y, x, both (the half turn)


def _mode_signs(instrument, transform, n: int, atol: float) -> np.ndarray | None:
    """The signs s with transform(Z_j) = s_j Z_j for every corrected mode, or None."""
    modes = instrument.phases(np.eye(instrument.num_modes), include_extra=False).numpy()
    images = np.array([np.ascontiguousarray(transform(m.reshape(n, n))).ravel() for m in modes])
    coeff = np.linalg.lstsq(modes.T, images.T, rcond=None)[0]  # column j: the image of mode j
    signs = np.round(np.diag(coeff))
    if not np.all(np.abs(signs) == 1) or np.abs(coeff - np.diag(signs)).max() > atol:
        return None
    return signs


def find_symmetries(instrument, rms_rad=(0.3, 1.5), rtol: float = 1e-3, seed: int = 0) -> list[FrameSymmetry]:
    """The transforms above that hold for ``instrument`` (its nominal optics, monochromatic or not).

    A transform holds when, for a random aberration at each rms of ``rms_rad`` with a random
    higher-order part, the frame of the transformed phase equals a flip of the original frame to
    ``rtol`` of its peak, and the corrected modes map onto themselves with signs.
    """
    n = int(round(np.sqrt(instrument.system.pupil_grid.size)))
    rng = np.random.default_rng(seed)
    phases = []
    for r in rms_rad:
        ph = instrument.phases(instrument.random_aberration(r, rng)[None], include_extra=False).numpy()[0]
        ph = ph + 0.1 * r * rng.normal(size=ph.size) * (np.abs(ph) > 0)  # outside the modes too
        phases.append(ph.reshape(n, n))

    def frames(ph_list):
        x = torch.as_tensor(np.array([np.ascontiguousarray(p).ravel() for p in ph_list]), dtype=torch.float32)
        return instrument.propagator.images(x).numpy()

    base = frames(phases)
    out = []
    for name, tr in _PUPIL.items():
        signs = _mode_signs(instrument, tr, n, atol=1e-4)
        if signs is None:
            continue
        moved = frames([tr(p) for p in phases])
        for axes in _FRAME_FLIPS:
            err = max(np.abs(m - np.flip(b, axes)).max() / b.max() for m, b in zip(moved, base))
            if err <= rtol:
                out.append(FrameSymmetry(name, axes, tuple(float(s) for s in signs)))
                break
    return out


def apply_symmetries(frames: torch.Tensor, actuation: torch.Tensor, target: torch.Tensor,
                     symmetries: list[FrameSymmetry], generator: torch.Generator):
    """Each sample of a batch (frames (B, C, ny, nx)) mapped by a random element of
    {identity} + ``symmetries`` (new tensors; the inputs are not changed)."""
    if not symmetries:
        return frames, actuation, target
    pick = torch.randint(0, len(symmetries) + 1, (frames.shape[0],), generator=generator)
    frames, actuation, target = frames.clone(), actuation.clone(), target.clone()
    for k, s in enumerate(symmetries, start=1):
        sel = pick == k
        if not bool(sel.any()):
            continue
        frames[sel], actuation[sel], target[sel] = s.apply(frames[sel], actuation[sel], target[sel])
    return frames, actuation, target


def training_symmetries(instrument, settings) -> list[FrameSymmetry]:
    """What ``train`` augments with under ``settings`` (``TrainSettings``): the instrument's
    symmetries with ``augment``, none without; an instrument with none cannot be augmented."""
    if not settings.augment:
        return []
    found = find_symmetries(instrument)
    if not found:
        raise ValueError(f"--augment: the instrument {instrument.config.name} has no frame symmetry to use")
    return found


def invisible_sign_flip(symmetries) -> tuple[int, ...]:
    """The corrected modes (0-based positions) whose common sign flip leaves every frame as it is.

    Two symmetries with the same frame flip map a phase onto two phases with one frame; their
    mode signs' product is then a flip of the modes that a single frame cannot see. A vector
    vortex (charges +l and -l in its two polarisations) has the conjugate and the half turn
    both showing as the frame's half turn: the even modes' common sign is invisible, as for
    Fast and Furious without a coronagraph, and only the pair of frames and the DM change
    between them can tell it. Empty when no two symmetries share a frame flip; more than one
    independent hidden flip is refused.
    """
    by_axes: dict[tuple[int, ...], np.ndarray] = {}
    found: set[tuple[int, ...]] = set()
    for s in symmetries:
        signs = np.asarray(s.mode_signs)
        other = by_axes.setdefault(tuple(s.frame_axes), signs)
        if other is not signs and np.any(other * signs < 0):
            found.add(tuple(int(j) for j in np.flatnonzero(other * signs < 0)))
    if len(found) > 1:
        raise ValueError(f"the frames hide more than one sign flip ({sorted(found)}); one common flip is handled")
    return found.pop() if found else ()


def training_flip_group(instrument, settings, symmetries=()) -> tuple[int, ...]:
    """What ``train`` scores up to a flip under ``settings``: with ``resolve_flip``, the hidden flip
    of the instrument's frames (``symmetries``, or found here); none without. An instrument whose
    frames show every sign is refused."""
    if not settings.resolve_flip:
        return ()
    group = invisible_sign_flip(list(symmetries) or find_symmetries(instrument))
    if not group:
        raise ValueError(f"--resolve-flip: every sign of {instrument.config.name}'s corrected modes shows in one "
                         f"frame (no two frame symmetries share a flip); train without it")
    return group


