"""Output paths, checked before any work is done: a run must not fail at its end for want of a place
to write its results."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from adaptive_mpc.errors import ConfigError


def check_output_file(path: str | os.PathLike, what: str, suffix: str | None = None) -> Path:
    """Refuse an output file that cannot be written: a wrong suffix, a directory, a place where no
    file can be created. Nothing is created: a probe file is written and removed in the nearest
    directory that exists (the writer creates the missing ones, once the work has been done)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {p} is a directory, not a file")
    if suffix is not None and p.suffix.lower() != suffix:
        raise ConfigError(f"{what} {str(p)!r} must be a {suffix} file")
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"{what} {p}: cannot write there ({parent} is not a directory)")
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{p.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise ConfigError(f"{what} {p}: cannot write there ({exc.strerror or exc})") from None
    return p


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (existing or not), links and relative parts resolved."""
    return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
