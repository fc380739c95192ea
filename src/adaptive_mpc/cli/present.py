"""What the commands print: results on stdout (a rich table, or one JSON object with ``--json``),
warnings and errors on stderr."""

from __future__ import annotations

import json
import shlex
import sys

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES, OBJECTIVE_UNITS

#: off a terminal (a pipe, a log file) tables are not cut to 80 columns: 200, and cells fold, never cut
console = Console(width=None if sys.stdout.isatty() else 200)
err = Console(stderr=True, soft_wrap=True)  # messages hold paths and commands: never broken


def unit(text: str) -> str:
    """A unit as printed: ``m/s^2`` (the files' spelling) as ``m/s²``."""
    return text.replace("^2", "²")


def _columns(table: Table, names, left=()) -> None:
    """Columns whose headers are text, not markup (``J1 [m/s]``), folded rather than cut."""
    for name in names:
        table.add_column(escape(name), justify="left" if name in left else "right", overflow="fold")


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
    table = Table(title=f"simulate {summary['scenario']}", show_header=False)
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
            table.add_row(key, summary[key])
    console.print(table)


def calibration(summary, outputs: dict) -> None:
    table = Table(title=f"calibrate {summary.scenario} with {summary.optimizer}", show_header=False)
    for key in ("evaluations", "crashes", "pareto_points", "iterations"):
        table.add_row(key, str(getattr(summary, key)))
    table.add_row("hypervolume", f"{summary.hypervolume:.4f}")
    table.add_row("steps used", f"{summary.steps_used:.4g} (overhead {summary.overhead_share:.1%})")
    if summary.fallbacks:
        table.add_row("fallbacks", f"{summary.fallbacks} iterations (numerical failures; see the archive)")
    if summary.reevaluation_episodes:
        table.add_row("re-evaluated", f"{summary.reevaluated_rows} rows on {summary.reevaluation_episodes} episodes "
                                      f"each, {summary.reevaluation_crashes} crashed there (left out)")
    table.add_row("table", summary.table)
    table.add_row("archive", summary.archive)
    for key, value in outputs.items():
        table.add_row(key, value)
    console.print(table)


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
    for col in ("situation", "row", "start row"):
        table.add_column(col, justify="left" if col == "situation" else "right")
    for name, row in d["rows"].items():
        table.add_row(escape(name), str(row), str(d["start_rows"].get(name, "–")))
    console.print(table)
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
    table = Table()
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
    console.print(table)
    for g in summary["legs"]:
        if g["reason"] != "ok":
            console.print(f"[red]{escape(g['name'])}: {escape(g['reason'])}[/]: {escape(g['detail'])}", highlight=False)
    if summary.get("rerun") is not None:
        rerun = summary["rerun"]
        console.print(f"recording: {escape(rerun)} (adaptive-mpc review {escape(shlex.quote(rerun))})", highlight=False)
    if summary.get("plot") is not None:
        console.print(f"figure: {escape(summary['plot'])}", highlight=False)


def review(file: str, summary: dict) -> None:
    table = Table(title=escape(f"review {file}: {summary['kind']} {summary['name']!r}"), show_header=False)
    result = summary.get("result") or {}
    if "score" in result:  # a mission
        base = result.get("baseline")
        line = _score(result["score"])
        if base is not None:
            line += f" (the default θ held: {_score(base.get('score'))})"
        table.add_row("score", line + " — 0 = every situation's ideal, 1 = its nadir; lower is better")
        for g in result.get("legs", []):
            obj = g.get("objectives") or {}
            table.add_row(f"  leg {escape(g['name'])}", escape(f"{g['reason']}, score {_score(g.get('score'))}, "
                          + ", ".join(f"{n} {obj[n]:.3f}" for n in OBJECTIVE_NAMES if n in obj)))
    elif "objectives" in result:  # a run
        obj = result.get("objectives")
        if isinstance(obj, list):
            obj = dict(zip(OBJECTIVE_NAMES, obj, strict=False))
        table.add_row("objectives", f"none ({escape(str(result.get('reason')))})" if not obj else ", ".join(
            f"{n} {obj[n]:.4f} {unit(u)}" for n, u in zip(OBJECTIVE_NAMES, OBJECTIVE_UNITS, strict=True) if n in obj))
    for timeline, (lo, hi) in summary["time_ranges"].items():
        t_unit = " s" if timeline == "sim_time" else ""
        table.add_row(f"timeline {timeline}", f"{lo:g} … {hi:g}{t_unit}")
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
    console.print(table)
    if summary.get("viewer") != "opened":
        console.print(escape(f"to look at it: rerun {shlex.quote(file)} (the viewer: pip install rerun-sdk; on a "
                             "machine without a display, copy the file to one with)"), highlight=False)


