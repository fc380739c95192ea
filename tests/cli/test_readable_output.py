"""What a person reads at 80 columns: every command's --help with descriptions wide enough to read,
nothing cut and no number split over two lines; tables whose numbers stay on one line; review's
width off a terminal, its units and what it says about the viewer; each command's help naming only
what it accepts; the θ legend of a table."""

import itertools
import json
import re
from enum import Enum

import pytest
import typer
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule.table import shipped_tables_dir

runner = CliRunner()
WIDTH = 80
MIN_DESCRIPTION = 40
BORDER = " │╭╮╰╯─"


def _command_paths(command, path=()):
    """Every command of the click tree under ``command``, as its argv path (the root as ())."""
    yield path, command
    for name, sub in sorted((getattr(command, "commands", None) or {}).items()):
        if not sub.hidden:
            yield from _command_paths(sub, (*path, name))


COMMANDS = list(_command_paths(typer.main.get_command(app)))


def _help(path, columns=WIDTH):
    res = runner.invoke(app, [*path, "--help"], env={"COLUMNS": str(columns)}, prog_name="adaptive-mpc")
    assert res.exit_code == 0, res.output
    return res.stdout


def _shown_default(param) -> str | None:
    """What ``[default: …]`` must show for ``param`` (None: no default shown), from the click Option."""
    if getattr(param, "param_type_name", "") != "option" or not param.show_default:
        return None
    if isinstance(param.show_default, str):
        return param.show_default
    value = param.default
    if value is None or callable(value):
        return None
    if param.is_flag:
        if not param.secondary_opts:
            return None
        return (param.opts if value else param.secondary_opts)[0].lstrip("-")
    if isinstance(value, (list, tuple)):
        return ", ".join(str(v.value if isinstance(v, Enum) else v) for v in value) or None
    return str(value.value if isinstance(value, Enum) else value)


def _is_row(line: str) -> bool:
    """The first line of an entry of an option, argument or command list (not a continuation)."""
    body = line.lstrip("│")
    return bool(body.strip()) and len(body) - len(body.lstrip(" *")) <= 5


def _entries(text: str, names: dict[str, list[str]]):
    """For each entry (name -> the words its row may start with): the column its description starts
    at and the description's lines, as rendered."""
    lines = text.splitlines()
    right = max(len(line.rstrip(BORDER)) for line in lines)
    found = {}
    for key, starts in names.items():
        first_word = key.split()[0] if key else ""
        for i, line in enumerate(lines):
            body = line.lstrip("│*").lstrip(" *")
            if not _is_row(line) or not any(re.match(rf"{re.escape(s)}(?![\w-])", body) for s in starts):
                continue
            word = re.compile(rf"(?<=\s\s){re.escape(first_word)}(?!\S)")
            names_end = line.index(body) + len(body.split()[0])
            j, m = i, word.search(line, names_end)
            if m is None:  # the description starts on the next line
                j, m = i + 1, word.search(lines[i + 1])
            assert m is not None, f"{starts[0]}: description {key!r} not found in\n{text}"
            col = m.start()
            block = [lines[j][col:].rstrip(BORDER)]
            for nxt in lines[j + 1:]:
                if _is_row(nxt) or not nxt.strip(BORDER) or nxt.lstrip().startswith(("╰", "│ ─")):
                    break
                block.append(nxt[col:].rstrip(BORDER))
            found[starts[0]] = (col, right - col, block)
            break
        else:
            raise AssertionError(f"no row for {starts} in\n{text}")
    return found


def _joined(block: list[str]) -> str:
    return " ".join(" ".join(part.split()) for part in block)


def _split_number(upper: str, lower: str) -> bool:
    """Whether a number runs from the end of ``upper`` on into ``lower`` (``0.026`` / ``2``)."""
    return bool(re.search(r"(\d[.,]?|\d[eE]?-?|[^\w\s]-)$", upper.rstrip()) and re.match(r"[\d.]", lower.lstrip()))


