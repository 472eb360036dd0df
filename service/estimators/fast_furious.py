"""Fast and Furious (Keller et al. 2012; Korkiakoski et al. 2014; Bos et al. 2020).

For a real-even pupil without a coronagraph. Pointwise, as the algorithm is defined:

1. odd field  y = x p_o / (2 x^2 + eps), eps = regularisation * max(x^2);
2. even magnitude |v| = sqrt(|p_e - x^2 - y^2|);
3. even sign from the previous frame and the known diversity:
   sign[(p'_e - p_e - v_d^2 - y_d^2 - 2 y y_d) / (2 v_d)], where |v_d| is large enough;
4. projection of (y, v) on the modes' responses (least squares), giving the coefficients.

First frame (no previous frame, or a DM change with no even part): the even signs cannot be
known. ``first_step='sign-of-x'`` (default) takes v = |v| sign(x) pointwise, the choice of the
published implementations (Bos et al. 2020; pripy); ``first_step='fit'`` fits the even
coefficients to |v|^2 alone, leaving one arbitrary global sign. ``lowfc evaluate first-step``
compares them (``docs/results.md``). Either way the estimate says so
(``sign_resolved`` False) and the controller takes a cautious first step, whose even part is
the diversity that resolves the sign on the next frame.
"""

from __future__ import annotations

import numpy as np

from . import registry
from .base import Estimator, ModalEstimate
from .model import LinearFieldModel, build_linear_model
from .sequential import SequentialCore

__all__ = ["FastAndFurious"]


class FastAndFurious(Estimator):
    """Classic F&F over a linear field model (no coronagraph: X = A)."""

    name = "ff"
    quality_is_fit = True  # the fraction of the frame the linear field model explains

    def __init__(self, model: LinearFieldModel, regularisation: float = 1e-3, sign_threshold: float = 0.05,
                 first_step: str = "sign-of-x"):
        super().__init__(model.shape, model.num_modes, model.first_noll)
        if first_step not in ("fit", "sign-of-x"):
            raise ValueError(f"first_step must be 'fit' or 'sign-of-x', got {first_step!r}")
        self.core = SequentialCore(model, regularisation, sign_threshold)
        self.first_step = first_step

    @classmethod
    def from_instrument(cls, instrument, **options) -> "FastAndFurious":
        if instrument.system.coronagraph != "none":
            raise ValueError(f"F&F is defined without a coronagraph; this instrument has "
                             f"{instrument.system.coronagraph!r}: use {registry.suggest(instrument.system.coronagraph, 'ff')}")
        return cls(build_linear_model(instrument, "exact"), **options)

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        p, prev, d = self.check_inputs(frame, previous, dm_change_rad)
        core = self.core
        p = p.ravel()
        keep = None if mask is None else ~(np.asarray(mask, dtype=bool).ravel() | np.asarray(mask, bool).ravel()[core.flip])
        pe, po = core.split(p)
        y = core.x * po / (2 * core.x2 + core.eps)
        c_odd = core.lstsq(core.Y_modes, y, keep, core.pinv_Y)
        v_abs = np.sqrt(np.abs(pe - core.x2 - y * y))
        resolved = False
        if prev is not None:
            y_d, v_d = core.diversity_fields(d)
            if core.has_even_diversity(v_d):
                pe_prev, _ = core.split(prev.ravel())
                num = pe_prev - pe - v_d**2 - y_d**2 - 2 * y * y_d
                usable = np.abs(v_d) > core.sign_threshold * np.abs(v_d).max()
                keep_even = usable if keep is None else usable & keep
                v = np.sign(num * v_d) * v_abs  # sign(num / (2 v_d))
                c_even = core.lstsq(core.V_modes, v, keep_even, core.pinv_V)
                resolved = True
        if not resolved:
            if self.first_step == "fit":
                c_even = core.even_from_quadratic(v_abs**2, keep)
            else:
                c_even = core.lstsq(core.V_modes, np.sign(core.x) * v_abs, keep, core.pinv_V)
        c = core.assemble(c_odd, c_even)
        return ModalEstimate(c, core.quality(p, c, keep), resolved, self.name,
                             {"pixels": int(p.size if keep is None else keep.sum())})