def _score(x) -> str:
    return "inf (a leg crashed)" if x is None else f"{x:.4f}"


def pareto_table(t, situation: str | None) -> None:
    """A table's rows with their numbers (the ones ``--fixed-row`` and ``run --json`` name): the
    whole run's objectives, or a situation's and its time share."""
    what = f"situation {situation!r}" if situation else "whole run"
    table = Table(title=escape(f"{t.scenario_id}: {len(t.rows)} rows from {t.evaluations} evaluations "
                               f"({t.crashes} crashed), {t.optimizer} seed {t.seed}, HV {t.hypervolume:.4f}; "
                               f"objectives over the {what}"))
    _columns(table, ("row", "θ1", "θ2", "θ3", "θ4", "θ5",
                     *(f"{n} [{unit(u)}]" for n, u in zip(t.objective_names, t.objective_units, strict=True)),
                     *(["time share"] if situation else []), *(["fronts"] if t.situations else [])), left=("fronts",))
    for i, row in enumerate(t.rows):
        if situation:
            sit = row.situations[situation]
            values = [f"{sit.objectives[n]:.4f}" if sit.objectives else "–" for n in t.objective_names]
            values.append(f"{sit.time_share:.1%}")
        else:
            values = [f"{row.objectives[n]:.4f}" for n in t.objective_names]
        table.add_row(str(i), *(f"{v:.2f}" for v in row.theta), *values,
                      *([escape(", ".join(row.fronts))] if t.situations else []))
    console.print(table)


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
    table = Table()
    _columns(table, ("row", "θ1", "θ2", "θ3", "θ4", "θ5",
                     *(f"{n} [{unit(u)}]" for n, u in zip(t.objective_names, t.objective_units, strict=True)),
                     "time share", "margin", "score", "note"), left=("note",))
    for r in view["rows"]:
        o = r["objectives"] or {}
        note = "◀ in force" if r["chosen"] else ""
        if r["excluded"]:
            note = (note + "; " if note else "") + f"left out: {r['excluded']}"
        elif r["tied"] and not r["chosen"]:
            note = "near tie"
        table.add_row(str(r["row"]), *(f"{v:.2f}" for v in r["theta"]),
                      *(f"{o[n]:.4f}" if n in o else "–" for n in t.objective_names), f"{r['time_share']:.1%}",
                      "–" if r["margin"] is None else f"{r['margin']:.2f}",
                      "–" if r["score"] is None else f"{r['score']:.4f}", escape(unit(note)),
                      style="bold" if r["chosen"] else None)
    console.print(table)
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
    console.print(table)
    missions = Table(title="missions")
    _columns(missions, ("name", "legs", "description"), left=("name", "legs", "description"))
    for m in found["missions"]:
        if "error" in m:
            missions.add_row(escape(m["name"]), "–", f"[red]{escape(m['error'])}[/]")
        else:
            missions.add_row(escape(m["name"]), escape(" → ".join(m["legs"])), escape(m["description"] or ""))
    console.print(missions)
    console.print("copy one to make your own: adaptive-mpc scenario copy urban my_town.toml", highlight=False)