@pytest.mark.parametrize("path,command", COMMANDS, ids=lambda p: " ".join(p) if isinstance(p, tuple) else "")
@pytest.mark.parametrize("columns", [WIDTH, None], ids=["COLUMNS=80", "piped"])
def test_help_reads_at_80_columns(path, command, columns, monkeypatch):
    if columns is None:  # piped, no COLUMNS: the width a pipe gets
        monkeypatch.delenv("COLUMNS", raising=False)
        res = runner.invoke(app, [*path, "--help"], prog_name="adaptive-mpc")
        assert res.exit_code == 0, res.output
        text = res.stdout
    else:
        text = _help(path, columns)
    where = f"adaptive-mpc {' '.join(path)} --help"
    lines = text.splitlines()
    assert all(len(line) <= WIDTH for line in lines), f"{where}: a line over {WIDTH} columns\n{text}"
    assert "…" not in text, f"{where}: something cut\n{text}"
    for upper, lower in itertools.pairwise(lines):
        assert not _split_number(upper, lower), f"{where}: a number split over\n{upper}\n{lower}"

    params = [p for p in command.params if p.help and not p.hidden]
    entries = {" ".join(p.help.split()): [*p.opts, *p.secondary_opts]
               if p.param_type_name == "option" else [p.name] for p in params}
    subs = {name: sub for name, sub in (getattr(command, "commands", None) or {}).items() if not sub.hidden}
    for name, sub in subs.items():
        short = sub.get_short_help_str(limit=10_000)
        entries[short] = [name]
    found = _entries(text, entries)
    for p in params:
        key = [*p.opts, *p.secondary_opts][0] if p.param_type_name == "option" else p.name
        _, width, block = found[key]
        assert width >= MIN_DESCRIPTION, f"{where}: {key}'s description is {width} columns wide\n{text}"
        joined = _joined(block)
        assert " ".join(p.help.split()) in joined, f"{where}: {key}'s help is not shown whole: {joined!r}"
        default = _shown_default(p)
        if default is not None:
            assert re.search(rf"default: {re.escape(default)}[];]", joined), \
                f"{where}: {key}'s default {default!r} is not shown whole: {joined!r}"
        for upper, lower in itertools.pairwise(block):
            assert not _split_number(upper, lower), f"{where}: {key}: a number split over\n{upper}\n{lower}"
    for name, sub in subs.items():
        _, width, block = found[name]
        assert width >= MIN_DESCRIPTION, f"{where}: {name}'s description is {width} columns wide\n{text}"
        joined = _joined(block)
        assert not joined.endswith("..."), f"{where}: {name}'s summary is cut: {joined!r}"
        assert joined == sub.get_short_help_str(limit=10_000), f"{where}: {name}'s summary: {joined!r}"


# --- tables: a number is never broken over two lines ---------------------------------------------

def _table_lines(text: str) -> list[list[str]]:
    """The body lines of the rich tables in ``text``, each split into its cells (between │)."""
    return [line.strip("│┃").split("│") for line in text.splitlines() if line.startswith("│") and line.endswith("│")]


def _rows_whole(text: str, expected: list[list[str | None]]) -> list[list[str | None]]:
    """The expected rows (their cells as printed, None for a cell not checked) that no line of the
    tables in ``text`` shows whole, in order, each number a word of its own: a number broken over two
    lines leaves its row unmatched. The first cell, where given, is the line's first."""
    lines = [" ".join(cells).split() for cells in _table_lines(text)]

    def shown(row, words) -> bool:
        want = [w for cell in row if cell is not None for w in cell.split()]
        if row[0] is not None and (not words or words[0] != row[0].strip()):
            return False
        it = iter(words)
        return all(any(w == x for x in it) for w in want)

    return [row for row in expected if not any(shown(row, words) for words in lines)]


def test_the_row_check_sees_a_broken_number():
    assert _rows_whole("│ 0 │ 0.026 │ run, │\n│   │     2 │ curve │", [["0", "0.0262", None]]) == [["0", "0.0262", None]]
    assert not _rows_whole("│ 0 │ 0.0262 │ run, │\n│   │        │ curve │", [["0", "0.0262", None]])


def _show(*args, columns=WIDTH):
    res = runner.invoke(app, list(args), env={"COLUMNS": str(columns)})
    assert res.exit_code == 0, res.output
    return res.stdout


