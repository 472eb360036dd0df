"""2 Fast 2 Furious: F&F through a symmetric amplitude coronagraph (the paper's section 2).

The pupil A becomes the real-even system function X = M F^-1{C F{A}} (C the focal-plane mask
transmission, M the Lyot stop). The paper found direct inversion of the odd, even and sign
equations poor and fitted the Zernike coefficients numerically; so does this estimator:

1. odd image equation, as a linear least-squares fit of the odd coefficients:
   p_o = 2 x sum_odd c_k y_k (over all pixels, no pointwise division by the dark x);
2. sign equation (with a previous frame and an even diversity), linear in the even
   coefficients given Y: p'_e - p_e - 2 Y Y_d - Y_d^2 - V_d^2 = 2 V_d sum_even c_k v_k;
   first frame: the even image equation alone, fitted with an arbitrary global sign;
3. the even image equation refines the even magnitudes (damped Gauss-Newton from step 2);
4. a Levenberg-Marquardt fit of all coefficients to the current and previous frames with
   the linear field model |x + R (c + offset)|^2: the numerical fit.

Two models (``variant``): ``literal`` takes R_k = i F{X Z_k} as the paper's substitution
says; ``exact`` (default) takes the coronagraph's exact linear response of each mode,
R_k = Camera(M F^-1{C F{i A Z_k}}). ``docs/results.md`` has the campaign that chose it.
"""

from __future__ import annotations

import numpy as np

from .base import Estimator, ModalEstimate
from .model import LinearFieldModel, build_linear_model
from .sequential import SequentialCore

__all__ = ["TwoFastTwoFurious"]


class TwoFastTwoFurious(Estimator):
    """2F2F over a linear field model of a symmetric amplitude coronagraph."""

    name = "2f2f"
    quality_is_fit = True  # the fraction of the frame the linear field model explains

    def __init__(self, model: LinearFieldModel, *, fit_iterations: int = 3, even_iterations: int = 4,
                 sign_threshold: float = 0.05, first_step: str = "fit"):
        super().__init__(model.shape, model.num_modes, model.first_noll)
        if first_step not in ("fit", "sign-of-x"):
            raise ValueError(f"first_step must be 'fit' or 'sign-of-x', got {first_step!r}")
        self.first_step = first_step
        self.core = SequentialCore(model, sign_threshold=sign_threshold)
        self.variant = model.variant
        self.fit_iterations = int(fit_iterations)
        self.even_iterations = int(even_iterations)

    @classmethod
    def from_instrument(cls, instrument, variant: str = "exact", **options) -> "TwoFastTwoFurious":
        return cls(build_linear_model(instrument, variant), **options)

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        p, prev, d = self.check_inputs(frame, previous, dm_change_rad)
        core = self.core
        p = p.ravel()
        keep = None
        if mask is not None:
            m = np.asarray(mask, dtype=bool).ravel()
            keep = ~(m | m[core.flip])
        pe, po = core.split(p)
        c_odd = core.lstsq(core.odd_design, po, keep, core.pinv_odd)
        Y = core.Y_modes @ c_odd
        S = pe - core.x2 - Y * Y
        frames = [(p, np.zeros(self.num_modes))]
        resolved = False
        if prev is not None:
            prev = prev.ravel()
            Y_d, V_d = core.diversity_fields(d)
            frames.append((prev, -d))
            if core.has_even_diversity(V_d):
                pe_prev, _ = core.split(prev)
                lhs = pe_prev - pe - 2 * Y * Y_d - Y_d**2 - V_d**2
                c_even = core.lstsq(2.0 * V_d[:, None] * core.V_modes, lhs, keep)
                Vm = core.V_modes if keep is None else core.V_modes[keep]
                c_even = core.gauss_newton_even(S if keep is None else S[keep], Vm, c_even, self.even_iterations)
                resolved = True
        if not resolved:
            if self.first_step == "fit":
                c_even = core.even_from_quadratic(S, keep, self.even_iterations)
            else:
                c_even = core.lstsq(core.V_modes, np.sign(core.x) * np.sqrt(np.abs(S)), keep, core.pinv_V)
        c0 = core.assemble(c_odd, c_even)
        c, iters = core.levenberg_marquardt(frames, c0, keep, self.fit_iterations)
        return ModalEstimate(c, core.quality(p, c, keep), resolved, self.name,
                             {"variant": self.variant, "fit_iterations": iters,
                              "pixels": int(p.size if keep is None else keep.sum())})
