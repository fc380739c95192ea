"""How ``--help`` is laid out: click's plain formatter, not Typer's rich panels.

Typer's rich help puts every option in a table of six columns (long name, short name, negative
name, its short name, type and range, description) and leaves the description about a fifth of an
80-column line: words stacked one per line, defaults and names cut with ``…``, ranges split
mid-number. Click's formatter (``rich_markup_mode=None`` on the app) writes the names in one column
of at most 30 and the description beside it, at least 44 columns at 80, and no wider than 78 at
any terminal width (click's ``max_content_width``, 80 by default). It wraps with ``textwrap``,
which also breaks words at their hyphens: ``TSEMO-A-`` / ``VDPF-warp``, ``tour-`` / ``unseen``
are names, so ``Formatter`` keeps hyphenated words whole and nothing else differs from click's.
"""

from __future__ import annotations

import typer
from typer.core import TyperGroup

#: a hyphen that textwrap does not break at, in place of "-" while a text is wrapped
_KEEP = "\u2011"


class Formatter(typer.Context.formatter_class):
    """Click's help formatter, except that a word is never broken at one of its hyphens."""

    def _written(self, write, *args) -> None:
        start = len(self.buffer)
        write(*args)
        self.buffer[start:] = [s.replace(_KEEP, "-") for s in self.buffer[start:]]

    def write_text(self, text: str) -> None:
        self._written(super().write_text, text.replace("-", _KEEP))

    def write_dl(self, rows, col_max: int = 30, col_spacing: int = 2) -> None:
        rows = [(first, second.replace("-", _KEEP)) for first, second in rows]
        self._written(super().write_dl, rows, col_max, col_spacing)


class Context(typer.Context):
    formatter_class = Formatter


def _use_context(command) -> None:
    command.context_class = Context
    for sub in (getattr(command, "commands", None) or {}).values():
        _use_context(sub)


class Group(TyperGroup):
    """The app's root group: it and every command under it write their help with ``Formatter``
    (click makes a command's context, and so its formatter, from the command's ``context_class``)."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        _use_context(self)
