"""What the commands print: results on stdout (a rich table, or one JSON object with ``--json``),
warnings and errors on stderr.

Tables never break a number over two lines: their numeric columns do not wrap (their headers do,
when the table needs the room), their text columns fold, and a table whose numbers do not fit the
width at all is printed wider than it rather than cut (``show``)."""

from __future__ import annotations

import json
import os
import shlex
from contextlib import contextmanager

import typer
from rich.console import Console, ConsoleDimensions
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from adaptive_mpc.control.weights import THETA_WEIGHTS, theta_to_weights
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES, OBJECTIVE_UNITS

#: the width of stdout off a terminal (a pipe, a file) where COLUMNS is not set
OFF_TERMINAL_WIDTH = 80
#: a text column keeps room for its longest word, up to ``TEXT_WORD_MAX`` columns, and for
#: ``TEXT_LINE_MIN`` columns of its text, before its table is printed wider than the console
TEXT_WORD_MAX = 14
TEXT_LINE_MIN = 10
#: what J1..J3 measure (their names and units: ``sim.objectives``)
OBJECTIVE_MEANINGS = dict(zip(OBJECTIVE_NAMES, ("RMS speed error", "RMS lateral error", "RMS acceleration"),
                              strict=True))


class _Stdout(Console):
    """stdout: a terminal's own width; off a terminal COLUMNS when set, else ``OFF_TERMINAL_WIDTH``
    (rich would take the width of whichever other stream is a terminal, a line of 200 columns in a
    pipe). ``at_least`` widens it for a table that needs more (``show``)."""

    at_least = 0

    @property
    def size(self) -> ConsoleDimensions:
        size = super().size
        width = size.width
        if not self.is_terminal:
            columns = os.environ.get("COLUMNS", "")
            width = int(columns) if columns.isdigit() and int(columns) > 0 else OFF_TERMINAL_WIDTH
        return ConsoleDimensions(max(width, self.at_least), size.height)

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        Console.size.fset(self, new_size)


console = _Stdout()
err = Console(stderr=True, soft_wrap=True)  # messages hold paths and commands: never broken


def unit(text: str) -> str:
    """A unit as printed: ``m/s^2`` (the files' spelling) as ``m/s²``."""
    return text.replace("^2", "²")


def _weight_symbol(field: str) -> str:
    """A ``Weights`` field as the paper writes it: q_xy -> q_x=q_y, r_omega -> r_ω."""
    head, _, tail = field.partition("_")
    tail = {"omega": "ω", "psi": "ψ"}.get(tail, tail)
    return f"{head}_x={head}_y" if tail == "xy" else f"{head}_{tail}"


def theta_legend() -> str:
    """Which weights each θi sets (``control.weights.THETA_WEIGHTS``), as the tables print it."""
    return "θi = log10 of the weights it sets: " + ", ".join(
        f"θ{i}→{'='.join(_weight_symbol(f) for f in fields)}" for i, fields in enumerate(THETA_WEIGHTS, 1))


def objective_legend(names=OBJECTIVE_NAMES, units=OBJECTIVE_UNITS) -> str:
    """What J1..J3 are, with their units: ``J1 RMS speed error [m/s], …``."""
    return ", ".join(f"{n} {OBJECTIVE_MEANINGS.get(n, '')} [{unit(u)}]".replace("  ", " ")
                     for n, u in zip(names, units, strict=True))


#: θ1..θ5 as one column, each entry five wide (-3.00 to 4.00): six numbers fewer borders than five columns
THETA_HEADER = " ".join(f"θ{i}".rjust(5) for i in range(1, 6))


def _theta_cell(theta) -> str:
    return " ".join(f"{v:5.2f}" for v in theta)


def header_cell(name: str) -> Text:
    """A column header that may wrap at its spaces even where its column does not (``J1`` / ``[m/s]``)."""
    return Text(name, no_wrap=False, overflow="fold")


def _columns(table: Table, names, left=()) -> None:
    """Columns whose headers are text, not markup (``J1 [m/s]``): the ``left`` ones text that folds,
    the others numbers, right-aligned and never wrapped."""
    for name in names:
        if name in left:
            table.add_column(header_cell(name), justify="left", overflow="fold")
        else:
            table.add_column(header_cell(name), justify="right", no_wrap=True)


