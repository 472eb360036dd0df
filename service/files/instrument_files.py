"""Reading instrument configurations (YAML / JSON) and user pupils (FITS / .npy).

Errors name the file and the field: a preset file with a wrong field is refused with
pydantic's location of the field, e.g. ``coronagraph.fpm_radius_lod: Input should be
greater than 0``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from ..optics.instrument import Instrument
from ..optics.presets import PRESETS, InstrumentConfig, get_preset

__all__ = ["load_instrument_file", "load_instrument_config", "apply_overrides", "read_basis_file", "read_pupil_file",
           "resolve_instrument_config", "instrument_from_spec", "InstrumentFileError"]


class InstrumentFileError(ValueError):
    """An instrument file or override that cannot be used; the message says why."""


def _format_validation(err: ValidationError, where: str) -> str:
    lines = [f"{where}: {err.error_count()} invalid field(s)"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  {loc}: {e['msg']}")
    return "\n".join(lines)


def load_instrument_config(data: dict, where: str = "instrument") -> InstrumentConfig:
    """Validate a mapping as an ``InstrumentConfig``; a 'preset' key starts from that preset."""
    if not isinstance(data, dict):
        raise InstrumentFileError(f"{where}: expected a mapping of instrument fields, got {type(data).__name__}")
    data = dict(data)
    base = data.pop("preset", None)
    if base is not None:
        try:
            start = get_preset(base).model_dump()
        except ValueError as e:
            raise InstrumentFileError(f"{where}: {e}") from None
        given = ({f"coronagraph.{k}" for k in (data.get("coronagraph") or {})}
                 | {f"dm.{k}" for k in (data.get("dm") or {})})
        merged = _deep_merge(start, data)
        reset = _resets(start, merged, given)
        if reset and "description" not in data and merged.get("description"):
            merged["description"] += f" ({reset})"
        data = merged
    try:
        return InstrumentConfig.model_validate(data)
    except ValidationError as e:
        raise InstrumentFileError(_format_validation(e, where)) from None


def load_instrument_file(path: str | Path) -> InstrumentConfig:
    """Read an instrument configuration from a .yaml/.yml or .json file.

    A relative ``pupil.path`` or ``dm.basis_path`` is taken relative to the file's folder.
    """
    p = Path(path)
    if not p.is_file():
        raise InstrumentFileError(f"instrument file {p} does not exist")
    text = p.read_text()
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise InstrumentFileError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'YAML'}: {e}") from None
    config = load_instrument_config(data, where=str(p))
    if config.pupil.path and not Path(config.pupil.path).is_absolute():
        config = InstrumentConfig.model_validate(
            _deep_merge(config.model_dump(), {"pupil": {"path": str((p.parent / config.pupil.path).resolve())}}))
    if config.dm.basis_path and not Path(config.dm.basis_path).is_absolute():
        config = InstrumentConfig.model_validate(
            _deep_merge(config.model_dump(), {"dm": {"basis_path": str((p.parent / config.dm.basis_path).resolve())}}))
    return config


# The coronagraph fields that mean something for some kinds only (the others refuse them)
_KIND_FIELDS = {"fpm": ("lyot",), "fpm_radius_lod": ("lyot",), "fpm_diameter_mas": ("lyot",),
                "charge": ("vortex", "vector-vortex"), "vortex_q": ("vortex", "vector-vortex"),
                "vvc_leakage": ("vector-vortex",), "lyot_stop": ("lyot", "vortex", "vector-vortex")}


def reset_for_coronagraph_kind(before: dict, after: dict, given: set[str]) -> str:
    """Where ``after`` (a configuration's mapping) changes ``coronagraph.kind`` from ``before``'s, put
    the fields of the old kind that the new one does not use back to their defaults (the preset's
    mask and Lyot stop do not survive ``kind: none``), unless they are in ``given`` (set by the user,
    then validated as given). Returns what was reset, as a phrase ('' when nothing was)."""
    from ..optics.presets import CoronagraphConfig

    old, new = before["coronagraph"]["kind"], after["coronagraph"]["kind"]
    if old == new:
        return ""
    defaults = CoronagraphConfig(kind="none").model_dump()
    reset = [k for k, kinds in _KIND_FIELDS.items() if new not in kinds and f"coronagraph.{k}" not in given
             and after["coronagraph"].get(k) != defaults[k]]
    for k in reset:
        after["coronagraph"][k] = defaults[k]
    if not reset:
        return ""
    return f"coronagraph.kind {old} -> {new}: {', '.join('coronagraph.' + k for k in reset)} reset"


def reset_for_dm_basis(before: dict, after: dict, given: set[str]) -> str:
    """As ``reset_for_coronagraph_kind`` for ``dm.basis``: its fields of the old basis (the disk
    harmonics' ``basis_diameter``, the Zernike ``first_noll``) back to their defaults unless given."""
    from ..optics.presets import DMConfig

    old, new = before["dm"]["basis"], after["dm"]["basis"]
    if old == new:
        return ""
    defaults = DMConfig().model_dump()
    reset = [k for k in ("basis_diameter", "first_noll", "basis_path") if f"dm.{k}" not in given
             and after["dm"].get(k) != defaults[k]]
    for k in reset:
        after["dm"][k] = defaults[k]
    return f"dm.basis {old} -> {new}: {', '.join('dm.' + k for k in reset)} reset" if reset else ""


def _resets(before: dict, after: dict, given: set[str]) -> str:
    """What changing the coronagraph's kind or the DM's basis reset, as a phrase ('' for nothing)."""
    return "; ".join(r for r in (reset_for_coronagraph_kind(before, after, given),
                                 reset_for_dm_basis(before, after, given)) if r)


def _deep_merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def apply_overrides(config: InstrumentConfig, overrides: list[str] | None) -> InstrumentConfig:
    """Apply ``field.sub=value`` overrides (values parsed as YAML scalars) and re-validate."""
    if not overrides:
        return config
    data = config.model_dump()
    for item in overrides:
        if "=" not in item:
            raise InstrumentFileError(f"override {item!r} is not of the form field.sub=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw.strip() else None
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                raise InstrumentFileError(f"override {item!r}: {part!r} is not a section of the instrument")
            node = node[part]
        node[parts[-1]] = value
    keys = [item.split("=", 1)[0].strip() for item in overrides]
    given = {k for k in keys} | {f"coronagraph.{k}" for k in data["coronagraph"]
                                 if any(key.startswith(f"coronagraph.{k}.") for key in keys)}
    reset = _resets(config.model_dump(), data, given)
    if "description" not in keys and config.description:  # the description says what was changed
        data["description"] = (f"{config.description} (with {', '.join(i.strip() for i in overrides)}"
                               + (f"; {reset})" if reset else ")"))
    return load_instrument_config(data, where="instrument overrides")


def read_pupil_file(path: str | Path) -> np.ndarray:
    """A square pupil transmission map from a FITS (primary HDU) or .npy file."""
    p = Path(path)
    if not p.is_file():
        raise InstrumentFileError(f"pupil file {p} does not exist")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        a = np.load(p, allow_pickle=False)
    elif suffix in (".fits", ".fit", ".fts"):
        from astropy.io import fits

        with fits.open(p) as hdul:
            a = np.asarray(hdul[0].data, dtype=np.float64)
    else:
        raise InstrumentFileError(f"pupil file {p}: expected .fits or .npy, got {suffix or 'no suffix'}")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise InstrumentFileError(f"pupil file {p}: expected a square 2-D map, got shape {a.shape}")
    return a


def read_basis_file(path: str | Path) -> np.ndarray:
    """A user basis: a cube (modes, n, n) of pupil maps from a FITS (primary HDU) or .npy file."""
    p = Path(path)
    if not p.is_file():
        raise InstrumentFileError(f"basis file {p} does not exist")
    suffix = p.suffix.lower()
    try:
        if suffix == ".npy":
            a = np.load(p, allow_pickle=False)
        elif suffix in (".fits", ".fit", ".fts"):
            from astropy.io import fits

            with fits.open(p) as hdul:
                a = hdul[0].data
        else:
            raise InstrumentFileError(f"basis file {p}: expected .fits or .npy, got {suffix or 'no suffix'}")
    except (OSError, ValueError, EOFError) as e:
        raise InstrumentFileError(f"basis file {p}: not readable ({e})") from None
    a = np.asarray(a if a is not None else np.zeros((0,)), dtype=np.float64)
    if a.ndim != 3 or a.shape[1] != a.shape[2]:
        raise InstrumentFileError(f"basis file {p}: expected a cube (modes, n, n) of pupil maps, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InstrumentFileError(f"basis file {p}: NaN or infinite values")
    return a


def resolve_instrument_config(spec: str, overrides: list[str] | None = None) -> InstrumentConfig:
    """A preset name or a path to a YAML/JSON file, with overrides applied."""
    if spec in PRESETS:
        config = get_preset(spec)
    elif Path(spec).suffix.lower() in (".yaml", ".yml", ".json"):
        config = load_instrument_file(spec)
    else:
        raise InstrumentFileError(f"{spec!r} is neither a preset ({', '.join(sorted(PRESETS))}) "
                                  "nor a .yaml/.json instrument file")
    return apply_overrides(config, overrides)


def instrument_from_spec(spec: str, overrides: list[str] | None = None, *, seed: int | None = None) -> Instrument:
    """Build an ``Instrument`` from a preset or file, reading a user pupil if it has one."""
    return instrument_from_config(resolve_instrument_config(spec, overrides), seed=seed)


def instrument_from_config(config: InstrumentConfig, overrides: list[str] | None = None, *,
                           seed: int | None = None) -> Instrument:
    """Build an ``Instrument`` from a configuration (e.g. a daemon's), reading a user pupil and a user
    basis if it has them; of a night's configuration (``conditions``), its nominal instrument (what the
    loop models: ``InstrumentConfig.nominal``)."""
    config = apply_overrides(config, overrides).nominal()
    user = read_pupil_file(config.pupil.path) if config.pupil.kind == "user" else None
    modes = read_basis_file(config.dm.basis_path) if config.dm.basis == "user" else None
    try:
        return Instrument(config, seed=seed, user_pupil=user, user_modes=modes)
    except ValueError as e:
        if modes is None:
            raise
        raise InstrumentFileError(f"basis file {config.dm.basis_path}: {e}") from None
