"""Tokyo Drift (the paper's section 3): a network over the last two frames and the DM change.

For any coronagraph (the vortex included) and errors well beyond 1 rad rms. The network
(``lowfc.learning.network``) predicts each mode's magnitude and sign in the current frame
from the current and the previous frame (normalised as its model card says) and the DM
command change between them. Inference runs through ONNX Runtime (one thread by default:
the loop's frames are small); torch stays the training tool.

First frame (no previous frame), or a DM that did not move between the two frames (below
``min_diversity_rad``: the first frame after the loop closes): nothing can be measured;
the estimate asks for a small diversity move (``probe_rad``, a fixed random direction of
``probe_rms_rad``) that the controller adds to the command, and the next frame pairs with this
one. The quality of a TD estimate is the sign head's confidence, mean |2 P(positive) - 1|.

A model whose card has a ``sign_flip_group`` (a vector vortex: one frame does not show the even
modes' common sign) was trained to read those signs up to that flip. The network runs a second
time on the pair reversed in time, which estimates the previous frame's error, and the flip is
set from the two estimates and the DM change (``network.resolve_sign_flip``).

``views="group"`` (the default) averages the estimate over the instrument's frame symmetries that
the card lists (``network.SymmetryViews``: the frames flipped, the DM change and the estimate
signed per mode, all the views in one batch): exactly equivariant, as the optics are, and with
less of the network's error than one view. ``views="half-turn"`` averages the pair and its half
turn only (two views, half the cost); ``views="single"`` reads the pair alone. A card
without symmetries, or with a ``sign_flip_group`` or symmetries whose products hide a sign flip
(a vector vortex), reads a single view either way (``views_used`` says which).

``precision`` says what the graph is: "fp32", the export (the one the parity test holds to
torch), or "int8", its dense layers quantised (``model_dir.quantize_dense_int8``; at batch 1
they are most of the network's time, bound by reading their weights).
``model_dir.load_td_estimator(..., precision=...)`` makes the graph and the estimator together.

The estimator is built from the card and the ONNX bytes (no file access here:
``lowfc.learning.model_dir.read_model`` reads and verifies a model directory).
"""

from __future__ import annotations

import numpy as np

from .card import ModelCard
from .td_inference import VIEWS, HiddenSignFlip, SymmetryViews, pair_estimate, resolve_sign_flip, view_symmetries
from .base import Estimator, ModalEstimate, diversity_probe

__all__ = ["PRECISIONS", "VIEWS", "TokyoDrift", "TokyoDriftEnsemble"]

PRECISIONS = ("fp32", "int8")  # of the dense layers (see the module docstring)


