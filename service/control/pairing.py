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
