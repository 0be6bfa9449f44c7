"""Tables as text: one writer for every Markdown table and CSV file cmde prints or writes.

The run summary, ``cmde-report``, ``cmde-evaluate``, ``cmde-check``, ``cmde-label-quality``.

A table is its headings and its rows; a Markdown cell is what the row gives, as text (the caller
formats numbers: :meth:`cmde.metrics.registry.Entry.show`), a CSV cell the value itself. Written
here rather than with pandas (``DataFrame.to_markdown`` needs tabulate as well): two functions of a
few lines against two dependencies of tens of MB for every install.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from typing import Any


def markdown(headings: Sequence[str], rows: Iterable[Sequence[Any]], title: str | None = None) -> str:
    """A Markdown table (GitHub's pipe tables), with a ``### title`` above it if given.

    Args:
        headings: One heading per column.
        rows: The cells of each row, one per column; each is shown with ``str``, a newline as a
            space and ``|`` escaped.
        title: The heading of the table's section, or None for the table alone.

    Returns:
        The table's lines, without a trailing newline.

    Raises:
        ValueError: A row whose length is not the headings'.

    >>> print(markdown(["split", "ARE"], [["val", "0.1000"]], "Runs"))
    ### Runs
    <BLANKLINE>
    | split | ARE |
    |---|---|
    | val | 0.1000 |
    """
    lines = [f"### {title}", ""] if title else []
    lines += [_row(headings), "|" + "---|" * len(headings)]
    for cells in rows:
        if len(cells) != len(headings):
            raise ValueError(f"a row of {len(cells)} cells in a table of {len(headings)} columns: {list(cells)}")
        lines.append(_row(cells))
    return "\n".join(lines)


def _row(cells: Sequence[Any]) -> str:
    return "| " + " | ".join(str(c).replace("\n", " ").replace("|", "\\|") for c in cells) + " |"


def csv_text(headings: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A CSV file's text, in the ``csv`` module's dialect; None is an empty cell.

    Comma-separated, quoted where needed, each line ended by a carriage return and a line feed.

    Args:
        headings: The header row.
        rows: The values of each row.

    Returns:
        The file's text.

    >>> csv_text(["arm", "G"], [["C", 0.5], ["B", None]]).splitlines()
    ['arm,G', 'C,0.5', 'B,']
    """
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(headings)
    writer.writerows(rows)
    return out.getvalue()