class TokyoDrift(Estimator):
    name = "td"

    def __init__(self, card: ModelCard, onnx_bytes: bytes, probe_rms_rad: float = 0.1, threads: int = 1,
                 probe_seed: int = 0, min_diversity_rad: float = 1e-6, precision: str = "fp32", views: str = "group"):
        import onnxruntime as ort

        ny, nx = card.frame_shape
        super().__init__((ny, nx), card.modes.num_modes, card.modes.first_noll)
        self.card = card
        self.model_name = card.name
        self.norm = card.input_normalisation()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.precision = precision  # what the graph given is: made by model_dir.load_td_estimator
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # ONNX Runtime raises its own types for a malformed graph
            raise ValueError(f"the model's ONNX graph cannot be loaded: {e}") from None
        self._check_graph(ny, nx)
        self.flip_group = card.flip_group()
        if views not in VIEWS:
            raise ValueError(f"views must be one of {', '.join(VIEWS)}, got {views!r}")
        self._views_asked = views
        try:
            self.views = SymmetryViews([] if self.flip_group.size else view_symmetries(card.symmetries(), views),
                                       self.num_modes)
        except HiddenSignFlip:  # trained with symmetries that hide a sign, without --resolve-flip: one view
            self.views = SymmetryViews([], self.num_modes)
        self.probe = diversity_probe(self.num_modes, probe_rms_rad, probe_seed)
        self.min_diversity_rad = float(min_diversity_rad)
        self._last = None  # (the last current frame as given, the buffer holding its input)
        c = self.norm.channels
        self._inputs = [np.empty((1, c, ny, nx), np.float32) for _ in range(2)]
        # The floored contrast of the frame in each input buffer (the difference channel's operand).
        self._contrast = [np.empty((ny, nx), np.float32) for _ in range(2)]
        self._slot = 0
        # The loop's path binds ONNX Runtime to preallocated buffers (no per-frame dict, conversion or
        # output allocation): one binding per input buffer, shared actuation and output buffers.
        self._act = np.empty((1, self.num_modes), np.float32)
        self._mag = np.empty((1, self.num_modes), np.float32)
        self._logit = np.empty((1, self.num_modes), np.float32)
        self._bindings = [self._bind(buf, self._act, self._mag, self._logit) for buf in self._inputs]
        if self.views.size > 1:  # every view of the pair in one batch: its own input, actuation and output buffers
            v = self.views.size
            self._view_in = np.empty((v, c, ny, nx), np.float32)
            self._view_act = np.empty((v, self.num_modes), np.float32)
            self._view_mag, self._view_logit = (np.empty_like(self._view_act) for _ in range(2))
            self._view_binding = self._bind(self._view_in, self._view_act, self._view_mag, self._view_logit)
        if self.flip_group.size:  # the reversed pair: its own input, actuation and output buffers
            self._rev = np.empty((1, c, ny, nx), np.float32)
            self._act_rev, self._mag_rev, self._logit_rev = (np.empty_like(a) for a in (self._act, self._mag, self._logit))
            self._rev_binding = self._bind(self._rev, self._act_rev, self._mag_rev, self._logit_rev)

    @property
    def views_used(self) -> str:
        """The views asked for ("group", "half-turn"), or "single" where the card gives none to average over."""
        return self._views_asked if self.views.size > 1 else "single"

    def _bind(self, frames: np.ndarray, actuation: np.ndarray, magnitude: np.ndarray, logits: np.ndarray):
        b = self.session.io_binding()
        b.bind_cpu_input("frames", frames)
        b.bind_cpu_input("actuation", actuation)
        out_names = [o.name for o in self.session.get_outputs()]
        for name, arr in zip(out_names, (magnitude, logits)):
            b.bind_output(name, "cpu", 0, np.float32, arr.shape, arr.ctypes.data)
        return b

    def _check_graph(self, ny: int, nx: int) -> None:
        """The graph must take what the card says (refused here, not on the first frame of a loop)."""
        shapes = {i.name: list(i.shape) for i in self.session.get_inputs()}
        want = {"frames": [self.norm.channels, ny, nx], "actuation": [self.num_modes]}
        for name, tail in want.items():
            if name not in shapes or shapes[name][1:] != tail:
                raise ValueError(f"the ONNX graph's input {name!r} is {shapes.get(name)}, the card says (batch, "
                                 f"{', '.join(map(str, tail))})")
        try:
            mag, logit = self.session.run(None, {"frames": np.zeros((1, self.norm.channels, ny, nx), np.float32),
                                                 "actuation": np.zeros((1, self.num_modes), np.float32)})
        except Exception as e:
            raise ValueError(f"the ONNX graph does not run: {e}") from None
        if mag.shape != (1, self.num_modes) or logit.shape != (1, self.num_modes):
            raise ValueError(f"the ONNX graph gives {mag.shape} and {logit.shape}, not (1, {self.num_modes}) twice")

    def predict(self, frames: np.ndarray, previous: np.ndarray, dm_change_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched inference: (B, ny, nx) power frames -> (coefficients (B, M), P(positive) (B, M));
        with a sign flip group, its common sign set from the reversed pair."""
        def run(x, a):
            if self.precision == "fp32":
                return self.session.run(None, {"frames": x, "actuation": a})
            # int8 quantises its activations per call over the batch: one pair (its views) a call, as in the loop
            k = self.views.size
            outs = [self.session.run(None, {"frames": x[i:i + k], "actuation": a[i:i + k]}) for i in range(0, len(x), k)]
            return tuple(np.concatenate(o) for o in zip(*outs))

        coeff, logit = pair_estimate(run, self.norm.inputs(frames, previous), dm_change_rad,
                                     self.norm.actuation_scale_rad, self.flip_group, self.views)
        return coeff, 1.0 / (1.0 + np.exp(-logit))

    def first_step(self) -> ModalEstimate:
        return ModalEstimate(np.zeros(self.num_modes), 0.0, False, self.name, {"probe": True, "model": self.model_name},
                             probe_rad=self.probe.copy())

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        last = self._last
        reused = last is not None and previous is not None and last[0] is previous
        # The previous frame was checked when it was the current one: only a new one is checked again.
        p, prev, d = self.check_inputs(frame, None if reused else previous, dm_change_rad if not reused else None)
        if reused:
            d = self.check_change(dm_change_rad)
        # Two input buffers, used in turn: the current frame goes into one; in a loop the previous
        # frame is the array given as the current one last time, whose input is the other buffer.
        slot = self._slot = 1 - self._slot
        c = self.norm.contrast(p, out=self._contrast[slot])
        self.norm.frames_of_contrast(c, out=self._inputs[slot][0, 0])
        self._last = (frame, slot)
        if (prev is None and not reused) or np.linalg.norm(d) < self.min_diversity_rad:
            return self.first_step()
        x = self._inputs[slot]
        if reused:
            x[0, 1] = self._inputs[last[1]][0, 0]
            cp = self._contrast[last[1]]
        else:  # the other buffer's contrast is free: only this slot is ever reused
            cp = self.norm.contrast(prev, out=self._contrast[1 - slot])
            self.norm.frames_of_contrast(cp, out=x[0, 1])
        if self.norm.channels == 3:
            self.norm.difference(c, cp, out=x[0, 2])
        np.divide(d, self.norm.actuation_scale_rad, out=self._act[0], casting="same_kind")
        if self.views.size > 1:
            self.views.stack(x, self._act, self._view_in, self._view_act)
            self.session.run_with_iobinding(self._view_binding)
            c, logit = (v[0] for v in self.views.mean(self._view_mag, self._view_logit))
        else:
            self.session.run_with_iobinding(self._bindings[slot])
            logit = self._logit[0].astype(np.float64)
            c = self._mag[0].astype(np.float64) * np.where(logit >= 0, 1.0, -1.0)
        if self.flip_group.size:
            r = self._rev[0]
            r[0], r[1] = x[0, 1], x[0, 0]
            if self.norm.channels == 3:
                np.negative(x[0, 2], out=r[2])
            np.negative(self._act, out=self._act_rev)
            self.session.run_with_iobinding(self._rev_binding)
            lr = self._logit_rev[0].astype(np.float64)
            previous_estimate = self._mag_rev[0].astype(np.float64) * np.where(lr >= 0, 1.0, -1.0)
            c = resolve_sign_flip(c[None], previous_estimate[None], d[None], self.flip_group)[0]
        confidence = float(np.mean(np.tanh(0.5 * np.abs(logit))))  # mean |2 P(positive) - 1|, in [0, 1]
        return ModalEstimate(c, confidence, True, self.name, {"model": self.model_name, "precision": self.precision,
                                                              "views": self.views.size})


class TokyoDriftEnsemble(Estimator):
    """The mean of several Tokyo Drift models' estimates of the same frames (an ensemble).

    Networks trained apart err apart: the mean of their estimates has the errors each model makes
    on its own, averaged. Every member sees the same frames and DM change; a member that cannot
    measure (the first frame, a DM that did not move) asks for the same probe as the others, and
    the first member's probe is the ensemble's. The quality is the members' mean confidence.
    Each member costs its own inference: K members, K times one model's time.
    """

    name = "td"

    def __init__(self, members: list[TokyoDrift]):
        if len(members) < 2:
            raise ValueError(f"an ensemble takes at least two models, got {len(members)}")
        first = members[0]
        for m in members[1:]:
            if (tuple(m.frame_shape), m.num_modes, m.first_noll) != (tuple(first.frame_shape), first.num_modes,
                                                                     first.first_noll):
                raise ValueError(f"model {m.model_name!r} reads {tuple(m.frame_shape)} frames for {m.num_modes} modes "
                                 f"from Noll {m.first_noll}, {first.model_name!r} {tuple(first.frame_shape)} for "
                                 f"{first.num_modes} from Noll {first.first_noll}: an ensemble's models share them")
        super().__init__(first.frame_shape, first.num_modes, first.first_noll)
        self.members = list(members)
        self.model_name = "+".join(str(m.model_name) for m in members)
        self.precision = first.precision
        self.views_used = first.views_used if all(m.views_used == first.views_used for m in members) else "mixed"
        self.norm = first.norm  # the first member's map, for callers that show what TD reads

    def predict(self, frames: np.ndarray, previous: np.ndarray, dm_change_rad: np.ndarray):
        outs = [m.predict(frames, previous, dm_change_rad) for m in self.members]
        return np.mean([c for c, _ in outs], axis=0), np.mean([p for _, p in outs], axis=0)

    def first_step(self) -> ModalEstimate:
        e = self.members[0].first_step()
        return ModalEstimate(e.coefficients_rad, 0.0, False, self.name, {"probe": True, "model": self.model_name},
                             probe_rad=e.probe_rad)

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        # The first member checks the inputs (a bad frame raises before any member's state changes).
        outs = [m.estimate(frame, previous, dm_change_rad, mask) for m in self.members]
        if any(o.probe_rad is not None for o in outs):
            return self.first_step()
        return ModalEstimate(np.mean([o.coefficients_rad for o in outs], axis=0),
                             float(np.mean([o.quality for o in outs])), all(o.sign_resolved for o in outs),
                             self.name, {"model": self.model_name, "members": len(outs), "precision": self.precision,
                                         "views": [m.views.size for m in self.members]})
