"""Input files: the strict pydantic base of every file schema, TOML reading, and validation errors
that name the field by its dotted path in the file."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, TypeAdapter, ValidationError

from adaptive_mpc.errors import InputError


class StrictModel(BaseModel):
    """A file's schema: unknown keys refused, no coercion (true is not 1.0 m and 2.0 is not a count),
    no NaN or infinity anywhere, frozen once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def field_name(part: object) -> str:
    """A key as it can be read in one line: quoted when it is not a plain name (spaces, dots,
    control characters such as a line break)."""
    text = str(part)
    plain = text and text.isprintable() and not any(c.isspace() or c in ".\"'" for c in text)
    return text if plain else repr(text)


def _printable(text: str) -> str:
    """``text`` on one line: control characters (a line break inside a quoted input) escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def describe_validation_error(path: Path, err: ValidationError, what: str, tag: object = None) -> str:
    """One line per problem, each naming the field by its dotted path in the file."""
    lines = [f"{path}: {what}"]
    for e in err.errors():
        parts = list(e["loc"])
        if tag is not None and parts and parts[0] == tag:  # a discriminator's tag, not a field of the file
            parts = parts[1:]
        loc = ".".join(field_name(x) for x in parts) or "(top level)"
        msg = _printable(e["msg"].removeprefix("Value error, "))
        lines.append(f"  {loc}: {msg}")
    return "\n".join(lines)


def read_toml(path: Path, what: str, error: type[InputError]) -> tuple[dict[str, Any], bytes]:
    """The TOML table in ``path`` and the file's bytes; ``error`` names the file when it cannot be read."""
    try:
        raw = path.read_bytes()
        return tomllib.loads(raw.decode("utf-8")), raw
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise error(f"{path} is a directory, not a {what} file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def load_toml(path: Path, schema: type[BaseModel] | TypeAdapter, what: str, error: type[InputError],
              tag_key: str | None = None) -> tuple[Any, bytes]:
    """``path`` read as TOML and validated by ``schema`` (a model, or an adapter of a union
    discriminated by ``tag_key``), and the file's bytes; refusals are ``error`` naming the field."""
    data, raw = read_toml(path, what, error)
    try:
        value = schema.validate_python(data) if isinstance(schema, TypeAdapter) else schema.model_validate(data)
    except ValidationError as exc:
        tag = data.get(tag_key) if tag_key is not None else None
        raise error(describe_validation_error(path, exc, f"invalid {what}", tag)) from None
    return value, raw


def parse_seeds(text: str, error: type[Exception] = InputError) -> tuple[int, ...]:
    """'1000,1003' or '1000-1009' (or both, comma-separated) -> the seeds; ``error`` for bad text."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            if sep:
                a, b = int(lo), int(hi)
                if b < a:
                    raise ValueError
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise error(f"--seeds must be comma-separated seeds or ranges A-B (A <= B), got {part!r}") from None
    if any(s < 0 for s in seeds):
        raise error("--seeds must be non-negative")
    return tuple(seeds)