def _pairs(title: str) -> Table:
    """A table of names and values (``simulate``, ``calibrate``, ``review``): both fold, words whole."""
    table = Table(title=title, show_header=False)
    table.add_column(overflow="fold")
    table.add_column(overflow="fold")
    return table


def _numbers_table(**kwargs) -> Table:
    """A table of many numeric columns (a Pareto table's rows, a mission's legs): one space between a number and the
    next border, none at the edges, so that twelve numbers fit 80 columns."""
    return Table(collapse_padding=True, pad_edge=False, caption_justify="left", **kwargs)


def _cell_width(cell, words: bool = False) -> int:
    """A cell's width in columns (``words``: its longest word's)."""
    text = cell if isinstance(cell, Text) else Text.from_markup(str(cell)) if isinstance(cell, str) else None
    if text is None:
        return 1
    plain = text.plain
    return max((Text(w).cell_len for w in plain.split()), default=0) if words else \
        max((Text(line).cell_len for line in plain.splitlines()), default=0)


def _needed_width(table: Table, wrap_headers: bool) -> int:
    """The narrowest console the table fits without breaking a number: every numeric column as
    wide as its widest number (and its header, or the header's longest word with ``wrap_headers``),
    every text column folded to its longest word (``TEXT_WORD_MAX``, ``TEXT_LINE_MIN``); padding and borders as rich counts them."""
    _, right, _, left = table.padding
    n = len(table.columns)
    width = (n - 1 + (2 if table.show_edge else 0)) if table.box else 0
    for i, column in enumerate(table.columns):
        pad_left, pad_right = (0, abs(right)) if table.collapse_padding else (left, right)
        if not table.pad_edge:
            pad_left = 0 if i == 0 else pad_left
            pad_right = 0 if i == n - 1 else pad_right
        cells = [_cell_width(c) for c in column.cells]
        header = _cell_width(column.header, words=wrap_headers) if table.show_header else 0
        if column.no_wrap:
            content = max([header, *cells])
        else:
            texts = [column.header, *column.cells]
            line = min(TEXT_LINE_MIN, max(_cell_width(c) for c in texts))
            content = min(TEXT_WORD_MAX, max(line, *(_cell_width(c, words=True) for c in texts)))
        width += content + pad_left + pad_right
    return width


@contextmanager
def _at_least(width: int):
    before, console.at_least = console.at_least, width
    try:
        yield
    finally:
        console.at_least = before


def show(table: Table) -> None:
    """Print a table without breaking a number: where its numeric columns with whole headers do not
    fit, their headers wrap (each column then as wide as its widest number); where even that does
    not fit, the table is printed as wide as it needs, wider than the console, not cut."""
    width = console.width
    if _needed_width(table, wrap_headers=False) > width:
        for column in table.columns:
            if column.no_wrap:
                column.max_width = max([_cell_width(column.header, words=True),
                                        *(_cell_width(c) for c in column.cells)])
        width = max(width, _needed_width(table, wrap_headers=True))
    with _at_least(width):
        console.print(table)


def fail(message: str) -> None:
    """The one line of a refused input or state (the project's own errors), exit status 2."""
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code=2)


def warn(text: str) -> None:
    err.print(f"[yellow]warning:[/] {escape(text)}", highlight=False)


def note(text: str) -> None:
    err.print(text, highlight=False)


