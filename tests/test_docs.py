"""The docs show real commands and working links.

Every ``adaptive-mpc …`` command line in a ```bash block of README.md, calibration/README.md and
docs/**/*.md (continuation lines joined, commands chained after others with && split off) must
name a command that exists, use only options that command has (read from the click command behind
the typer app, so rich's wrapping of the help text does not matter; typer may bring its own copy
of click, so commands and options are recognized by their attributes), and its ``--help`` must
run.
docs/cli.md must document every command and option. Every relative link of the markdown files must
point to a file that exists, and an anchor to a heading that exists. Only ``--help`` is run: no
simulation.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from adaptive_mpc.cli import app

ROOT = Path(__file__).resolve().parents[1]
#: where command lines are checked
COMMAND_DOCS = sorted({ROOT / "README.md", ROOT / "calibration" / "README.md", *(ROOT / "docs").rglob("*.md")})
#: where links are checked
LINK_DOCS = sorted({*COMMAND_DOCS, ROOT / "CHANGELOG.md"})
CLI_MD = ROOT / "docs" / "cli.md"
PROGRAM = "adaptive-mpc"
SHELL_LANGUAGES = ("bash", "sh", "shell")
CHAIN = {"&&", "||", ";", "|", "&"}
REDIRECT = re.compile(r"^[<>]+&?$")
ENV_ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$", re.M)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
INLINE_CODE = re.compile(r"`[^`\n]*`")


# -- extraction and checks (pure functions, tested below on strings of their own) -------------------
def shell_blocks(markdown: str) -> list[str]:
    """The bodies of the ```bash (sh, shell) blocks of a markdown text."""
    return [body for lang, body in FENCE.findall(markdown) if lang in SHELL_LANGUAGES]


def command_lines(block: str) -> list[list[str]]:
    """The ``adaptive-mpc`` commands of a shell block, as tokens: backslash continuations joined,
    comments dropped, command chains (``&&``, ``||``, ``;``, ``|``) split, leading ``VAR=value``
    assignments and redirections (``> FILE``) left out."""
    commands = []
    for line in re.sub(r"\\\n", " ", block).splitlines():
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        try:
            tokens = list(lexer)
        except ValueError as exc:
            raise ValueError(f"cannot parse the shell line {line!r}: {exc}") from None
        current: list[str] = []
        skip_next = False
        for token in [*tokens, ";"]:
            if skip_next:
                skip_next = False
            elif token in CHAIN:
                while current and ENV_ASSIGNMENT.match(current[0]):
                    current.pop(0)
                if current and current[0] == PROGRAM:
                    commands.append(current)
                current = []
            elif REDIRECT.match(token):
                skip_next = True  # the redirection's target is no argument of the command
            else:
                current.append(token)
    return commands


def cli_root():
    """The click group behind the typer app."""
    return typer.main.get_command(app)


def is_group(command) -> bool:
    return isinstance(getattr(command, "commands", None), dict)


def resolve(tokens: list[str]) -> tuple[list[str], object, list[str]]:
    """(the subcommand path, its click command, the remaining arguments) of ``adaptive-mpc …``
    tokens; LookupError for a command that does not exist."""
    command = cli_root()
    path: list[str] = []
    rest = tokens[1:]
    while is_group(command) and rest and not rest[0].startswith("-"):
        name = rest[0]
        if name not in command.commands:
            where = " ".join([PROGRAM, *path])
            raise LookupError(f"{where} has no command {name!r} (it has {', '.join(sorted(command.commands))})")
        command = command.commands[name]
        path.append(name)
        rest = rest[1:]
    return path, command, rest


def option_names(command) -> set[str]:
    """Every long option of a click command (both sides of --x/--no-x), and --help."""
    names = {"--help"}
    for param in command.params:
        if param.param_type_name == "option":
            names.update(o for o in (*param.opts, *param.secondary_opts) if o.startswith("--"))
    return names


def problems(tokens: list[str]) -> list[str]:
    """What is wrong with one ``adaptive-mpc …`` command line: a command that does not exist, or
    options (``--foo``, ``--foo=bar``) that its command does not have."""
    try:
        path, command, rest = resolve(tokens)
    except LookupError as exc:
        return [str(exc)]
    known = option_names(command)
    used = [t.split("=", 1)[0] for t in rest if t.startswith("--")]
    name = " ".join([PROGRAM, *path])
    return [f"{name} has no option {o}" for o in used if o not in known]


def doc_commands(path: Path) -> list[list[str]]:
    return [tokens for block in shell_blocks(path.read_text(encoding="utf-8")) for tokens in command_lines(block)]


def doc_problems(path: Path) -> list[str]:
    """Every problem of every command line of a markdown file, each with the line."""
    return [f"{path.name}: {shlex.join(tokens)}: {p}" for tokens in doc_commands(path) for p in problems(tokens)]


def prose(markdown: str) -> str:
    """The text outside fenced blocks and inline code, where links are links."""
    return INLINE_CODE.sub("", FENCE.sub("", markdown))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces to -."""
    text = re.sub(r"[`*]", "", heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, text in HEADING.findall(FENCE.sub("", markdown)):
        base = slug(text)
        n = seen.get(base, 0)
        out.add(base if n == 0 else f"{base}-{n}")
        seen[base] = n + 1
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Relative links of a markdown file whose file, or whose heading anchor, does not exist (named
    relative to ``root``)."""
    text = path.read_text(encoding="utf-8")
    out = []
    for target in LINK.findall(prose(text)):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            out.append(f"{path.relative_to(root)}: {target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text(encoding="utf-8")):
            out.append(f"{path.relative_to(root)}: {target}: no heading #{anchor} in {dest.name}")
    return out


# -- the checker itself ------------------------------------------------------------------------------
def test_commands_are_found_in_chains_continuations_and_after_other_commands():
    block = ("python3 -m venv .venv && . .venv/bin/activate && pip install . && adaptive-mpc run\n"
             "adaptive-mpc calibrate --scenario urban \\\n    --budget-evals 3 --nope=1  # a comment --also\n"
             "ADAPTIVE_MPC_CODEGEN=0 adaptive-mpc simulate --json > out.json; adaptive-mpc review out.rrd\n"
             "python tools/bench_sim.py --repeats 5\n")
    assert command_lines(block) == [
        ["adaptive-mpc", "run"],
        ["adaptive-mpc", "calibrate", "--scenario", "urban", "--budget-evals", "3", "--nope=1"],
        ["adaptive-mpc", "simulate", "--json"],
        ["adaptive-mpc", "review", "out.rrd"],
    ]
    assert shell_blocks("text\n```bash\nadaptive-mpc run\n```\n\n```text\nadaptive-mpc run [--x]\n```\n") == [
        "adaptive-mpc run\n"]


@pytest.mark.parametrize(("line", "fragment"), [
    ("adaptive-mpc run --bogus", "adaptive-mpc run has no option --bogus"),
    ("adaptive-mpc calibrate --budget-evals=3 --made-up=1", "has no option --made-up"),
    ("adaptive-mpc simulat --json", "has no command 'simulat'"),
    ("adaptive-mpc table shw x.json", "adaptive-mpc table has no command 'shw'"),
    ("adaptive-mpc table show x.json --scenario urban", "adaptive-mpc table show has no option --scenario"),
])
def test_a_command_or_option_that_does_not_exist_is_a_problem(line, fragment):
    (tokens,) = command_lines(line)
    found = problems(tokens)
    assert any(fragment in p for p in found), found


@pytest.mark.parametrize("line", [
    "adaptive-mpc table show calibration/urban.json --situation curve --json",
    "adaptive-mpc run --no-progress --fixed-row urban=3 --no-rerun",
    "adaptive-mpc calibrate --no-resume --start-from-default --budget-steps 100",
    "adaptive-mpc review runs/tour.rrd --no-open",
    "adaptive-mpc simulate --theta=-3,0,0,0,0 --seed 3",
    "adaptive-mpc --help",
])
def test_real_options_are_no_problem(line):
    (tokens,) = command_lines(line)
    assert problems(tokens) == []


def test_a_doc_with_a_made_up_option_fails(tmp_path):
    copy = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    copy.write_text(text + "\n```bash\nadaptive-mpc simulate --scenario urban \\\n    --made-up-option 3\n```\n",
                    encoding="utf-8")
    assert doc_problems(ROOT / "README.md") == []
    assert doc_problems(copy) == ["README.md: adaptive-mpc simulate --scenario urban --made-up-option 3: "
                                  "adaptive-mpc simulate has no option --made-up-option"]


def test_a_link_to_a_missing_file_or_heading_is_broken(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## A `code` heading, with punctuation\n", encoding="utf-8")
    doc = tmp_path / "page.md"
    doc.write_text("[ok](other.md) [ok](other.md#a-code-heading-with-punctuation) [ok](#here) "
                   "[web](https://example.org/x) `[code](nowhere.md)`\n\n# Here\n\n"
                   "[gone](missing.md) [no heading](other.md#nowhere)\n", encoding="utf-8")
    assert broken_links(doc, tmp_path) == ["page.md: missing.md: no such file",
                                           "page.md: other.md#nowhere: no heading #nowhere in other.md"]


# -- the docs ----------------------------------------------------------------------------------------
DOC_COMMANDS = [(path, tokens) for path in COMMAND_DOCS for tokens in doc_commands(path)]


def test_the_docs_show_command_lines_including_the_quick_start():
    assert len(DOC_COMMANDS) >= 20
    readme = [tokens for path, tokens in DOC_COMMANDS if path.name == "README.md" and path.parent == ROOT]
    assert ["adaptive-mpc", "run"] in readme  # the end of the quick start's chained install line


@pytest.mark.parametrize(("path", "tokens"), DOC_COMMANDS,
                         ids=[f"{p.relative_to(ROOT)}: {shlex.join(t)[:80]}" for p, t in DOC_COMMANDS])
def test_every_command_line_of_the_docs_exists_with_its_options(path, tokens):
    assert problems(tokens) == []


def test_the_help_of_every_command_the_docs_show_runs():
    runner = CliRunner()
    paths = sorted({tuple(resolve(tokens)[0]) for _, tokens in DOC_COMMANDS})
    assert len(paths) >= 6
    for path in paths:
        result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
        assert result.exit_code == 0, (path, result.output)
        assert "Usage:" in result.output


def _all_commands(command, path: tuple[str, ...] = ()):
    if is_group(command):
        for name, sub in command.commands.items():
            yield from _all_commands(sub, (*path, name))
    else:
        yield path, command


def test_the_command_reference_documents_every_command_and_option():
    text = CLI_MD.read_text(encoding="utf-8")
    headings = anchors(text)
    missing = []
    for path, command in _all_commands(cli_root()):
        if slug(" ".join([PROGRAM, *path])) not in headings:
            missing.append(f"no section '## {' '.join([PROGRAM, *path])}'")
        missing += [f"{' '.join(path)} {o}" for o in sorted(option_names(command) - {"--help"})
                    if not re.search(re.escape(o) + r"(?![\w-])", text)]
    assert missing == []


@pytest.mark.parametrize("path", LINK_DOCS, ids=[str(p.relative_to(ROOT)) for p in LINK_DOCS])
def test_relative_links_resolve(path):
    assert broken_links(path) == []


def test_the_readme_library_example_runs(monkeypatch, capsys, tmp_path):
    text = (ROOT / "README.md").read_text()
    code = text.split("## The library", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)  # as a user runs it: anywhere, not in the repository
    monkeypatch.delenv("ADAPTIVE_MPC_TABLES", raising=False)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["result"].feasible and scope["outcome"].reason.value == "ok"
    assert scope["scheduler"].situation is not None and not scope["scheduler"].warnings
    assert len(capsys.readouterr().out.splitlines()) == 3  # what the three prints show


def test_the_stable_names_are_importable_from_the_package():
    import adaptive_mpc

    for name in adaptive_mpc.__all__:
        assert getattr(adaptive_mpc, name) is not None, name
    with pytest.raises(AttributeError):
        adaptive_mpc.no_such_name  # noqa: B018
