"""The machinery shared by F&F and 2F2F: even/odd split, sign equation, modal fits.

Notation (Korkiakoski et al. 2014; the paper's section 2): the image is split into its even
and odd parts under the point reflection of the flip-symmetric camera grid,
p_e = (p + p~)/2, p_o = (p - p~)/2. With E = x + Y + iV (x real-even reference field,
Y = sum_odd c_k y_k real-odd, V = sum_even c_k v_k real-even):

    p_o = 2 x Y                      (odd image equation)
    p_e = x^2 + Y^2 + V^2            (even image equation: V only up to its sign)
    p'_e - p_e = 2 Y Y_d + Y_d^2 + 2 V V_d + V_d^2   (sign equation, diffp)

where p' is the previous frame, taken with the phase phi + phi_d; with the Instrument's
convention (residual = aberration + command) phi_d = -(DM change) between the two frames.
"""

from __future__ import annotations

import numpy as np

from .model import LinearFieldModel

__all__ = ["SequentialCore"]


class SequentialCore:
    """Precomputed operators on a LinearFieldModel, and the solves both estimators use."""

    def __init__(self, model: LinearFieldModel, regularisation: float = 1e-3, sign_threshold: float = 0.05):
        self.model = model
        self.flip = model.flip
        self.x = model.x
        self.x2 = model.x**2
        self.io = np.flatnonzero(model.odd)
        self.ie = np.flatnonzero(~model.odd)
        self.Y_modes = np.ascontiguousarray(model.y[:, self.io])
        self.V_modes = np.ascontiguousarray(model.v[:, self.ie])
        self.eps = regularisation * float(self.x2.max())
        self.sign_threshold = sign_threshold
        # Least-squares operators for the unmasked case, computed once.
        self.pinv_Y = np.linalg.pinv(self.Y_modes)
        self.pinv_V = np.linalg.pinv(self.V_modes)
        self.odd_design = 2.0 * self.x[:, None] * self.Y_modes
        self.pinv_odd = np.linalg.pinv(self.odd_design)
        self.Rr = np.ascontiguousarray(model.R.real)
        self.Ri = np.ascontiguousarray(model.R.imag)
        self.Rr32, self.Ri32 = self.Rr.astype(np.float32), self.Ri.astype(np.float32)
        self._gram_cache = {id(d): (d, d.T @ d) for d in (self.Y_modes, self.V_modes, self.odd_design)}

    # -- pieces ------------------------------------------------------------------------
    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pf = p[self.flip]
        return 0.5 * (p + pf), 0.5 * (p - pf)

    def diversity_fields(self, dm_change: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Y_d, V_d) of the phase diversity phi_d = -(DM change)."""
        d = -dm_change
        return self.Y_modes @ d[self.io], self.V_modes @ d[self.ie]

    def has_even_diversity(self, V_d: np.ndarray) -> bool:
        return float(np.max(np.abs(V_d))) > 1e-6 * max(float(np.sqrt(self.x2.max())), 1e-30)

    def lstsq(self, design: np.ndarray, target: np.ndarray, keep: np.ndarray | None, pinv: np.ndarray | None = None):
        """Least squares over the kept pixels (precomputed pseudo-inverse when none is masked).

        With a mask, the normal equations: the designs have a few tens of well-separated modal
        columns, so (A^T A) c = A^T b is accurate. For the fixed designs the Gram matrix of all
        pixels is cached and the few masked pixels are subtracted from it, so a saturated core
        costs almost nothing per frame.
        """
        if keep is None and pinv is not None:
            return pinv @ target
        if keep is None:
            gram, rhs = design.T @ design, design.T @ target
        else:
            full = self._gram_cache.get(id(design)) if pinv is not None else None
            if full is not None and full[0] is design:
                dropped = ~keep
                a = design[dropped]
                gram = full[1] - a.T @ a
                rhs = design.T @ np.where(keep, target, 0.0)
            else:
                a = design[keep]
                gram, rhs = a.T @ a, a.T @ target[keep]
        ridge = 1e-12 * float(np.trace(gram)) / max(len(gram), 1)
        return np.linalg.solve(gram + ridge * np.eye(len(gram)), rhs)

    def even_from_quadratic(self, S: np.ndarray, keep: np.ndarray | None, iterations: int = 6) -> np.ndarray:
        """Even coefficients from V^2 = S alone (one frame): the global sign is arbitrary.

        Start from the leading eigenvector of V_modes^T diag(S) V_modes (exact when S is the
        square of one modal field), then Gauss-Newton on the even equation. The sign is set
        so that the largest coefficient is positive: a convention, not a measurement.
        """
        Vm = self.V_modes if keep is None else self.V_modes[keep]
        s = S if keep is None else S[keep]
        m = Vm.T @ (np.clip(s, 0, None)[:, None] * Vm)
        w, u = np.linalg.eigh(m)
        u = u[:, -1]
        f = Vm @ u
        denom = float(np.sum(f**4))
        c = u * np.sqrt(max(float(np.sum(s * f**2)), 0.0) / denom) if denom > 0 else np.zeros(len(self.ie))
        c = self.gauss_newton_even(s, Vm, c, iterations)
        k = int(np.argmax(np.abs(c))) if c.size else 0
        return -c if c.size and c[k] < 0 else c

    @staticmethod
    def gauss_newton_even(s: np.ndarray, Vm: np.ndarray, c: np.ndarray, iterations: int) -> np.ndarray:
        """Minimise sum (s - (Vm c)^2)^2 by damped Gauss-Newton from c."""
        lam = 1e-3
        f = Vm @ c
        cost = float(np.sum((s - f * f) ** 2))
        for _ in range(iterations):
            J = 2.0 * f[:, None] * Vm
            H = J.T @ J
            g = J.T @ (s - f * f)
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-30), g)
            c_new = c + step
            f_new = Vm @ c_new
            cost_new = float(np.sum((s - f_new * f_new) ** 2))
            if cost_new < cost:
                c, f, cost, lam = c_new, f_new, cost_new, lam / 3
            else:
                lam *= 4
        return c

    def assemble(self, c_odd: np.ndarray, c_even: np.ndarray) -> np.ndarray:
        c = np.zeros(self.model.num_modes)
        c[self.io] = c_odd
        c[self.ie] = c_even
        return c

    def model_image(self, c: np.ndarray) -> np.ndarray:
        er, ei = self.x + self.Rr @ c, self.Ri @ c
        return er * er + ei * ei

    def quality(self, p: np.ndarray, c: np.ndarray, keep: np.ndarray | None) -> float:
        r = p - self.model_image(c)
        if keep is not None:
            r, p = r[keep], p[keep]
        return float(max(0.0, 1.0 - np.sum(r * r) / max(np.sum(p * p), 1e-300)))

    def levenberg_marquardt(self, frames, c: np.ndarray, keep: np.ndarray | None, iterations: int) -> tuple[np.ndarray, int]:
        """Fit c to one or two frames with the linear field model |x + R (c + offset)|^2.

        ``frames`` is a list of (image, modal offset of that frame's phase from the current).
        Damped Gauss-Newton (Levenberg-Marquardt) from c; returns the fit and its iterations.
        """
        Rr, Ri, x = self.Rr, self.Ri, self.x
        if keep is not None:
            Rr, Ri, x = Rr[keep], Ri[keep], x[keep]
            frames = [(p[keep], off) for p, off in frames]

        def residuals(cc):
            out = []
            for p, off in frames:
                a = cc + off
                er, ei = x + Rr @ a, Ri @ a
                out.append((p - (er * er + ei * ei), er, ei))
            return out

        lam = 1e-3
        state = residuals(c)
        cost = sum(float(r @ r) for r, _, _ in state)
        Rr32, Ri32 = (Rr.astype(np.float32), Ri.astype(np.float32)) if keep is not None else (self.Rr32, self.Ri32)
        done = 0
        for done in range(1, iterations + 1):
            # Jacobian of |E|^2 for the frames stacked, in float32 (the step only needs a
            # well-conditioned direction; costs and residuals stay float64).
            J = np.concatenate([er.astype(np.float32)[:, None] * Rr32 + ei.astype(np.float32)[:, None] * Ri32
                                for _, er, ei in state])
            r = np.concatenate([r for r, _, _ in state]).astype(np.float32)
            H = 4.0 * (J.T @ J).astype(np.float64)
            g = 2.0 * (J.T @ r).astype(np.float64)
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-30), g)
            trial = residuals(c + step)
            trial_cost = sum(float(r @ r) for r, _, _ in trial)
            if trial_cost < cost:
                converged = cost - trial_cost < 1e-8 * cost
                c, state, cost, lam = c + step, trial, trial_cost, lam / 3
                if converged:
                    break
            else:
                lam *= 4
        return c, done
