"""What the command groups share: the one-line error, the estimators' choice, the common options."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

PresetOpt = Annotated[str, typer.Option("--preset", "-p", help="preset name or a .yaml/.json instrument file")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="override a field, e.g. coronagraph.fpm=corona300")]
JsonOpt = Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")]
AlgorithmsOpt = Annotated[Optional[str], typer.Option(
    help="comma-separated estimators of the registry (lowfc.estimators.registry); default: every one this runs")]


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _choose(option: str | None, allowed: tuple[str, ...]) -> tuple[str, ...] | None:
    """A comma-separated choice of estimators among ``allowed`` (the registry's that a command runs); None: all."""
    if option is None:
        return None
    algs = tuple(a.strip() for a in option.split(",") if a.strip())
    bad = [a for a in algs if a not in allowed]
    if bad or not algs:
        _fail(f"unknown algorithm(s) {', '.join(bad) or repr(option)}; choose from {', '.join(allowed)}")
    return algs
