"""Tokyo Drift for capture, the model-based fit for refinement: the ``hybrid`` algorithm.

Every frame goes through Tokyo Drift (half a millisecond). While TD's estimated residual is
above ``switch_rms_rad`` the loop follows TD alone: far from the solution the network's
capture range is what counts, and the model-based fit would start in the wrong basin. Below
it, the model-based fit refines, seeded with TD's estimate (and with its own estimate of the
previous frame propagated through the DM change); the lowest two-frame misfit wins, so the fit
is never worse than TD's estimate by the frames' measure. The model's fit removes what limits
TD near convergence: the network's imprecision, and the bias of aberrations it never saw
(higher orders, fitted as extra modes when the model has them).
"""

from __future__ import annotations

from dataclasses import replace

from .base import Estimator, ModalEstimate
from .model_based import ModelBased

__all__ = ["Hybrid"]


class Hybrid(Estimator):
    name = "hybrid"

    def __init__(self, td: Estimator, model: ModelBased, switch_rms_rad: float = 1.0):
        if tuple(td.frame_shape) != tuple(model.frame_shape) or td.num_modes != model.num_modes:
            raise ValueError(f"TD ({td.frame_shape}, {td.num_modes} modes) and the model ({model.frame_shape}, "
                             f"{model.num_modes} modes) do not describe the same loop")
        td_modes = getattr(getattr(td, "card", None), "modes", None)  # a loaded model's card says its basis
        if td_modes is not None and td_modes.basis != model.op.basis:
            raise ValueError(f"TD's model estimates {td_modes.basis} modes, the model-based fit {model.op.basis} "
                             "modes: not the same loop")
        if switch_rms_rad <= 0:
            raise ValueError(f"switch_rms_rad must be positive, got {switch_rms_rad}")
        super().__init__(td.frame_shape, td.num_modes, td.first_noll)
        self.td = td
        self.model = model
        self.switch_rms_rad = float(switch_rms_rad)

    @property
    def model_name(self):
        return getattr(self.td, "model_name", None)

    def memory(self):
        return {"td": self.td.memory(), "model": self.model.memory()}

    def restore_memory(self, memory) -> None:
        self.td.restore_memory(memory["td"])
        self.model.restore_memory(memory["model"])

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        t = self.td.estimate(frame, previous, dm_change_rad, mask)
        td_rms = t.residual_rms_rad
        if t.probe_rad is not None and previous is not None:
            # TD cannot measure without a DM move; the model can, from its propagated estimate
            # (a converged loop whose DM has stopped moving). It probes itself if it cannot.
            m = self.model.estimate(frame, previous, dm_change_rad, mask)
            return replace(m, algorithm=self.name, info={**m.info, "stage": "refine", "model": self.model_name})
        if t.probe_rad is not None or td_rms > self.switch_rms_rad:
            # Capture: TD alone; the model remembers TD's estimate as its start for the next frame.
            self.model.remember(frame, self.model.full(t.coefficients_rad))
            return replace(t, algorithm=self.name, info={**t.info, "stage": "capture", "td_rms_rad": td_rms})
        m = self.model.estimate(frame, previous, dm_change_rad, mask, seeds=(t.coefficients_rad,), hold=False)
        if m.info["poor_fit"]:  # the fit does not explain the frames yet: TD's estimate, the model refines on
            return replace(t, algorithm=self.name, info={**t.info, "stage": "capture", "td_rms_rad": td_rms,
                                                          "model_chi2": m.info["chi2"]})
        return replace(m, algorithm=self.name, info={**m.info, "stage": "refine", "td_rms_rad": td_rms,
                                                      "model": self.model_name})
