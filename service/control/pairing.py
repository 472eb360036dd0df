"""The Fast and Furious pair of a frame: which earlier frame, and what DM change, it is estimated with.

The daemon's pipeline and ``lowfc replay`` pair frames the same way: with the latest frame, or,
when that frame was under the same DM command, with the latest one before it taken under another
command. A camera faster than the DM repeats a DM state, and two frames of one state have no
diversity.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FramePairing"]


class FramePairing:
    """Remembers (power, command in effect, mask) of the latest frames; ``pair`` gives the one to use."""

    def __init__(self):
        self.forget()

    def forget(self) -> None:
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self._before: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None

    def pair(self, in_effect: np.ndarray | None):
        """(previous power, DM change to this frame, previous mask), or (None, None, None) where there is
        none (no earlier frame, or this frame's command unknown)."""
        if in_effect is None:
            return None, None, None
        p = self._previous
        p = p if p is None or not np.array_equal(p[1], in_effect) else self._before
        return (None, None, None) if p is None else (p[0], in_effect - p[1], p[2])

    def remember(self, power: np.ndarray, in_effect: np.ndarray | None, mask=None) -> None:
        """The frame just used; a frame under an unknown command breaks the chain (nothing pairs with it)."""
        if in_effect is None:
            self.forget()
            return
        p = self._previous
        if p is not None and not np.array_equal(p[1], in_effect):
            self._before = p
        self._previous = (power, np.asarray(in_effect), mask)


class FrameAverager:
    """``frames`` consecutive frames under one DM command averaged into the frame an estimate is made from (as
    the Keck software and TD's authors do in speckle noise): ``add`` returns (mean power, union of the masks)
    when the last of them arrives, None before. A frame under another command than those it holds starts the
    average again; once an estimate's command has been replaced (``consumed``), late frames under it are
    skipped, not averaged into the next estimate."""

    def __init__(self, frames: int = 1):
        self.forget()
        self.set_frames(frames)

    def set_frames(self, frames: int) -> None:
        """A new count; the average in progress starts again (a late frame under a replaced command stays skipped)."""
        if not 1 <= int(frames) <= 1000:
            raise ValueError(f"frames_per_estimate must be in 1-1000, got {frames}")
        self.frames = int(frames)
        self._sum, self._mask, self._command, self._count = None, None, None, 0

    def forget(self) -> None:
        self._sum: np.ndarray | None = None
        self._mask: np.ndarray | None = None
        self._command: np.ndarray | None = None
        self._count = 0
        self._consumed: np.ndarray | None = None
        self.skipped = 0  # frames under a command already estimated and replaced

    @property
    def held(self) -> int:
        """Frames of the average in progress."""
        return self._count

    def add(self, power: np.ndarray, in_effect: np.ndarray | None, mask: np.ndarray | None = None):
        if self.frames == 1:
            return power, mask
        if in_effect is None:  # the DM state is unknown: nothing to average with; the loop handles the frame
            self._sum, self._mask, self._command, self._count = None, None, None, 0
            return power, mask
        if in_effect is not None and self._consumed is not None and np.array_equal(in_effect, self._consumed):
            self.skipped += 1
            return None
        same = (self._sum is not None and in_effect is not None and self._command is not None
                and np.array_equal(in_effect, self._command))
        if not same:
            self._sum, self._mask, self._count = None, None, 0
            self._command = None if in_effect is None else np.array(in_effect, dtype=np.float64)
        self._sum = np.array(power, dtype=np.float64) if self._sum is None else self._sum + power
        if mask is not None:
            self._mask = mask.copy() if self._mask is None else (self._mask | mask)
        self._count += 1
        if self._count < self.frames:
            return None
        out, m = self._sum / self._count, self._mask
        self._sum, self._mask, self._count = None, None, 0
        return out, m

    def consumed(self, command: np.ndarray | None) -> None:
        """The command an estimate was made under has been replaced by a new one."""
        self._consumed = None if command is None else np.array(command, dtype=np.float64)