def tidy(value):
    """``value`` with every float to 12 significant digits (60.00000000000001 -> 60.0): what a JSON
    reader compares is the number, not the last bits of the sum that made it."""
    if isinstance(value, float):
        return float(f"{value:.12g}")
    if isinstance(value, dict):
        return {k: tidy(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [tidy(v) for v in value]
    return value


def print_json(value) -> None:
    """The one JSON object of ``--json`` on stdout."""
    print(json.dumps(tidy(value)))


def json_out(summary: dict, rerun: str | None, plot: str | None, as_json: bool) -> bool:
    """Add the written outputs to ``summary``; with ``--json`` print it as the one stdout object."""
    if rerun is not None:
        summary["rerun"] = rerun
    if plot is not None:
        summary["plot"] = plot
    if as_json:
        print_json(summary)
    return as_json


def simulation(summary: dict, result, outcome, e_lat_max_m: float) -> None:
    table = _pairs(f"simulate {escape(summary['scenario'])}")
    table.add_row("theta", ", ".join(f"{t:g}" for t in result.theta))
    w = theta_to_weights(result.theta)
    table.add_row("weights", ", ".join(f"{k}={v:.3g}" for k, v in w.as_dict().items()))
    table.add_row("feasible", "[green]yes[/]" if result.feasible else f"[red]no[/] ({result.reason}: {result.detail})")
    if result.feasible:
        for name, unit, val in zip(("J1 speed RMS", "J2 lateral RMS", "J3 accel RMS"), ("m/s", "m", "m/s²"),
                                   result.objectives):
            table.add_row(name, f"{val:.4f} {unit}")
        table.add_row("margin", f"{result.margin:.2f} (1 − max |e_lat| / {e_lat_max_m:g} m)")
    table.add_row("steps", f"{result.steps} ({outcome.duration_s:.1f} s driven)")
    table.add_row("wall time", f"{result.wall_time_s:.2f} s")
    table.add_row("MPC solve", f"median {result.solve_time_ms_median:.2f} ms, p99 {result.solve_time_ms_p99:.2f} ms "
                  f"({summary['solver']}; QP data {summary['codegen']})")
    for key in ("rerun", "plot"):
        if key in summary:
            table.add_row(key, escape(summary[key]))
    show(table)


def calibration(summary, outputs: dict) -> None:
    table = _pairs(escape(f"calibrate {summary.scenario} with {summary.optimizer}"))
    for key in ("evaluations", "crashes", "pareto_points", "iterations"):
        table.add_row(key, str(getattr(summary, key)))
    table.add_row("hypervolume", f"{summary.hypervolume:.4f}")
    table.add_row("steps used", f"{summary.steps_used:.4g} (overhead {summary.overhead_share:.1%})")
    if summary.fallbacks:
        table.add_row("fallbacks", f"{summary.fallbacks} iterations (numerical failures; see the archive)")
    if summary.reevaluation_episodes:
        table.add_row("re-evaluated", f"{summary.reevaluated_rows} rows on {summary.reevaluation_episodes} episodes "
                                      f"each, {summary.reevaluation_crashes} crashed there (left out)")
    table.add_row("table", escape(summary.table))
    table.add_row("archive", escape(summary.archive))
    for key, value in outputs.items():
        table.add_row(key, escape(value))
    show(table)


def refinement(d: dict) -> None:
    """A refinement: each situation's row, the caution and the training scores."""
    def score(x):
        return "crashed" if x is None else f"{x:.4f}"

    held = "" if d.get("fixed_row") is None else \
        f", the best single row held throughout, {d['fixed_row']}: {score(d['fixed_score'])}"
    console.print(escape(f"refined schedule of {d['scenario']}: training score {score(d['score'])} (the live "
                         f"selection's first choices: {score(d['start_score'])}{held}; lower is better), "
                         f"{d['runs']} runs on {len(d['episodes']) or 1} episode(s)"), highlight=False)
    table = Table()
    _columns(table, ("situation", "row", "start row"), left=("situation",))
    for name, row in d["rows"].items():
        table.add_row(escape(name), str(row), str(d["start_rows"].get(name, "–")))
    show(table)
    cautions = ", ".join(f"{c}: {score(v)}" for c, v in d["caution_scores"].items())
    console.print(escape(f"caution {d['caution']:g} for live selection (live training score by caution: {cautions})"),
                  highlight=False)
    console.print(escape(f"table: {d['table']}"), highlight=False)


def mission(summary: dict, title: str) -> None:
    score = f"{summary['score']:.4f}" if summary["score"] is not None else "inf (a leg crashed)"
    sup = summary.get("supervisor", {}).get("interventions", 0)
    base = summary.get("baseline")
    against = ""
    if base is not None:
        gain = summary.get("gain_over_baseline")
        against = (f"; the default θ held: {_score(base['score'])}"
                   + (f", {gain:.1%} better" if gain is not None and gain >= 0 else
                      f", {-gain:.1%} worse" if gain is not None else ""))
    console.print(escape(f"{title}: score {score}{against} (0 = every situation's ideal, 1 = its nadir; lower is "
                         f"better), {summary['switches']} switches, "
                         + (f"{sup} supervisor interventions, " if sup else "")
                         + f"{summary['duration_s']:.1f} s driven in {summary['wall_time_s']:.1f} s"), highlight=False)
    table = _numbers_table()
    objectives = [f"{n} [{unit(u)}]" for n, u in zip(OBJECTIVE_NAMES, OBJECTIVE_UNITS, strict=True)]
    _columns(table, ("leg", "situation", "time", *objectives, "score", "switches"), left=("leg", "situation"))
    for g in summary["legs"]:
        obj = g["objectives"] or {}
        leg = f"{g['name']}" + (f" s{g['seed']}" if g["seed"] is not None else "") + \
            ("" if g["mode"] == "scheduled" else f" ({g['mode']})")
        ending = "[green]all, ok[/]" if g["reason"] == "ok" else f"[red]all, {escape(g['reason'])}[/]"
        table.add_row(escape(leg), ending, f"{g['duration_s']:.1f} s", *(f"{obj[n]:.3f}" if n in obj else "–"
                      for n in OBJECTIVE_NAMES), f"{g['score']:.4f}" if g["score"] is not None else "inf",
                      str(g["switches"]), end_section=False)
        for name, sit in g["situations"].items():
            o = sit["objectives"] or {}
            table.add_row("", escape(name), f"{sit['time_share']:.0%}", *(f"{o[n]:.3f}" if n in o else "–"
                          for n in OBJECTIVE_NAMES), f"{sit['score']:.4f}" if sit["score"] is not None else "–",
                          str(sit["switches_into"]), end_section=name == list(g["situations"])[-1])
    show(table)
    for g in summary["legs"]:
        if g["reason"] != "ok":
            console.print(f"[red]{escape(g['name'])}: {escape(g['reason'])}[/]: {escape(g['detail'])}", highlight=False)
    if summary.get("rerun") is not None:
        rerun = summary["rerun"]
        console.print(f"recording: {escape(rerun)} (adaptive-mpc review {escape(shlex.quote(rerun))})", highlight=False)
    if summary.get("plot") is not None:
        console.print(f"figure: {escape(summary['plot'])}", highlight=False)


def review(file: str, summary: dict) -> None:
    """A recording's summary; without the viewer opened, how to look at it and, where it cannot
    open here, what is missing (``viz.review.viewer_missing``)."""
    from adaptive_mpc.viz.review import display_available, viewer_missing, viewer_version

    table = _pairs(escape(f"review {file}: {summary['kind']} {summary['name']!r}"))
    result = summary.get("result") or {}
    units = dict(zip(OBJECTIVE_NAMES, OBJECTIVE_UNITS, strict=True))

    def values(obj: dict, digits: int) -> str:
        return ", ".join(f"{n} {obj[n]:.{digits}f} {unit(units[n])}" for n in OBJECTIVE_NAMES if n in obj)

    if "score" in result:  # a mission
        base = result.get("baseline")
        line = _score(result["score"])
        if base is not None:
            line += f" (the default θ held: {_score(base.get('score'))})"
        table.add_row("score", line + " — 0 = every situation's ideal, 1 = its nadir; lower is better")
        for g in result.get("legs", []):
            obj = g.get("objectives") or {}
            table.add_row(f"  leg {escape(g['name'])}", escape(f"{g['reason']}, score {_score(g.get('score'))}"
                                                                + (f", {values(obj, 3)}" if obj else "")))
    elif "objectives" in result:  # a run
        obj = result.get("objectives")
        if isinstance(obj, list):
            obj = dict(zip(OBJECTIVE_NAMES, obj, strict=False))
        table.add_row("objectives", f"none ({escape(str(result.get('reason')))})" if not obj else
                      escape(values(obj, 4)))
    if "objectives" in result or "score" in result:
        table.caption = escape(objective_legend())
    for timeline, (lo, hi) in summary["time_ranges"].items():
        t_unit = " s" if timeline == "sim_time" else ""
        table.add_row(f"timeline {timeline}", f"{lo:g} to {hi:g}{t_unit}")
    table.add_row("events", f"{summary['events']} ({summary['warnings']} warnings)")
    if summary["kind"] in ("run", "mission"):
        table.add_row("crash", f"[red]{escape(summary['crash'])}[/]" if summary["crashed"] else "[green]none[/]")
    if summary["kind"] == "mission":
        sw = summary["switches"]
        table.add_row("switches", f"{sw['total']} in all")
        for leg, counts in sw["per_situation"].items():
            into = ", ".join(f"{n} into {name}" for name, n in counts.items()) or "none"
            table.add_row(f"  leg {escape(leg)}", escape(f"{sw['per_leg'][leg]}: {into}"))
        sup = summary.get("supervisor", {"interventions": 0})
        why = ", ".join(f"{n} {reason}" for reason, n in sup.get("reasons", {}).items())
        table.add_row("supervisor", f"{sup['interventions']} interventions" + (f": {escape(why)}" if why else ""))
    if summary["kind"] == "calibration":
        table.add_row("evaluations", f"{summary['evaluations']} ({summary['crashed_evaluations']} crashed)")
    groups: dict[str, int] = {}
    for e in summary["entities"]:
        top = e.strip("/").split("/")[0]
        groups[top] = groups.get(top, 0) + 1
    table.add_row("streams", escape(f"{len(summary['entities'])} in {len(groups)} groups: "
                                    + ", ".join(f"{g} ({n})" for g, n in sorted(groups.items()))
                                    + " (--json lists each with its rows)"))
    show(table)
    if summary.get("viewer") == "opened":
        return
    command = f"rerun {shlex.quote(file)}"
    missing = viewer_missing()
    if missing is None:
        text = f"to look at it: {command}"
    elif not display_available():
        text = (f"to look at it: {command} on a machine with a display and rerun-sdk {viewer_version()} (the "
                f"version that wrote it); this one has {missing}")
    else:
        text = f"to look at it: {command}, but not here: {missing}; reinstall rerun-sdk"
    console.print(escape(text), highlight=False)


def _score(x) -> str:
    return "inf (a leg crashed)" if x is None else f"{x:.4f}"


def _caption(t) -> str:
    """The legend under a table's rows: what θ1..θ5 set and what J1..J3 measure."""
    return escape(f"{theta_legend()}\n{objective_legend(t.objective_names, t.objective_units)}")


def pareto_table(t, situation: str | None) -> None:
    """A table's rows with their numbers (the ones ``--fixed-row`` and ``run --json`` name): the
    whole run's objectives, or a situation's and its time share; under them what θ1..θ5 are."""
    what = f"situation {situation!r}" if situation else "whole run"
    table = _numbers_table(title=escape(f"{t.scenario_id}: {len(t.rows)} rows from {t.evaluations} evaluations "
                                        f"({t.crashes} crashed), {t.optimizer} seed {t.seed}, HV "
                                        f"{t.hypervolume:.4f}; objectives over the {what}"),
                           caption=_caption(t))
    _columns(table, ("row", THETA_HEADER,
                     *(f"{n} [{unit(u)}]" for n, u in zip(t.objective_names, t.objective_units, strict=True)),
                     *(["time share"] if situation else []), *(["fronts"] if t.situations else [])), left=("fronts",))
    for i, row in enumerate(t.rows):
        if situation:
            sit = row.situations[situation]
            values = [f"{sit.objectives[n]:.4f}" if sit.objectives else "–" for n in t.objective_names]
            values.append(f"{sit.time_share:.1%}")
        else:
            values = [f"{row.objectives[n]:.4f}" for n in t.objective_names]
        table.add_row(str(i), _theta_cell(row.theta), *values, *([escape(" ".join(row.fronts))] if t.situations else []))
    show(table)


def situation_view(t, view: dict) -> None:
    """A situation's front as the scheduler sees it (``schedule.explain``): candidates by score,
    the rows left out and why, the row in force marked."""
    name = view["situation"]
    pref = view["preference"]
    console.print(escape(f"{t.scenario_id}, situation {name!r}: {len(view['rows'])} rows on its front"),
                  highlight=False)
    if pref is not None:
        weights = ", ".join(f"{n} {w:g}" for n, w in zip(t.objective_names, pref["importance"], strict=True))
        bits = [f"importance {weights}"]
        if pref["reservation"]:
            units = dict(zip(t.objective_names, t.objective_units, strict=True))
            bits.append("reservation " + ", ".join(f"{n} <= {v:g} {unit(units[n])}"
                                                   for n, v in pref["reservation"].items()))
        if pref.get("min_margin") is not None:
            bits.append(f"min_margin {pref['min_margin']:g}")
        if pref.get("aspiration") is not None:
            bits.append(f"aspiration {pref['aspiration']}")
        bits.append(f"caution {view['caution']:g}")
        console.print(escape("preference: " + "; ".join(bits)), highlight=False)
    table = _numbers_table(caption=_caption(t))
    _columns(table, ("row", THETA_HEADER,
                     *(f"{n} [{unit(u)}]" for n, u in zip(t.objective_names, t.objective_units, strict=True)),
                     "time share", "margin", "score", "note"), left=("note",))
    for r in view["rows"]:
        o = r["objectives"] or {}
        note = "◀ in force" if r["chosen"] else ""
        if r["excluded"]:
            note = (note + "; " if note else "") + f"left out: {r['excluded']}"
        elif r["tied"] and not r["chosen"]:
            note = "near tie"
        table.add_row(str(r["row"]), _theta_cell(r["theta"]),
                      *(f"{o[n]:.4f}" if n in o else "–" for n in t.objective_names), f"{r['time_share']:.1%}",
                      "–" if r["margin"] is None else f"{r['margin']:.2f}",
                      "–" if r["score"] is None else f"{r['score']:.4f}", escape(unit(note)),
                      style="bold" if r["chosen"] else None)
    show(table)
    c = view["choice"]
    console.print(escape(unit(f"in force: row {c['row']} — {c['reason']}")), highlight=False)
    console.print(escape("score: 0 = the front's ideal, 1 = its nadir (lower is better); margin: the worst of "
                         "1 - max |e_lat| / the crash limit under the standard perturbations (0: crashed under one)"),
                  highlight=False, style="dim")


def catalogue(found: dict) -> None:
    """``scenario list``: the scenarios, whether the tables fit them, the missions."""
    table = Table(title=escape(f"scenarios (tables from {found['tables']})"))
    _columns(table, ("name", "kind", "description", "table"), left=("name", "kind", "description", "table"))
    for s in found["scenarios"]:
        if "error" in s:
            table.add_row(escape(s["name"]), "–", f"[red]{escape(s['error'])}[/]", "–")
            continue
        if s["table"] is None:
            state = "none (calibrate it)" if s["driving"] else "–"
        elif s["table_fresh"]:
            state = "[green]fits[/]"
        elif s.get("table_scenario") == s["id"]:
            state = "[yellow]stale[/] (the file changed: calibrate again, or --allow-stale)"
        else:
            state = escape(f"made for {s.get('table_scenario')} (schedule by situation with --allow-stale)")
        table.add_row(escape(s["name"]), s["kind"], escape(s["description"]), state)
    show(table)
    missions = Table(title="missions")
    _columns(missions, ("name", "legs", "description"), left=("name", "legs", "description"))
    for m in found["missions"]:
        if "error" in m:
            missions.add_row(escape(m["name"]), "–", f"[red]{escape(m['error'])}[/]")
        else:
            missions.add_row(escape(m["name"]), escape(" → ".join(m["legs"])), escape(m["description"] or ""))
    show(missions)
    console.print("copy one to make your own: adaptive-mpc scenario copy urban my_town.toml", highlight=False)
