"""The ``lowfc`` command: the typer app, its commands in the order that ``lowfc --help`` lists them.

Each module holds a group of commands: run.py (demo, render, serve), peers.py (sim, router, record),
evaluate.py (evaluate, report), replay.py (replay), calibrate.py (the calibrate group), training.py (train, the models group), data.py (the data group),
bench.py, presets.py, ctl.py; common.py what they share. They import typer only: each command imports
what it runs when it runs.
"""

from __future__ import annotations

import typer

from . import evaluate, peers, replay, run, training
from .bench import bench_app
from .calibrate import calibrate_app
from .ctl import ctl_app
from .data import data_app
from .presets import presets_app
from .training import models_app

__all__ = ["app", "main"]

app = typer.Typer(help="lowfc: coronagraphic low-order wavefront control from the science camera.",
                  no_args_is_help=True, add_completion=False)
for command in (run.demo, run.render, evaluate.evaluate, run.serve, peers.sim, peers.router, peers.record,
                evaluate.report, replay.replay, training.train):
    app.command()(command)
for name, group in (("ctl", ctl_app), ("bench", bench_app), ("calibrate", calibrate_app), ("presets", presets_app),
                    ("data", data_app), ("models", models_app)):
    app.add_typer(group, name=name)


def main() -> None:  # pragma: no cover - console entry point
    app()

