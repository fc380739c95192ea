"""The API reference: the docstrings of the stable names (``adaptive_mpc.__all__``) as HTML, by pdoc.

    python tools/build_api_docs.py [--out docs/api]

Renders ``adaptive_mpc`` (every stable name on one page) and the modules the names live in, with
Google-style ``Args:`` / ``Returns:`` / ``Raises:`` sections, into ``--out`` (default ``docs/api/``,
a build output that is not committed); open ``index.html``. Needs pdoc (the ``dev`` extra).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pdoc
import pdoc.render

import adaptive_mpc

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "docs" / "api"


def api_modules() -> list[str]:
    """``adaptive_mpc`` and the module of every stable name, in that order."""
    homes = sorted({getattr(adaptive_mpc, name).__module__ for name in adaptive_mpc.__all__})
    return ["adaptive_mpc", *homes]


def build(out: Path) -> Path:
    """Render the API reference into ``out``; returns its ``index.html``."""
    # pdoc reads a module's __dict__: resolve the package's lazy re-exports into it, so that the
    # package page documents each stable name where a user imports it from
    vars(adaptive_mpc).update({name: getattr(adaptive_mpc, name) for name in adaptive_mpc.__all__})
    pdoc.render.configure(docformat="google", show_source=False)
    pdoc.pdoc(*api_modules(), output_directory=out)
    return out / "index.html"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the output directory (default: docs/api)")
    args = ap.parse_args(argv)
    index = build(args.out)
    print(index)
    return 0


if __name__ == "__main__":
    sys.exit(main())