def _table_cases():
    from adaptive_mpc.schedule.policy import load_policy
    from adaptive_mpc.sim.registry import closed_loop_kinds

    policy = load_policy()[0]
    for kind in closed_loop_kinds():
        path = str(shipped_tables_dir() / f"{kind}.json")
        yield pytest.param(("table", "show", path), id=f"table show {kind}")
        for situation in policy.for_world(kind).names:
            yield pytest.param(("table", "show", path, "--situation", situation), id=f"{kind} {situation}")
    yield pytest.param(("scenario", "list"), id="scenario list")


def _expected_rows(args) -> list[list[str | None]]:
    """Each row's cells as the presenter prints them, from the command's --json."""
    found = json.loads(_show(*args, "--json"))
    if args[0] == "scenario":
        return [[s["name"], s["kind"], None, None] for s in found["scenarios"] if "error" not in s]
    if "--situation" in args:
        return [[str(r["row"]), " ".join(f"{v:5.2f}" for v in r["theta"]),
                 *(f"{r['objectives'][n]:.4f}" if r["objectives"] else "–" for n in ("J1", "J2", "J3")),
                 f"{r['time_share']:.1%}", "–" if r["margin"] is None else f"{r['margin']:.2f}",
                 "–" if r["score"] is None else f"{r['score']:.4f}", None] for r in found["rows"]]
    return [[str(i), " ".join(f"{v:5.2f}" for v in r["theta"]),
             *(f"{r['objectives'][n]:.4f}" for n in ("J1", "J2", "J3")), None] for i, r in enumerate(found["rows"])]


@pytest.mark.parametrize("terminal", [False, True], ids=["COLUMNS=80", "terminal"])
@pytest.mark.parametrize("args", list(_table_cases()))
def test_shipped_tables_at_80_columns_keep_every_number_whole(args, terminal, monkeypatch):
    if terminal:  # an 80-column terminal: the console's own width, as rich measures it there
        import io

        from adaptive_mpc.cli import present

        buf = io.StringIO()
        monkeypatch.setattr(present, "console", type(present.console)(file=buf, width=WIDTH, force_terminal=True,
                                                                      color_system=None))
        _show(*args)
        text = buf.getvalue()
    else:
        text = _show(*args)
    expected = _expected_rows(args)
    assert expected and not _rows_whole(text, expected), f"{' '.join(args)}: rows not shown whole\n{text}"
    assert "…" not in text
    if "--situation" not in args:  # the whole tables fit 80 columns; a situation's view may be wider
        assert max(len(line) for line in text.splitlines()) <= WIDTH, text
    if args[0] == "scenario":  # prose folds at its spaces: every number in it stays whole
        words = set(" ".join(text.replace("│", " ").split()).split())
        for s in json.loads(_show(*args, "--json"))["scenarios"]:
            for number in re.findall(r"\d[\d.]*\d|\d", s.get("description", "")):
                assert any(number in w for w in words), (number, text)


def test_a_table_whose_numbers_do_not_fit_is_printed_wider_not_cut():
    path = str(shipped_tables_dir() / "urban.json")
    text = _show("table", "show", path, "--situation", "curve")
    table = [line for line in text.splitlines() if line.startswith(("│", "┃", "┏", "└"))]
    assert len({len(line) for line in table}) == 1 and len(table[0]) > WIDTH  # one width, all of it
    assert "◀ in force" in text


def _mission_summary() -> dict:
    """What ``run`` hands its presenter: two legs, one crashed, each with its situations."""
    sit = {"objectives": {"J1": 0.02617, "J2": 0.024213, "J3": 1.946512}, "time_share": 0.4973, "score": 0.155812,
           "switches_into": 3}
    leg = {"name": "urban", "seed": None, "mode": "scheduled", "reason": "ok", "detail": "",
           "duration_s": 84.61, "objectives": {"J1": 0.069812, "J2": 0.113812, "J3": 1.846912}, "score": 0.207612,
           "switches": 12, "situations": {"straight_slow": sit, "curve": sit, "straight": sit}}
    crashed = {**leg, "name": "highway", "seed": 1000, "reason": "collision", "detail": "with vehicle 3 at 41.2 s",
               "objectives": None, "score": None, "situations": {"follow": {**sit, "objectives": None,
                                                                               "score": None}}}
    return {"score": None, "switches": 24, "duration_s": 125.8, "wall_time_s": 31.2, "legs": [leg, crashed],
            "baseline": {"score": 0.2459}, "gain_over_baseline": None}


