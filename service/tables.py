"""Console tables that fit a terminal of 80 columns, one line a row where the cells allow.

Each column is as wide as its widest cell or the longest word of its header (headers wrap at
spaces, numbers are never cut). A setting's column whose value is the same on every row goes into
the title ("modes 20"). If that is still too wide, cells that hold several words (a case, a label) wrap at
their spaces.
"""

from __future__ import annotations

__all__ = ["fitted_table", "CONSOLE_WIDTH"]

CONSOLE_WIDTH = 80


def fitted_table(title: str, heads: list[str], cells: list[list[str]], *, left: tuple[int, ...] = (),
                 width: int = CONSOLE_WIDTH, fold: tuple[int, ...] = ()):
    """A rich Table of ``cells`` (rows of strings) under ``heads``; the columns of ``left`` are
    left-justified (labels), the others right-justified (numbers); those of ``fold`` (settings, not
    results) go into the title when they hold one value."""
    from rich.table import Table

    ncol = len(heads)
    if any(len(row) != ncol for row in cells):
        raise ValueError(f"every row needs {ncol} cells")
    constant = [j for j in fold if len(cells) > 1 and len({r[j] for r in cells}) == 1 and cells[0][j] != ""]
    folded = [f"{heads[j]} {cells[0][j]}" for j in constant]
    cols = [j for j in range(ncol) if j not in constant]
    widths = {j: max([len(r[j]) for r in cells] + [len(w) for w in heads[j].split()]) for j in cols}
    if sum(widths.values()) + 3 * len(cols) + 1 > width:  # the labels wrap at their spaces
        for j in cols:
            words = [len(w) for r in cells for w in r[j].split()] + [len(w) for w in heads[j].split()]
            if words and any(" " in r[j] for r in cells):
                widths[j] = max(words)
    table = Table(title=title + (f" ({', '.join(folded)})" if folded else ""), title_justify="left")
    for j in cols:
        table.add_column(heads[j], justify="left" if j in left else "right", width=widths[j])
    for row in cells:
        table.add_row(*(row[j] for j in cols))
    return table
