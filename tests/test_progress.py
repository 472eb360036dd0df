"""Progress reports (a line with an ETA where no terminal shows a bar) and console tables of 80 columns."""

import io

import pytest
from rich.console import Console

from lowfc.progress import ProgressReport, duration
from lowfc.tables import fitted_table


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def plain_console():
    buf = io.StringIO()
    return Console(file=buf, force_terminal=False, width=200), buf


def test_durations_read_as_a_person_reads_them():
    assert [duration(s) for s in (0, 42.4, 185, 4320)] == ["0 s", "42 s", "3 min 5 s", "1 h 12 min"]


def test_off_a_terminal_a_line_at_the_start_each_case_and_every_interval_with_the_eta():
    console, buf = plain_console()
    clock = Clock()
    with ProgressReport("evaluate td", 10, unit="loop iterations", console=console, every_s=10, clock=clock) as p:
        assert buf.getvalue().splitlines() == ["evaluate td: 0/10 loop iterations, 0 s elapsed, ETA unknown"]
        clock.t += 4
        p.advance(2)  # 4 s after the last line: nothing
        assert len(buf.getvalue().splitlines()) == 1
        clock.t += 8
        p.advance(2)  # 4 of 10 in 12 s: 3 s a step, 18 s left
        assert buf.getvalue().splitlines()[-1] == "evaluate td: 4/10 loop iterations, 12 s elapsed, ETA 18 s"
        p.case("model")
        assert buf.getvalue().splitlines()[-1] == "evaluate td (model): 4/10 loop iterations, 12 s elapsed, ETA 18 s"
        p.update(99)  # never past the total
        assert p.done == 10 and p.eta_s == 0
    assert len(buf.getvalue().splitlines()) == 3


def test_each_names_every_case_and_counts_it_done():
    console, buf = plain_console()
    with ProgressReport("bench x", 3, unit="cases", console=console, announce=False, clock=Clock()) as p:
        seen = [c for c in p.each(["a", "b", "c"], lambda c: f"case {c}")]
    assert seen == ["a", "b", "c"] and p.done == 3
    assert [line.split(":")[0] for line in buf.getvalue().splitlines()] == ["bench x (case a)", "bench x (case b)",
                                                                            "bench x (case c)"]


def test_nothing_to_do_shows_nothing_and_a_negative_total_is_refused():
    console, buf = plain_console()
    with ProgressReport("data generate", 0, console=console) as p:
        p.advance()
    assert buf.getvalue() == ""
    with pytest.raises(ValueError, match="at least 0"):
        ProgressReport("x", -1)


def test_on_a_terminal_a_live_bar_with_the_eta_then_nothing_left():
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=100)
    with ProgressReport("bench loop", 2, unit="cases", console=console) as p:
        p.case("ff, 64x64 px")
        p.advance()
        p._bar.refresh()
        assert "bench loop (ff, 64x64 px)" in buf.getvalue() and "1/2" in buf.getvalue() and "ETA" in buf.getvalue()
    assert p._bar is None


def rendered(table, width=80):
    buf = io.StringIO()
    Console(file=buf, width=width, force_terminal=False).print(table)
    return buf.getvalue().splitlines()


def test_a_fitted_table_keeps_numbers_whole_folds_settings_and_wraps_labels_only_when_it_must():
    heads = ["algorithm", "frame px", "median ms", "runtime", "case", "weights MB"]
    cells = [["td", "64", "3.05", "onnxruntime", "fp32, 4 views", "5.8"],
             ["model", "64", "14.36", "numpy", "independent pairs", ""],
             ["hybrid", "64", "38.62", "numpy", "a case with a rather long description", ""]]
    lines = rendered(fitted_table("bench", heads, cells, left=(0, 3, 4), fold=(1,)))
    assert "(frame px 64)" in lines[0] and not any("frame" in line for line in lines[1:])
    assert all(len(line) <= 80 for line in lines) and not any("…" in line for line in lines)
    assert sum("14.36" in line for line in lines) == 1 and sum("onnxruntime" in line for line in lines) == 1
    short = [row[:4] + ["x", ""] for row in cells]  # fits: one line a row
    body = [line for line in rendered(fitted_table("bench", heads, short, left=(0,))) if line.startswith("│")]
    assert len(body) == 3
    with pytest.raises(ValueError, match="every row needs 6 cells"):
        fitted_table("bench", heads, [["td"]])