def test_a_mission_table_at_80_columns_keeps_every_number_whole(monkeypatch):
    import io

    from adaptive_mpc.cli import present

    buf = io.StringIO()
    monkeypatch.setattr(present, "console", present._Stdout(file=buf, width=WIDTH, color_system=None))
    present.mission(_mission_summary(), "tour")
    text = buf.getvalue()
    legs = [[None, None, "84.6 s", "0.070", "0.114", "1.847", "0.2076", "12"],
            [None, "straight_slow", "50%", "0.026", "0.024", "1.947", "0.1558", "3"],
            [None, None, "84.6 s", "–", "–", "–", "inf", "12"]]
    assert not _rows_whole(text, legs), text
    assert max(len(line) for line in text.splitlines()) <= WIDTH and "…" not in text, text


@pytest.mark.parametrize("report", ["validation/tour/report.md", "urban-300/report.md"])
def test_a_markdown_report_on_a_terminal_keeps_every_number_whole(report, monkeypatch):
    import io
    from pathlib import Path

    from adaptive_mpc.cli import present
    from adaptive_mpc.cli import report as markdown_report

    markdown = (Path(__file__).resolve().parents[2] / "docs" / "benchmarks" / report).read_text()
    buf = io.StringIO()
    monkeypatch.setattr(present, "console", present._Stdout(file=buf, width=WIDTH, force_terminal=True,
                                                            color_system=None))
    markdown_report.report(markdown)
    text = buf.getvalue()
    from adaptive_mpc.cli.report import _NUMBER_CELL, _TABLE_RULE, _cells

    lines = markdown.splitlines()
    expected = [[c.replace("*", "") if _NUMBER_CELL.fullmatch(c.replace("*", "")) else None for c in _cells(line)]
                for above, line in itertools.pairwise(lines)  # a table's rows: below its header and rule
                if line.startswith("|") and above.startswith("|") and not _TABLE_RULE.fullmatch(line)]
    expected = [row for row in expected if any(row)]
    assert expected and not _rows_whole(text, expected), text
    assert "|---" not in text and "…" not in text
    off = io.StringIO()  # off a terminal: the markdown as written, every line whole
    monkeypatch.setattr(present, "console", present._Stdout(file=off, color_system=None))
    monkeypatch.setattr("sys.stdout", off)
    markdown_report.report(markdown)
    assert off.getvalue().rstrip("\n") == markdown.rstrip("\n")


# --- review: the width off a terminal, the units, the viewer --------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rrd = tmp_path_factory.mktemp("review") / "s.rrd"
    res = runner.invoke(app, ["simulate", "--scenario", "urban", "--rerun", str(rrd), "--no-progress"])
    assert res.exit_code == 0, res.output
    return rrd


@pytest.fixture
def no_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")


def test_review_off_a_terminal_is_80_columns_or_COLUMNS(recording, no_display, monkeypatch):
    monkeypatch.delenv("COLUMNS", raising=False)
    res = runner.invoke(app, ["review", str(recording)])
    assert res.exit_code == 0, res.output
    assert max(len(line) for line in res.stdout.splitlines()) == WIDTH, res.stdout
    wide = runner.invoke(app, ["review", str(recording)], env={"COLUMNS": "120"})
    assert WIDTH < max(len(line) for line in wide.stdout.splitlines()) <= 120, wide.stdout


def test_review_prints_objectives_with_their_units_and_meaning(recording, no_display):
    text = _show("review", str(recording))
    assert re.search(r"J1 [\d.]+ m/s, J2 [\d.]+ m, J3 [\d.]+ m/s²", text)
    assert "J1 RMS speed error [m/s]" in text and "J2 RMS lateral error [m]" in text
    assert "J3 RMS acceleration [m/s²]" in text


