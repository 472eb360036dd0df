"""``lowfc presets``: the instrument presets, listed or printed as an instrument file."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Literal

import typer

from .common import SetOpt, _fail

presets_app = typer.Typer(help="Instrument presets.", no_args_is_help=True)


@presets_app.command("list")
def presets_list():
    """List the instrument presets."""
    from ..optics.presets import PRESETS

    for name, cfg in sorted(PRESETS.items()):
        typer.echo(f"{name:24s} {cfg.description}")


@presets_app.command("show")
def presets_show(name: Annotated[str, typer.Argument(help="preset name or instrument file")], set_: SetOpt = None,
                 fmt: Annotated[Literal["yaml", "json"], typer.Option("--format", help="yaml or json")] = "yaml"):
    """Print a preset (with overrides) as YAML or JSON: a starting point for an instrument file."""
    from ..files import resolve_instrument_config

    try:
        cfg = resolve_instrument_config(name, set_)
    except ValueError as e:
        _fail(str(e))
    data = cfg.model_dump(mode="json")
    if fmt == "json":
        typer.echo(json.dumps(data, indent=2))
    else:
        import yaml

        sys.stdout.write(yaml.safe_dump(data, sort_keys=False))
