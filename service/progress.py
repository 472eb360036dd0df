"""Progress of a long command, on stderr, so that no command is silent for long.

On a terminal: a live bar with the steps done, the elapsed time and the time left (ETA), gone when the
command ends. Elsewhere (a log file, a pipe, a batch job): a plain line when a new case starts and at
most every ``every_s`` seconds between, e.g. ``propagate (lyot, pupil 256 px): 3/12 cases, 1 min 5 s
elapsed, ETA 3 min 10 s``. The ETA is the mean time of the steps done times the steps left.
"""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["ProgressReport", "duration"]


def duration(seconds: float) -> str:
    """A duration as a person reads it: 42 s, 3 min 5 s, 1 h 12 min."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


class ProgressReport:
    """``total`` steps (``unit`` their name) of ``description``; ``advance`` and ``update`` count them,
    ``case`` names the one that starts, ``each`` does both over a list of cases. A context manager: the
    bar goes when it ends. With nothing to do (``total`` 0) or ``disable`` it shows nothing."""

    def __init__(self, description: str, total: float, *, unit: str = "steps", console=None,
                 every_s: float = 10.0, clock: Callable[[], float] = time.monotonic, announce: bool = True,
                 disable: bool = False):
        from rich.console import Console

        if not total >= 0:
            raise ValueError(f"a progress report needs a total of at least 0, got {total}")
        self.description, self.total, self.unit, self.every_s, self.clock = description, float(total), unit, every_s, clock
        self.console = console or Console(stderr=True)
        self.done = 0.0
        self.label: str | None = None
        self.announce = announce  # a line at the start (off where each() names the first case at once)
        self.disabled = disable or total == 0  # another rank's, or nothing to do: shows nothing
        self._t0 = self._last_line = clock()
        self._bar = self._task = None

    def __enter__(self) -> ProgressReport:
        if self.disabled:
            return self
        if self.console.is_terminal:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self._bar = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(bar_width=20),
                                 MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                 console=self.console, transient=True)
            self._bar.start()
            self._task = self._bar.add_task(self._title(), total=self.total)
        self._t0 = self._last_line = self.clock()
        if self._bar is None and self.announce:
            self.console.print(self.line(), highlight=False, soft_wrap=True)
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    @property
    def elapsed_s(self) -> float:
        return self.clock() - self._t0

    @property
    def eta_s(self) -> float | None:
        """Seconds left at the mean pace so far; None before the first step."""
        if self.done <= 0:
            return None
        return self.elapsed_s / self.done * max(0.0, self.total - self.done)

    def line(self) -> str:
        eta = self.eta_s
        done = f"{self.done:.0f}" if float(self.done).is_integer() else f"{self.done:.1f}"
        return (f"{self._title()}: {done}/{self.total:.0f} {self.unit}, {duration(self.elapsed_s)} elapsed, "
                f"ETA {'unknown' if eta is None else duration(eta)}")

    def case(self, label: str) -> None:
        """A new case starts: named on the bar, or on a line of its own."""
        self.label = label
        self._show(force=True)

    def each(self, items, label: Callable[..., str]):
        """The items, each a case named ``label(item)`` and one step done when the next is asked for."""
        for item in items:
            self.case(label(item))
            yield item
            self.advance()

    def advance(self, n: float = 1.0) -> None:
        self.update(self.done + n)

    def update(self, done: float) -> None:
        self.done = min(float(done), self.total) if self.total else float(done)
        self._show(force=False)

    def _title(self) -> str:
        return self.description if not self.label else f"{self.description} ({self.label})"

    def _show(self, force: bool) -> None:
        if self.disabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, description=self._title())
            return
        now = self.clock()
        if force or now - self._last_line >= self.every_s:
            self._last_line = now
            self.console.print(self.line(), highlight=False, soft_wrap=True)