def test_a_mission_review_prints_each_legs_objectives_with_units(monkeypatch):
    import io

    from adaptive_mpc.cli import present

    buf = io.StringIO()
    monkeypatch.setattr(present, "console", present._Stdout(file=buf, width=WIDTH, color_system=None))
    result = {"score": 0.2076, "baseline": {"score": 0.2459}, "legs": _mission_summary()["legs"]}
    summary = {"kind": "mission", "name": "tour", "result": result, "time_ranges": {"sim_time": [0, 125.8]},
               "events": 3, "warnings": 0, "crashed": False, "crash": None, "entities": ["/world/car"],
               "switches": {"total": 24, "per_leg": {"urban": 12}, "per_situation": {"urban": {"curve": 6}}},
               "supervisor": {"interventions": 0, "reasons": {}}, "viewer": "opened"}
    present.review("m.rrd", summary)
    values = " ".join(" ".join(cells[-1].split()) for cells in _table_lines(buf.getvalue()))
    assert "ok, score 0.2076, J1 0.070 m/s, J2 0.114 m, J3 1.847 m/s²" in values, buf.getvalue()
    assert "J1 RMS speed error [m/s]" in " ".join(buf.getvalue().split())


def test_review_without_a_display_says_what_is_missing_not_to_install_rerun(recording, no_display):
    text = " ".join(_show("review", str(recording)).split())
    assert "pip install" not in text
    assert f"rerun {recording} on a machine with a display" in text and "no display" in text
    refused = runner.invoke(app, ["review", str(recording), "--open"])
    assert refused.exit_code == 2 and "no display" in refused.output


def test_review_with_a_display_but_no_viewer_program_says_so(recording, monkeypatch):
    from adaptive_mpc.viz import review as rv

    monkeypatch.setenv("DISPLAY", ":0")
    assert rv.viewer_program() is not None  # rerun-sdk ships it
    text = " ".join(_show("review", str(recording), "--no-open").split())
    assert text.endswith(f"to look at it: rerun {recording}") and "pip install" not in text
    monkeypatch.setattr(rv, "viewer_program", lambda: None)
    text = " ".join(_show("review", str(recording)).split())  # not opened: nothing to open it with
    assert "no rerun viewer program" in text and "pip install" not in text


# --- each command's help names what it accepts; a table says what θ1..θ5 are --------------------

def _option(path, name):
    command = typer.main.get_command(app)
    for part in path:
        command = command.commands[part]
    return next(p for p in command.params if name in p.opts)


def test_each_commands_scenario_help_names_only_what_it_accepts():
    from adaptive_mpc.scenario import load_scenario, scenario_names
    from adaptive_mpc.sim.registry import has_world

    def listed(path):
        return set(re.search(r"scenario name \(([^)]*)\)", _option(path, "--scenario").help)[1].split(", "))

    driven = {n for n in scenario_names() if has_world(load_scenario(n)[0])}
    assert driven and driven < set(scenario_names())  # the synthetic test problems have no world
    assert listed(("simulate",)) == driven
    assert listed(("calibrate",)) == listed(("benchmark",)) == set(scenario_names())
    test_problem = min(set(scenario_names()) - driven)
    assert test_problem not in _help(("simulate",))
    refused = runner.invoke(app, ["simulate", "--scenario", test_problem, "--no-progress"])
    assert refused.exit_code == 2 and "no closed loop" in refused.output


@pytest.mark.parametrize("extra", [(), ("--situation", "curve")], ids=["rows", "situation"])
def test_table_show_says_which_weights_theta1_to_theta5_are(extra):
    text = " ".join(_show("table", "show", str(shipped_tables_dir() / "urban.json"), *extra).split())
    assert "log10" in text
    for mapping in ("θ1→q_x=q_y=p_x=p_y", "θ2→q_a=p_a", "θ3→r_a", "θ4→r_ω", "θ5→r_v"):
        assert mapping in text, text[-400:]
    assert "J1 RMS speed error [m/s]" in text


def test_json_output_carries_no_legend():
    res = runner.invoke(app, ["table", "show", str(shipped_tables_dir() / "urban.json"), "--json"])
    assert res.exit_code == 0 and "θ1→" not in res.stdout and json.loads(res.stdout)["rows"]
