"""Markdown reports on stdout (``validate``, ``benchmark``): as written off a terminal, on one with
their tables drawn by ``present.show``, whose numbers never break."""

from __future__ import annotations

import re

from rich.markup import escape
from rich.table import Table

from adaptive_mpc.cli import present

#: a markdown table cell that is a number: -1.5, 12 %, +3.1 %, −∞, 0.2 s, 3/10, or a blank
_NUMBER_CELL = re.compile(r"[-+−]?(\d[\d.,]*(e[-+]?\d+)?|∞)( ?(%|s|ms|min|h))?|\d+/\d+|[–-]|inf|nan|crash")
_TABLE_RULE = re.compile(r"\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?")


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _inline(text: str) -> str:
    """A markdown cell's text as rich markup: **bold** bold, the rest as written."""
    return re.sub(r"\*\*(.+?)\*\*", r"[bold]\1[/]", escape(text))


def written_report(report_: dict, written: dict, markdown_text: str, what: str, out_dir, as_json: bool) -> None:
    """A report that was also written to files (``validate``, ``benchmark``): one JSON object with
    the files under ``written``, or the markdown and where ``what`` (the report and its figures)
    lie."""
    report_["written"] = {k: str(v) for k, v in written.items()}
    if as_json:
        present.print_json(report_)
    else:
        report(markdown_text)
        present.console.print(f"{what}: {escape(str(out_dir))}", highlight=False)


def report(text: str) -> None:
    """A markdown report (``validate``, ``benchmark``) on stdout. Off a terminal as written (a file
    keeps the markdown, every line whole); on one its prose wrapped at words and its tables drawn
    as tables whose numbers never break (``show``)."""
    if not present.console.is_terminal:
        print(text)
        return
    from rich.markdown import Markdown

    lines, prose = text.splitlines(), []

    def flush() -> None:
        if prose:
            present.console.print(Markdown("\n".join(prose)))
            prose.clear()

    i = 0
    while i < len(lines):
        if lines[i].lstrip().startswith("|") and i + 1 < len(lines) and _TABLE_RULE.fullmatch(lines[i + 1].strip()):
            flush()
            header, rows = _cells(lines[i]), []
            i += 2
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                rows.append(_cells(lines[i]) + [""] * (len(header) - len(_cells(lines[i]))))
                i += 1
            numeric = [all(_NUMBER_CELL.fullmatch(r[j].replace("*", "")) for r in rows) and bool(rows)
                       for j in range(len(header))]
            table = Table()
            for name, is_number in zip(header, numeric, strict=True):
                table.add_column(present.header_cell(name.replace("*", "")), justify="right" if is_number else "left",
                                 no_wrap=is_number, overflow="fold")
            for r in rows:
                table.add_row(*(_inline(c) for c in r[:len(header)]))
            present.show(table)
        else:
            prose.append(lines[i])
            i += 1
    flush()
