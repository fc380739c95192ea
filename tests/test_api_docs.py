"""The API reference: every stable name (``adaptive_mpc.__all__``) has a docstring that says what it
takes (``Args:``, with every parameter), gives (``Returns:``) and refuses, and the generated HTML
(``tools/build_api_docs.py``, pdoc) shows each name with its ``Args`` section."""

from __future__ import annotations

import dataclasses
import html
import inspect
import re
import subprocess
import sys
from pathlib import Path

import pydantic
import pytest

import adaptive_mpc

ROOT = Path(__file__).resolve().parents[1]
SECTION = re.compile(r"^(Args|Arguments|Returns|Yields|Raises|Attributes|Example|Examples|Note|Notes):\s*$", re.M)


def _section(doc: str, name: str) -> str | None:
    """The body of a Google-style section (``Args:``, ``Returns:``) of a dedented docstring."""
    heads = list(SECTION.finditer(doc))
    for i, m in enumerate(heads):
        if m.group(1) == name:
            end = heads[i + 1].start() if i + 1 < len(heads) else len(doc)
            return doc[m.end():end]
    return None


def _documented_args(doc: str) -> list[str]:
    """The parameter names an ``Args:`` section documents (``*args`` and ``**kwargs`` as written)."""
    body = _section(doc, "Args") or ""
    return re.findall(r"^ {4}(\*{0,2}\w+)(?: \([^)]*\))?:", body, re.M)


def _parameters(obj) -> list[str]:
    """What a caller passes: the signature's parameters but self/cls and private ones, ``*args`` and
    ``**kwargs`` as written."""
    out = []
    for p in inspect.signature(obj).parameters.values():
        if p.name in ("self", "cls") or p.name.startswith("_"):
            continue
        out.append({p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name)
    return out


def _returns_something(func) -> bool:
    annotation = inspect.signature(func).return_annotation
    return annotation not in (None, "None", inspect.Signature.empty)


def _methods(cls) -> dict[str, object]:
    """The public methods a class defines itself (functions, class- and static methods)."""
    out = {}
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, classmethod | staticmethod):
            member = member.__func__
        if inspect.isfunction(member):
            out[name] = member
    return out


def _problems_of_function(where: str, func, doc: str | None) -> list[str]:
    if not doc:
        return [f"{where}: no docstring"]
    out = []
    params = _parameters(func)
    if params:
        documented = _documented_args(doc)
        if not documented:
            out.append(f"{where}: no Args section")
        out += [f"{where}: Args does not name {p}" for p in params if p not in documented]
    if _returns_something(func) and _section(doc, "Returns") is None:
        out.append(f"{where}: no Returns section")
    return out


def docstring_problems(name: str) -> list[str]:
    """What the docstrings of one stable name lack."""
    obj = getattr(adaptive_mpc, name)
    doc = inspect.getdoc(obj)
    if not inspect.isclass(obj):
        return _problems_of_function(name, obj, doc)
    if not vars(obj).get("__doc__"):
        return [f"{name}: no class docstring"]
    out = []
    # the constructor's arguments, in the class docstring (a pydantic model is loaded, not built:
    # its fields are its schema, described in prose)
    if not issubclass(obj, pydantic.BaseModel):
        documented = _documented_args(doc)
        params = ["*args"] if issubclass(obj, BaseException) else _parameters(obj)  # an error: its message
        if params and not documented:
            out.append(f"{name}: no Args section for the constructor")
        out += [f"{name}: Args does not name {p}" for p in params if p not in documented]
    for method, func in _methods(obj).items():
        out += _problems_of_function(f"{name}.{method}", func, inspect.getdoc(func))
    for prop, member in vars(obj).items():
        if isinstance(member, property) and not prop.startswith("_") and not member.__doc__:
            out.append(f"{name}.{prop}: no docstring")
    return out


CHECKED = sorted(adaptive_mpc.__all__)


# -- the checker on docstrings of its own ---------------------------------------------------------
def _good(kind: str, scenario_hash: str | None = None, *names: str) -> int:
    """One line.

    Args:
        kind: a kind.
        scenario_hash: a digest.
        *names: names.

    Returns:
        A number.
    """
    return 0


def _bad(kind: str, other: int) -> int:
    """One line.

    Args:
        kind: a kind.
    """
    return 0


def test_the_checker_finds_an_undocumented_parameter_and_a_missing_returns():
    assert _documented_args(inspect.getdoc(_good)) == ["kind", "scenario_hash", "*names"]
    assert _problems_of_function("_good", _good, inspect.getdoc(_good)) == []
    assert _problems_of_function("_bad", _bad, inspect.getdoc(_bad)) == ["_bad: Args does not name other",
                                                                         "_bad: no Returns section"]
    assert _problems_of_function("x", _bad, None) == ["x: no docstring"]


# -- the docstrings ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", CHECKED)
def test_every_stable_name_has_args_returns_and_its_methods_too(name):
    assert docstring_problems(name) == []


def test_a_dataclass_documents_every_field_it_is_built_from():
    for name in CHECKED:
        obj = getattr(adaptive_mpc, name)
        if dataclasses.is_dataclass(obj):
            fields = [f.name for f in dataclasses.fields(obj) if f.init and not f.name.startswith("_")]
            assert set(fields) <= set(_documented_args(inspect.getdoc(obj))), name


# -- the generated reference ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def api_html(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("api")
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "build_api_docs.py"), "--out", str(out)],
                          capture_output=True, text=True, cwd=out, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (out / "index.html").is_file()
    for module in ("adaptive_mpc/schedule/scheduler.html", "adaptive_mpc/sim/world.html"):
        assert (out / module).is_file(), module
    return (out / "adaptive_mpc.html").read_text(encoding="utf-8")


def _rendered(page: str, anchor: str, tag: str = "section") -> str:
    """The HTML of one documented object of a pdoc page (a ``<section id=...>`` of the module, a
    ``<div id="Class.member">`` of a class), up to the next one."""
    start = page.find(f'<{tag} id="{anchor}"')
    assert start >= 0, f"{anchor} is not in the API reference"
    body = page.index(">", start)
    ends = [i for i in (page.find("<section id=", body), page.find('class="classattr"', body)) if i > 0]
    return page[start:min(ends) if ends else len(page)]


def _shows_args(rendered: str, doc: str) -> list[str]:
    """What of a docstring's Args section the rendered HTML lacks."""
    args = _documented_args(doc)
    if not args:
        return []
    out = [] if '<h6 id="arguments">Arguments:</h6>' in rendered else ["no Arguments heading"]
    text = html.unescape(re.sub(r"<[^>]+>", "", rendered))
    return out + [f"no argument {a}" for a in args if f"{a.lstrip('*')}:" not in text]


@pytest.mark.parametrize("name", sorted(adaptive_mpc.__all__))
def test_the_api_reference_shows_every_stable_name_with_its_args(api_html, name):
    obj = getattr(adaptive_mpc, name)
    rendered = _rendered(api_html, name)
    doc = inspect.getdoc(obj) or ""
    opening = " ".join(doc.replace("`", "").split()[:4])  # the summary's first words, as markdown renders them
    assert opening in " ".join(html.unescape(re.sub(r"<[^>]+>", "", rendered)).split()), name
    assert _shows_args(rendered, doc) == [], name
    if inspect.isclass(obj):
        for method, func in _methods(obj).items():
            member = _rendered(api_html, f"{name}.{method}", "div")
            assert _shows_args(member, inspect.getdoc(func) or "") == [], f"{name}.{method}"
