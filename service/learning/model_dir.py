"""A trained model is a directory: ``card.json`` and ``weights.safetensors``.

The card says what the model is for (preset, instrument configuration, modes, frame shape), how
its inputs are normalised, what data and training made it (recipe, pairs, seconds, hardware),
the exact command that retrains it, the campaign metrics, and the SHA-256 of the weights.
Loading checks the hash (a corrupted or truncated file is refused) and, through
``check_matches``, that the card fits the running instrument, naming the field that differs.
Weights are safetensors (never a pickle). The loop runs the network's ONNX graph through ONNX
Runtime: exported from the weights on the model's first load into a cache (``onnx_graph``: one
file a set of weights, under ``LOWFC_CACHE_DIR``, by default ``$XDG_CACHE_HOME/lowfc`` or
``~/.cache/lowfc``), checked against its own hash on every load and rebuilt when it does not match
or the weights change; ``lowfc models export`` builds it ahead. A directory of an older format
that carries its own ``model.onnx`` (listed, with its hash, in the card) is run from that file.
Every file read from a model directory must resolve (symbolic links followed) inside that
directory, and ``list_models`` lists an entry of the models directory that resolves outside it
as refused (with an ``error``), never reading it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import torch

from ..estimators.card import CARD_FORMAT, SCHEMA_VERSION, CardError, ModelCard
from .network import NetworkConfig, TokyoDriftNet

__all__ = ["CARD", "ModelDirectoryError", "check_matches", "export_onnx", "load_card", "load_network", "load_td",
           "load_td_estimator", "onnx_cache_dir", "onnx_graph", "quantize_dense_int8", "read_model", "save_model",
           "list_models", "td_model_list", "write_card"]

CARD, WEIGHTS, ONNX = "card.json", "weights.safetensors", "model.onnx"


class ModelDirectoryError(ValueError):
    """A model directory that cannot be used, with the reason."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_onnx(net: TokyoDriftNet) -> bytes:
    """The network as an ONNX graph with a dynamic batch axis (inputs frames, actuation)."""
    import warnings

    net = net.eval()
    ny, nx = net.config.frame_shape
    f, a = torch.zeros(1, net.config.in_channels, ny, nx), torch.zeros(1, net.config.num_modes)
    buf = io.BytesIO()
    axes = {k: {0: "batch"} for k in ("frames", "actuation", "magnitude", "sign_logits")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation notes about its own future
        torch.onnx.export(net, (f, a), buf, input_names=["frames", "actuation"],
                          output_names=["magnitude", "sign_logits"], dynamic_axes=axes, dynamo=False,
                          opset_version=17)
    return buf.getvalue()


def quantize_dense_int8(onnx_bytes: bytes) -> bytes:
    """The graph with its dense layers (Gemm, MatMul) in int8: ONNX Runtime's dynamic quantisation,
    the weights stored in int8 with one scale per layer and the activations quantised per call.

    At batch 1 the dense layers are matrix-vector products bound by reading their weights (the
    first one, 2068 x 512 floats for a 64 x 64 frame, is 4.2 MB: more than a core's L2 cache). The
    convolutions stay float32. The estimates differ from the float32 graph's by a few 1e-3 rad
    (``lowfc bench estimators`` gives the median and the largest on its pairs;
    ``tests/learning/test_training.py`` bounds them); a sign whose logit is near zero can flip. The activations are quantised per call, over the whole batch, so
    ``TokyoDrift.predict`` runs this graph one pair a call, as the loop does.
    """
    import logging
    import tempfile

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    def advice(record) -> bool:  # the quantiser's advice to pre-process (shape inference for static int8): not ours
        return "pre-processing before quantization" not in record.getMessage()

    root = logging.getLogger()
    root.addFilter(advice)
    try:
        with tempfile.TemporaryDirectory(prefix="lowfc-int8-") as tmp:
            out = Path(tmp) / "int8.onnx"
            quantize_dynamic(onnx.load_from_string(onnx_bytes), out, op_types_to_quantize=["Gemm", "MatMul"],
                             per_channel=False, weight_type=QuantType.QInt8)
            return out.read_bytes()
    finally:
        root.removeFilter(advice)


def save_model(directory, net: TokyoDriftNet, card: dict | ModelCard) -> ModelCard:
    """Write the weights and the card (with the weights' hash and the parameter count), and the ONNX export
    into the cache; returns the card."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(d / WEIGHTS))
    base = card.to_dict() if isinstance(card, ModelCard) else dict(card)
    card = ModelCard.from_dict({**base, "format": CARD_FORMAT, "schema_version": SCHEMA_VERSION,
                                "network": net.config.to_dict(), "parameters": net.num_parameters(),
                                "files": {WEIGHTS: {"sha256": _sha256(d / WEIGHTS),
                                                    "bytes": (d / WEIGHTS).stat().st_size}}}, f"{d}'s card")
    _cache_put(_cache_key(card), export_onnx(net))
    return write_card(d, card)


def onnx_cache_dir(root=None) -> Path:
    """Where exported graphs are kept: under ``root`` if given (the service's ``LOWFC_CACHE_DIR`` setting), else
    ``LOWFC_CACHE_DIR``, else ``$XDG_CACHE_HOME/lowfc``, else ``~/.cache/lowfc``."""
    from ..files.operator_store import cache_root

    return cache_root(root) / "onnx"


def _cache_key(card: ModelCard) -> str:
    """A graph's name in the cache: its weights' hash and its network's configuration (what the export reads)."""
    what = json.dumps({"weights": card.file_sha256(WEIGHTS), "network": card.network}, sort_keys=True)
    return hashlib.sha256(what.encode()).hexdigest()


def _cache_get(key: str, root=None) -> bytes | None:
    """The cached graph, if it is there whole (its own hash checked), else None."""
    d = onnx_cache_dir(root)
    try:
        graph, want = (d / f"{key}.onnx").read_bytes(), (d / f"{key}.sha256").read_text().strip()
    except OSError:
        return None
    return graph if hashlib.sha256(graph).hexdigest() == want else None


def _cache_put(key: str, graph: bytes, root=None) -> None:
    """Keep an exported graph (a cache that cannot be written is skipped: the next load exports again)."""
    d = onnx_cache_dir(root)
    try:
        d.mkdir(parents=True, exist_ok=True)
        for name, data in ((f"{key}.onnx", graph), (f"{key}.sha256", hashlib.sha256(graph).hexdigest().encode())):
            tmp = d / f"{name}.{os.getpid()}.part"
            tmp.write_bytes(data)
            os.replace(tmp, d / name)
    except OSError:
        pass


def onnx_graph(directory, card: ModelCard | None = None, cache_dir=None) -> bytes:
    """The model's ONNX graph: from the cache, or exported from its weights (checked against the card's hash,
    always) into it; an older directory's own ``model.onnx`` where the card lists one and it is there."""
    d = Path(directory)
    card = load_card(d) if card is None else card
    if ONNX in card.files and (d / ONNX).exists():  # an older model directory, its graph in it
        p = _verified(d, card, ONNX)
        try:
            return p.read_bytes()
        except OSError as e:
            raise ModelDirectoryError(f"{d}: {ONNX} cannot be read: {e}") from None
    _verified(d, card, WEIGHTS)  # the weights the graph is of: a replaced or truncated file is refused
    key = _cache_key(card)
    graph = _cache_get(key, cache_dir)
    if graph is None:
        graph = export_onnx(load_network(d, card)[1])
        _cache_put(key, graph, cache_dir)
    return graph


def write_card(directory, card: ModelCard) -> ModelCard:
    """Write a model directory's card.json whole (a temporary file renamed); the weights are not
    touched, so their hashes in the card stay valid. Returns the card."""
    d = Path(directory)
    tmp = d / (CARD + ".part")
    tmp.write_text(json.dumps(card.to_dict(), indent=1))
    os.replace(tmp, d / CARD)
    return card


def _inside(directory: Path, name: str) -> Path:
    """``directory / name`` resolved, refused (ModelDirectoryError) where it resolves outside ``directory``."""
    try:
        base = Path(directory).resolve(strict=True)
        p = (Path(directory) / name).resolve(strict=True)
    except FileNotFoundError:
        raise ModelDirectoryError(f"{directory}: {name} is missing") from None
    except (OSError, RuntimeError) as e:  # a loop of links, a name too long, no permission
        raise ModelDirectoryError(f"{directory}: {name} cannot be resolved: {e}") from None
    if not p.is_relative_to(base):
        raise ModelDirectoryError(f"{directory}: {name} resolves outside the model directory (a symbolic link "
                                  "out of it): refused")
    return p


def load_card(directory) -> ModelCard:
    """A model directory's card, typed and migrated (ModelDirectoryError naming what is wrong)."""
    d = Path(directory)
    try:
        exists, present = d.is_dir(), (d / CARD).exists()
    except OSError as e:
        raise ModelDirectoryError(f"{d} cannot be read: {e}") from None
    if not exists:
        raise ModelDirectoryError(f"no model directory {d}" + ("" if d.parent.is_dir() else
                                                              f" (nor a folder {d.parent})"))
    if not present:
        raise ModelDirectoryError(f"{d} is not a model directory: {CARD} is missing")
    p = _inside(d, CARD)
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelDirectoryError(f"{p} is not valid JSON: {e}") from None
    except OSError as e:
        raise ModelDirectoryError(f"{p} cannot be read: {e}") from None
    try:
        return ModelCard.from_dict(data, str(p))
    except CardError as e:
        raise ModelDirectoryError(str(e)) from None


def _verified(directory: Path, card: ModelCard, name: str) -> Path:
    """The file ``name`` of the model directory, resolved inside it, its SHA-256 the card's."""
    p = _inside(directory, name)
    want = card.file_sha256(name)
    if want is None:
        raise ModelDirectoryError(f"{directory}: the card gives no sha256 for {name}")
    try:
        have = _sha256(p)
    except OSError as e:
        raise ModelDirectoryError(f"{directory}: {name} cannot be read: {e}") from None
    if have != want:
        raise ModelDirectoryError(f"{directory}: {name} does not match the sha256 in its card (corrupted or replaced)")
    return p


def read_model(directory, cache_dir=None) -> tuple[ModelCard, bytes]:
    """(card, ONNX bytes) of a model directory (``onnx_graph``)."""
    card = load_card(directory)
    return card, onnx_graph(directory, card, cache_dir)


def load_network(directory, card: ModelCard | None = None) -> tuple[ModelCard, TokyoDriftNet]:
    """(card, torch network) of a model directory, the weights checked against their hash."""
    from safetensors.torch import load_file

    d = Path(directory)
    card = load_card(d) if card is None else card
    net = TokyoDriftNet(NetworkConfig.from_dict(card.network))
    try:
        net.load_state_dict(load_file(str(_verified(d, card, WEIGHTS))))
    except RuntimeError as e:
        raise ModelDirectoryError(f"{d}: the weights do not fit the card's network: {e}") from None
    return card, net.eval()


def trained_instrument(card: ModelCard):
    """The InstrumentConfig a model was trained for: its card's ``instrument`` (one written before the
    renderer's fields with what rendered it: ``presets.legacy_instrument_doc``), or, for a card that records
    none, its ``preset``."""
    from ..optics.presets import InstrumentConfig, get_preset

    if card.instrument is None:
        try:
            return get_preset(card.preset)
        except ValueError as e:
            raise ModelDirectoryError(f"model {card.name!r}: the card records no instrument, and its preset "
                                      f"is not known here: {e}") from None
    from ..optics.presets import legacy_instrument_doc

    doc = legacy_instrument_doc(card.instrument) if isinstance(card.instrument, dict) else card.instrument
    try:
        return InstrumentConfig.model_validate(doc)
    except ValueError as e:
        raise ModelDirectoryError(f"model {card.name!r}: the card's instrument is not valid: {e}") from None


def check_matches(card: ModelCard, instrument) -> None:
    """Raise ModelDirectoryError naming the first field where the card and the instrument differ."""
    from ..optics.modes import basis_name

    want = {"preset": instrument.config.name, "modes.basis": basis_name(instrument.config.dm),
            "modes.num_modes": instrument.num_modes,
            "modes.first_noll": instrument.first_noll, "frame_shape": list(instrument.frame_shape),
            "coronagraph": instrument.config.coronagraph.kind}
    have = {"preset": card.preset, "modes.basis": card.modes.basis, "modes.num_modes": card.modes.num_modes, "modes.first_noll": card.modes.first_noll,
            "frame_shape": list(card.frame_shape),
            "coronagraph": want["coronagraph"] if card.coronagraph is None else card.coronagraph}
    from ..optics.presets import legacy_instrument_doc

    cfg, ci = instrument.config, legacy_instrument_doc(card.instrument or {})
    # the optics and the renderer's discretisation behind the frames (pupil samples, supersampling, binning)
    optics = {"band.name": cfg.band.name, "coronagraph.charge": cfg.coronagraph.charge,
              "detector.pixel_scale_mas": cfg.detector.pixel_scale_mas, "detector.binning": cfg.detector.binning,
              "telescope_diameter_m": cfg.telescope_diameter_m, "pupil_px": cfg.pupil_px,
              "pupil.supersampling": cfg.pupil.supersampling, "pupil.rendering": cfg.pupil.rendering,
              "detector.binning_model": cfg.detector.binning_model}
    for k, v in optics.items():  # the optics behind the frames, where the card records them
        node = ci
        for part in k.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is None and k == "pupil.supersampling" and ci:
            node = 4  # a card from before the field: every model was rendered at 4
        if node is not None:
            want[k], have[k] = v, node
    # the camera's view of the pupil (the DM's rotation and scale are the loop's, not the frames'): a card from
    # before the geometry has the identity
    from ..optics.presets import GeometryConfig

    from ..optics.geometry import camera_matrix

    card_geometry = GeometryConfig.model_validate(ci.get("geometry") or {})
    if not np.allclose(camera_matrix(card_geometry), camera_matrix(cfg.geometry), atol=1e-9):  # the same map
        fields = ("camera_transpose", "camera_flip_x", "camera_flip_y", "camera_rotation_deg")
        raise ModelDirectoryError(
            f"model {card.name!r} was trained for a camera geometry of "
            f"{ {k: getattr(card_geometry, k) for k in fields} }; the running instrument has "
            f"{ {k: getattr(cfg.geometry, k) for k in fields} } (geometry.camera_rotation_deg and the flips: "
            "another view of the pupil)")
    for k in want:
        if have[k] != want[k]:
            raise ModelDirectoryError(f"model {card.name!r} was trained for {k} = {have[k]!r}; "
                                      f"the running instrument has {want[k]!r}")


def list_models(models_dir) -> list[dict]:
    """Summaries of the model directories under ``models_dir`` (unreadable ones say why, in ``error``);
    an entry that resolves outside ``models_dir`` (a symbolic link out) is listed as refused, unread."""
    out = []
    root = Path(models_dir)
    try:
        if not root.is_dir():
            return out
        base = root.resolve(strict=True)
        entries = sorted(p for p in root.iterdir() if p.is_dir())
    except OSError:
        return out
    for d in entries:
        try:
            inside = d.resolve(strict=True).is_relative_to(base)
        except (OSError, RuntimeError):
            inside = False
        if not inside:
            out.append({"name": d.name, "error": f"{d.name} resolves outside the models directory (a symbolic link "
                                                 "out of it): refused"})
            continue
        try:
            c = load_card(d)
            out.append({"name": d.name, "preset": c.preset, "modes": c.modes.model_dump(),
                        "frame_shape": list(c.frame_shape), "parameters": c.parameters, "metrics": c.metrics})
        except ModelDirectoryError as e:
            if (d / CARD).exists():
                out.append({"name": d.name, "error": str(e)})
    return out


def load_td_estimator(directory, instrument, precision: str = "fp32", cache_dir=None, **options):
    """A ``TokyoDrift`` estimator from a verified model directory that fits ``instrument``;
    ``precision="int8"`` runs its graph with the dense layers in int8 (``quantize_dense_int8``); ``cache_dir``:
    where its exported graph is kept (``onnx_cache_dir``)."""
    from ..estimators.tokyo_drift import PRECISIONS, TokyoDrift

    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    card, onnx_bytes = read_model(directory, cache_dir)
    check_matches(card, instrument)
    if precision == "int8":
        try:
            onnx_bytes = quantize_dense_int8(onnx_bytes)
        except Exception as e:  # the quantiser raises its own types (and onnx's) for a malformed graph
            raise ModelDirectoryError(f"{directory}: the model's ONNX graph cannot be quantised to int8: {e}") from None
    try:
        return TokyoDrift(card, onnx_bytes, precision=precision, **options)
    except (KeyError, TypeError, ValueError) as e:
        raise ModelDirectoryError(f"{directory}: the model cannot be built from its card: {e}") from None


def td_model_list(models) -> list[str]:
    """Model directories of a ``--model`` value: one, or several comma-separated (an ensemble)."""
    dirs = [m.strip() for m in (models.split(",") if isinstance(models, str) else [str(m) for m in models])]
    if not dirs or not all(dirs):
        raise ValueError(f"no model directory in {models!r}")
    return dirs


def load_td(models, instrument, precision: str = "fp32", **options):
    """TD on ``instrument`` from one model directory, or the ensemble of several (comma-separated or a
    list: ``TokyoDriftEnsemble``, the mean of their estimates), each verified and matched."""
    from ..estimators.tokyo_drift import TokyoDriftEnsemble

    dirs = td_model_list(models)
    members = [load_td_estimator(d, instrument, precision, **options) for d in dirs]
    return members[0] if len(members) == 1 else TokyoDriftEnsemble(members)
