"""Command-line interface: parses, calls the library, prints (results on stdout, progress on stderr).

The project's own errors (``AdaptiveMPCError``) become one line on stderr and exit status 2; bad
flag values are refused by the parser with the flag named (also status 2). Anything else is a bug
and keeps its traceback.
"""

from __future__ import annotations

import json
import math
import shlex
import signal
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from adaptive_mpc.control.mpfc import SOLVERS
from adaptive_mpc.control.weights import parse_theta, theta_to_weights, validate_theta
from adaptive_mpc.errors import AdaptiveMPCError, ConfigError
from adaptive_mpc.output_files import check_output_file
from adaptive_mpc.scenario import MAX_SEED, load_scenario
from adaptive_mpc.schedule.scheduler import NEAR_TIE
from adaptive_mpc.sim.objectives import N_OBJECTIVES, finite_or_none
from adaptive_mpc.sim.registry import has_world, scenario_seed
from adaptive_mpc.tuning.optimizers import DEFAULT as DEFAULT_OPTIMIZER
from adaptive_mpc.tuning.optimizers import OPTIMIZERS, PEERS

OPTIMIZER_HELP = (", ".join(f"{name} (the default: measured best on the urban loop at 100 and 300 evaluations)"
                             if name == DEFAULT_OPTIMIZER else name for name in OPTIMIZERS if name not in PEERS)
                  + f", or the peers {' and '.join(PEERS)} (extra 'peers')")

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)
console = Console()
err = Console(stderr=True, soft_wrap=True)  # messages hold paths and commands: never broken


@app.callback()
def _main() -> None:
    """Tune and schedule the cost weights of a path-following MPC for automated vehicles."""


def _fail(message: str) -> None:
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code=2)


RerunOption = Annotated[str | None, typer.Option("--rerun", help="write a rerun recording to this .rrd file")]
RerunSpawnOption = Annotated[bool, typer.Option("--rerun-spawn", help="stream a rerun recording to a new viewer "
                                                                      "(needs a display)")]
PlotOption = Annotated[str | None, typer.Option("--plot", help="write a figure to this .png file")]


def _check_outputs(rerun: str | None, rerun_spawn: bool, plot: str | None) -> None:
    """Refuse bad output options before any work is done."""
    from adaptive_mpc.viz.review import display_available

    if rerun is not None and rerun_spawn:
        raise ConfigError("give either --rerun PATH.rrd or --rerun-spawn, not both")
    if rerun is not None:
        check_output_file(rerun, "--rerun", ".rrd")
    if rerun_spawn and not display_available():
        raise ConfigError("--rerun-spawn needs a display; write a file with --rerun PATH.rrd and open it elsewhere")
    if plot is not None:
        check_output_file(plot, "--plot", ".png")


def _time_model(text: str) -> str | float:
    """--time-model measured|paper|S -> the CalibrationConfig value."""
    if text in ("measured", "paper"):
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"--time-model must be measured, paper or a number of seconds > 0, got {text!r}")
    return value


TimeModelOption = Annotated[str, typer.Option(help="what an evaluation costs for the batch size and the overhead "
                                                   "in steps: measured (wall time), paper (20 s per 8.4e3 steps) "
                                                   "or S seconds")]
BATCH_RULE_HELP = ("adaptive variants' batch size: robust (against a full evaluation's time, at most doubling, "
                   "at most a quarter of the data) or paper (the paper's rule as written)")


def _json_out(summary: dict, rerun: str | None, plot: str | None, as_json: bool) -> bool:
    """Add the written outputs to ``summary``; with ``--json`` print it as the one stdout object."""
    if rerun is not None:
        summary["rerun"] = rerun
    if plot is not None:
        summary["plot"] = plot
    if as_json:
        print(json.dumps(summary))
    return as_json


def _share(value: float) -> float:
    if not (math.isfinite(value) and 0.0 < value <= 1.0):
        raise typer.BadParameter(f"must lie in (0, 1], got {value:g}")
    return value


@app.command()
def simulate(
    scenario: Annotated[str, typer.Option(help="scenario name (scenarios/NAME.toml) or path to a .toml file")] = "urban",
    theta: Annotated[str | None, typer.Option(help="five exponents t1,...,t5 in [-3, 4]; default: the scenario's")] = None,
    solver: Annotated[str | None, typer.Option(help=f"MPC solver: {', '.join(SOLVERS)}; default: the scenario's")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    seed: Annotated[int | None, typer.Option(help="highway/parking: episode seed (default: the scenario's)",
                                             min=0, max=MAX_SEED)] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar on stderr")] = True,
    rerun: RerunOption = None,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
) -> None:
    """Drive one closed-loop run with the weights of theta and report objectives and crash flag."""
    from adaptive_mpc.sim.simulation import make_simulation

    try:
        sc, _ = load_scenario(scenario)
        if not has_world(sc):
            raise ConfigError(f"scenario {sc.id!r} is a synthetic test problem: it has no closed loop to simulate")
        th = parse_theta(theta, "--theta") if theta is not None else validate_theta(sc.controller.default_theta)
        if solver is not None and solver not in SOLVERS:
            raise ConfigError(f"--solver {solver!r} is not one of {', '.join(SOLVERS)}")
        episodic = scenario_seed(sc) is not None
        if seed is not None and not episodic:
            raise ConfigError(f"--seed applies to the scenarios with episodes; the {sc.kind} loop has no randomness")
        _check_outputs(rerun, rerun_spawn, plot)
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    sim = make_simulation(sc, solver=solver)
    if seed is not None:
        sim.seed = seed
    title = f"{sc.id}" + (f" seed {sim.seed}" if episodic else "") + f", {sim.mpfc.config.solver}"
    recorder = None
    if rerun is not None or rerun_spawn:
        from adaptive_mpc.viz.recording import RunRecorder

        recorder = RunRecorder(sim)
    total_s = sim.duration_s
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                  TimeElapsedColumn(), console=err, transient=True, disable=not progress) as bar:
        task = bar.add_task(f"{sc.id} run", total=total_s, sim_t=0.0)

        def show_progress(ctx) -> None:
            if ctx.k % 10 == 0:
                bar.update(task, completed=min(ctx.t_s, total_s), sim_t=ctx.t_s)

        try:
            outcome = sim.run(th, hooks=[show_progress] + ([recorder] if recorder is not None else []))
        except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
            _fail(str(exc))
    res = sim.result(th, [(sim.seed, outcome)], time.perf_counter() - t0)
    if recorder is not None:
        from adaptive_mpc.viz.recording import log_run, open_recording, run_blueprint

        rec = open_recording(f"simulate {title}", rerun, rerun_spawn, run_blueprint())
        log_run(rec, recorder, outcome, th, title)
        rec.disconnect()
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_run

        plot_run(plot, outcome, sim.world, f"simulate {title}, θ = ({', '.join(f'{v:g}' for v in th)})")
    summary = {
        "scenario": sc.id,
        "theta": list(res.theta),
        "feasible": res.feasible,
        "reason": res.reason,
        "objectives": res.to_dict()["objectives"],
        "steps": res.steps,
        "wall_time_s": res.wall_time_s,
        "solve_time_ms": {"median": finite_or_none(res.solve_time_ms_median), "p99": finite_or_none(res.solve_time_ms_p99)},
        "solver": sim.mpfc.config.solver,
        "codegen": sim.mpfc.codegen_status,
        "detail": res.detail,
        "margin": res.to_dict()["margin"],
        "situations": res.to_dict()["situations"],
    }
    if episodic:
        summary["seed"] = sim.seed
        summary["sim_time_s"] = outcome.duration_s
    if _json_out(summary, rerun, plot, as_json):
        return
    table = Table(title=f"simulate {sc.id}", show_header=False)
    table.add_row("theta", ", ".join(f"{t:g}" for t in res.theta))
    w = theta_to_weights(th)
    table.add_row("weights", ", ".join(f"{k}={v:.3g}" for k, v in w.as_dict().items()))
    table.add_row("feasible", "[green]yes[/]" if res.feasible else f"[red]no[/] ({res.reason}: {res.detail})")
    if res.feasible:
        for name, unit, val in zip(("J1 speed RMS", "J2 lateral RMS", "J3 accel RMS"), ("m/s", "m", "m/s²"),
                                   res.objectives):
            table.add_row(name, f"{val:.4f} {unit}")
        table.add_row("margin", f"{res.margin:.2f} (1 − max |e_lat| / {sc.crash.e_lat_max_m:g} m)")
    table.add_row("steps", f"{res.steps} ({outcome.duration_s:.1f} s driven)")
    table.add_row("wall time", f"{res.wall_time_s:.2f} s")
    table.add_row("MPC solve", f"median {res.solve_time_ms_median:.2f} ms, p99 {res.solve_time_ms_p99:.2f} ms "
                  f"({sim.mpfc.config.solver}; QP data {sim.mpfc.codegen_status})")
    for key in ("rerun", "plot"):
        if key in summary:
            table.add_row(key, summary[key])
    console.print(table)


@app.command()
def calibrate(
    scenario: Annotated[str, typer.Option(help="scenario name or path to a .toml file")] = "urban",
    optimizer: Annotated[str, typer.Option(help=OPTIMIZER_HELP)] = DEFAULT_OPTIMIZER,
    seed: Annotated[int, typer.Option(help="random seed of the optimizer", min=0, max=MAX_SEED)] = 0,
    budget_evals: Annotated[int | None, typer.Option(help="stop after this many evaluations (default: 200 "
                                                          "when no --budget-steps is given)", min=1)] = None,
    budget_steps: Annotated[int | None, typer.Option(help="stop after this many simulation steps, overhead "
                                                          "included (the paper's measure)", min=1)] = None,
    out: Annotated[str | None, typer.Option(help="Pareto table path, .json (default: runs/<scenario>.json)")]
    = None,
    archive: Annotated[str | None, typer.Option(help="SQLite archive (default: beside the table, .sqlite)")] = None,
    resume: Annotated[bool, typer.Option(help="continue the run stored in the archive")] = False,
    backend: Annotated[str, typer.Option(help="process (one worker per core), serial or ray")] = "process",
    workers: Annotated[int | None, typer.Option(help="number of workers (default: one per core)", min=1)] = None,
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray)")] = None,
    levels: Annotated[int, typer.Option(help="Grid: levels per dimension", min=2, max=12)] = 6,
    batch_size: Annotated[int | None, typer.Option(help="Rand/Grid: points per iteration (default: 4 per worker)",
                                                   min=1)] = None,
    overhead_share: Annotated[float, typer.Option(help="adaptive batch size: the desired ratio p_o,des of "
                                                       "optimizer overhead to simulation time per iteration, in (0, 1]",
                                                  callback=_share)] = 0.2,
    time_model: TimeModelOption = "measured",
    batch_rule: Annotated[str, typer.Option(help=BATCH_RULE_HELP)] = "robust",
    start_from_default: Annotated[bool, typer.Option(help="MOBO variants and peers: open the initial design with "
                                                         "the scenario's default theta")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON summary object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
    rerun: RerunOption = None,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
) -> None:
    """Calibrate a scenario: multi-objective optimization of theta into a Pareto lookup table.

    Ctrl-C or SIGTERM stops after the evaluations in flight, writes the table of what is done and
    exits 130 or 143; a second signal abandons the evaluations in flight (they stay pending).
    Continue with the same command and --resume.
    """
    from adaptive_mpc.tuning.archive import ArchiveExistsError
    from adaptive_mpc.tuning.calibrate import Calibration, CalibrationConfig
    from adaptive_mpc.tuning.executors import BACKENDS

    if budget_evals is None and budget_steps is None:
        budget_evals = 200
    signals: list[int] = []
    try:
        if optimizer not in OPTIMIZERS:
            raise ConfigError(f"--optimizer {optimizer!r} is not one of {', '.join(OPTIMIZERS)}")
        if backend not in BACKENDS:
            raise ConfigError(f"--backend {backend!r} is not one of {', '.join(BACKENDS)}")
        if budget_evals is not None and budget_steps is not None:
            raise ConfigError("give either --budget-evals or --budget-steps, not both")
        if address is not None and backend != "ray":
            raise ConfigError("--address is the address of a Ray cluster: it needs --backend ray")
        _check_outputs(rerun, rerun_spawn, plot)
        cfg = CalibrationConfig(scenario=scenario, optimizer=optimizer, seed=seed, budget_evals=budget_evals,
                                budget_steps=budget_steps, out=out, archive=archive, resume=resume, backend=backend,
                                workers=workers, address=address, levels=levels, batch_size=batch_size,
                                overhead_share=overhead_share, start_from_default=start_from_default,
                                time_model=_time_model(time_model), batch_rule=batch_rule)
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                      console=err, transient=False, disable=not progress) as bar:
            task = bar.add_task(f"calibrate {optimizer}", total=budget_evals or budget_steps, status="")

            def on_progress(p: dict) -> None:
                for note in p.get("notes", ()):
                    err.print(f"[yellow]warning:[/] iteration {p['iteration']}: {escape(note)}", highlight=False)
                done = p["evaluations"] if p["budget_evals"] else p["steps_used"]
                bar.update(task, completed=done, status=(
                    f"{p['evaluations']} evals, {p['crashes']} crashed, HV {p['hypervolume']:.4f}, "
                    f"batch {p['batch_size']}, overhead {p['overhead_share']:.1%}"))

            run = Calibration(cfg, on_progress)
            rec = None
            if rerun is not None or rerun_spawn:
                from adaptive_mpc.viz.calibration_log import CalibrationRecorder, calibration_blueprint
                from adaptive_mpc.viz.recording import open_recording

                title = f"{run.scenario.id} with {optimizer}, seed {seed}"
                rec = open_recording(f"calibrate {title}", rerun, rerun_spawn, calibration_blueprint())
                run.observers.add(CalibrationRecorder(rec, run.ideal, run.reference, budget_evals, budget_steps, title))
            resume_cmd = _resume_command(run, optimizer, seed, budget_evals, budget_steps, backend, workers, address,
                                         levels, batch_size, overhead_share)
            previous = _stop_on_signals(run, signals)
            try:
                summary = run.run()
            except KeyboardInterrupt:
                err.print(f"stopped by {_signal_name(signals)} before any evaluation finished; nothing was written",
                          highlight=False)
                raise typer.Exit(code=128 + (signals[0] if signals else signal.SIGINT)) from None
            finally:
                for signum, handler in previous.items():
                    signal.signal(signum, handler)
                if rec is not None:
                    rec.disconnect()
    except ArchiveExistsError as exc:
        _fail(f"{exc}; add --resume to continue it, or give another --archive or --out")
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_calibration

        front = np.array([list(row.objectives.values()) for row in run.table().rows]).reshape(-1, N_OBJECTIVES)
        plot_calibration(plot, np.array([r.result.objectives for r in run.rows]).reshape(-1, N_OBJECTIVES),
                         np.array([r.result.feasible for r in run.rows]), np.array([r.iteration for r in run.rows]),
                         front, summary.history, f"calibrate {summary.scenario} with {summary.optimizer}, "
                                                 f"seed {summary.seed}")
    outputs = {key: value for key, value in (("rerun", rerun), ("plot", plot)) if value is not None}
    if as_json:
        d = summary.to_dict()
        d.pop("history")
        print(json.dumps(d | outputs))
    else:
        table = Table(title=f"calibrate {summary.scenario} with {summary.optimizer}", show_header=False)
        for key in ("evaluations", "crashes", "pareto_points", "iterations"):
            table.add_row(key, str(getattr(summary, key)))
        table.add_row("hypervolume", f"{summary.hypervolume:.4f}")
        table.add_row("steps used", f"{summary.steps_used:.4g} (overhead {summary.overhead_share:.1%})")
        if summary.fallbacks:
            table.add_row("fallbacks", f"{summary.fallbacks} iterations (numerical failures; see the archive)")
        table.add_row("table", summary.table)
        table.add_row("archive", summary.archive)
        for key, value in outputs.items():
            table.add_row(key, value)
        console.print(table)
    if summary.stopped:
        err.print(f"stopped by {_signal_name(signals)}: {summary.evaluations} evaluations done, {summary.pending} "
                  f"pending; the table holds what is done. Continue with:\n  {escape(resume_cmd)}", highlight=False)
        raise typer.Exit(code=128 + (signals[0] if signals else signal.SIGINT))


def _stop_on_signals(run, received: list[int]) -> dict:
    """SIGINT/SIGTERM: the first asks the run to stop after the evaluations in flight, the second
    abandons them (KeyboardInterrupt). Returns the handlers to restore."""

    def handler(signum, frame):
        received.append(signum)
        if len(received) > 1:
            err.print(f"\n{signal.Signals(signum).name} again: abandoning the evaluations in flight", highlight=False)
            raise KeyboardInterrupt
        run.request_stop()
        err.print(f"\n{signal.Signals(signum).name}: stopping after the evaluations in flight "
                  "(signal again to abandon them; they stay pending for --resume)", highlight=False)

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def _signal_name(received: list[int]) -> str:
    return signal.Signals(received[0]).name if received else "SIGINT"


def _resume_command(run, optimizer: str, seed: int, budget_evals, budget_steps, backend: str, workers, address,
                    levels: int, batch_size, overhead_share: float) -> str:
    args = ["adaptive-mpc", "calibrate", "--scenario", run.cfg.scenario, "--optimizer", optimizer, "--seed", str(seed),
            *(["--budget-evals", str(budget_evals)] if budget_evals else ["--budget-steps", str(budget_steps)]),
            "--out", str(run.files.table), "--archive", str(run.files.archive), "--backend", backend,
            *(["--workers", str(workers)] if workers else []), *(["--address", address] if address else []),
            *(["--levels", str(levels)] if optimizer == "Grid" else []),
            *(["--batch-size", str(batch_size)] if batch_size else []),
            *(["--overhead-share", f"{overhead_share:g}"] if overhead_share != 0.2 else []),
            *(["--batch-rule", run.cfg.batch_rule] if run.cfg.batch_rule != "robust" else []),
            *(["--start-from-default"] if run.cfg.start_from_default else []),
            *(["--time-model", f"{run.cfg.time_model:g}" if isinstance(run.cfg.time_model, float) else
               run.cfg.time_model] if run.cfg.time_model != "measured" else []), "--resume"]
    return " ".join(shlex.quote(a) for a in args)


def _parse_fixed(rows: list[str], thetas: list[str], leg_names: list[str]) -> dict:
    """--fixed-row LEG=ROW and --fixed-theta [LEG=]t1,...,t5 -> {leg: row index or theta}."""
    fixed: dict = {}
    for text in rows:
        leg, sep, row = text.partition("=")
        if not sep or not row.strip().lstrip("-").isdigit():
            raise ConfigError(f"--fixed-row must be LEG=ROW (a leg of the mission and a row index), got {text!r}")
        fixed[leg.strip()] = int(row)
    for text in thetas:
        leg, sep, values = text.rpartition("=")
        targets = [leg.strip()] if sep else leg_names
        for name in targets:
            if name in fixed:
                raise ConfigError(f"leg {name!r} is given both a fixed row and a fixed theta")
            fixed[name] = parse_theta(values, "--fixed-theta")
    for name in fixed:
        if name not in leg_names:
            raise ConfigError(f"--fixed-row/--fixed-theta: the mission has no leg {name!r}; its legs: "
                              f"{', '.join(leg_names)}")
    return fixed


@app.command()
def run(
    mission: Annotated[str, typer.Option(help="mission name (scenarios/missions/NAME.toml) or path to a .toml "
                                              "file")] = "tour",
    tables: Annotated[str | None, typer.Option(help="directory of the Pareto tables <kind>.json (default: the "
                                                    "shipped calibration/)")] = None,
    policy: Annotated[str | None, typer.Option(help="situation policy (default: scenarios/situations.toml)")] = None,
    ramp_s: Annotated[float, typer.Option(help="seconds over which theta ramps to a new row", min=0.01,
                                          max=60.0)] = 1.0,
    instant: Annotated[bool, typer.Option("--instant", help="switch weights at once instead of ramping")] = False,
    dwell_s: Annotated[float, typer.Option(help="minimum seconds in a situation before the next switch", min=0.0,
                                           max=600.0)] = 2.0,
    tolerance: Annotated[float, typer.Option(help="rows within this of the best achievement count as tied; the "
                                                  "one nearest the weights in force is taken", min=0.0,
                                             max=0.99)] = NEAR_TIE,
    fixed_row: Annotated[list[str] | None, typer.Option("--fixed-row", help="LEG=ROW: hold that row of the leg's "
                                                        "table for the whole leg (repeatable)")] = None,
    fixed_theta: Annotated[list[str] | None, typer.Option("--fixed-theta", help="[LEG=]t1,...,t5: hold theta for "
                                                          "that leg, or for every leg (repeatable)")] = None,
    seed: Annotated[int | None, typer.Option(help="episode seed of every highway-env leg (default: the mission's)",
                                             min=0, max=MAX_SEED)] = None,
    allow_stale: Annotated[bool, typer.Option("--allow-stale", help="schedule legs from tables made for another "
                                              "scenario or scenario version of their kind (warns)")] = False,
    rerun: Annotated[str | None, typer.Option("--rerun", help="write the recording to this .rrd file (default: "
                                              "runs/<mission>.rrd)")] = None,
    no_rerun: Annotated[bool, typer.Option("--no-rerun", help="write no recording")] = False,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress per leg on stderr")] = True,
) -> None:
    """Drive a mission: its legs back to back, the weights scheduled by situation from the tables."""
    import warnings

    from adaptive_mpc.schedule.mission import MissionRunner, load_mission
    from adaptive_mpc.schedule.scheduler import Scheduler

    try:
        m = load_mission(mission)
        if instant and ramp_s != 1.0:
            raise ConfigError("give either --ramp-s or --instant, not both")
        if no_rerun and (rerun is not None or rerun_spawn):
            raise ConfigError("--no-rerun contradicts --rerun/--rerun-spawn")
        if rerun is None and not rerun_spawn and not no_rerun:
            rerun = f"runs/{m.name}.rrd"
        _check_outputs(rerun, rerun_spawn, plot)
        fixed = _parse_fixed(fixed_row or [], fixed_theta or [], [g.name for g in m.legs])
        if allow_stale:
            from dataclasses import replace

            m = replace(m, legs=tuple(replace(g, allow_stale=True) for g in m.legs))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            scheduler = Scheduler.from_files(tables, policy, ramp_s=ramp_s, dwell_s=dwell_s, instant=instant,
                                             tolerance=tolerance)
            runner = MissionRunner(m, scheduler.tables, scheduler.policy)
            runner.check(scheduler, fixed)  # before the progress bars: refusals and warnings first
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    notes = list(dict.fromkeys(str(w.message) for w in caught))
    for text in notes:
        err.print(f"[yellow]warning:[/] {escape(text)}", highlight=False)
    recorders: dict = {}
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                  TimeElapsedColumn(), console=err, transient=False, disable=not progress) as bar:
        tasks = {g.name: bar.add_task(f"{g.name} ({g.scenario.id})", total=runner.simulation(g).duration_s,
                                      sim_t=0.0, start=False) for g in m.legs}

        def hooks(leg, sim):
            task = tasks[leg.name]
            bar.start_task(task)
            out = [lambda ctx: bar.update(task, completed=min(ctx.t_s, sim.duration_s), sim_t=ctx.t_s)
                   if ctx.k % 10 == 0 else None]
            if rerun is not None or rerun_spawn:
                from adaptive_mpc.viz.recording import RunRecorder

                recorders[leg.name] = RunRecorder(sim)
                out.append(recorders[leg.name])
            return out

        def on_done(i, leg):
            if i > 0:
                prev = m.legs[i - 1].name
                bar.update(tasks[prev], completed=bar.tasks[tasks[prev]].total)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                result = runner.run(scheduler, fixed, hooks=hooks, on_leg=on_done, seed=seed)
            except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
                _fail(str(exc))
        last = m.legs[-1].name
        bar.update(tasks[last], completed=bar.tasks[tasks[last]].total)
    for text in dict.fromkeys(str(w.message) for w in caught):
        if text not in notes:
            notes.append(text)
            err.print(f"[yellow]warning:[/] {escape(text)}", highlight=False)
    mode = "instant" if instant else f"ramp {ramp_s:g} s"
    title = f"mission {m.name}" + (f", seed {seed}" if seed is not None else "") + f", {mode}, dwell {dwell_s:g} s"
    if recorders:
        from adaptive_mpc.viz.recording import log_mission, mission_blueprint, open_recording

        rec = open_recording(f"run {title}", rerun, rerun_spawn, mission_blueprint())
        log_mission(rec, result, recorders, {k: scheduler.policy.for_world(k).preferences for k in scheduler.tables})
        rec.disconnect()
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_mission

        plot_mission(plot, result, f"{title}: score {result.score:.4f}")
    summary = result.to_dict()
    summary.update({"mode": "instant" if instant else "ramped", "ramp_s": None if instant else ramp_s,
                    "dwell_s": dwell_s, "tolerance": tolerance})
    summary["warnings"] = notes
    if _json_out(summary, rerun, plot, as_json):
        return
    score = f"{summary['score']:.4f}" if summary["score"] is not None else "inf (a leg crashed)"
    table = Table(title=escape(f"{title}: score {score}"
                               f" (lower is better), {summary['switches']} switches, "
                               f"{summary['duration_s']:.1f} s driven in {summary['wall_time_s']:.1f} s"))
    for col in ("leg", "situation", "time", "J1 [m/s]", "J2 [m]", "J3 [m/s²]", "score", "switches"):
        table.add_column(col, justify="left" if col in ("leg", "situation") else "right")
    for g in summary["legs"]:
        obj = g["objectives"] or {}
        leg = f"{g['name']}" + (f" s{g['seed']}" if g["seed"] is not None else "") + \
            ("" if g["mode"] == "scheduled" else f" ({g['mode']})")
        ending = "[green]all, ok[/]" if g["reason"] == "ok" else f"[red]all, {escape(g['reason'])}[/]"
        table.add_row(escape(leg), ending, f"{g['duration_s']:.1f} s", *(f"{obj[n]:.3f}" if n in obj else "–"
                      for n in ("J1", "J2", "J3")), f"{g['score']:.4f}" if g["score"] is not None else "inf",
                      str(g["switches"]), end_section=False)
        for name, sit in g["situations"].items():
            o = sit["objectives"] or {}
            table.add_row("", escape(name), f"{sit['time_share']:.0%}", *(f"{o[n]:.3f}" if n in o else "–"
                          for n in ("J1", "J2", "J3")), f"{sit['score']:.4f}" if sit["score"] is not None else "–",
                          str(sit["switches_into"]), end_section=name == list(g["situations"])[-1])
    console.print(table)
    for g in summary["legs"]:
        if g["reason"] != "ok":
            console.print(f"[red]{escape(g['name'])}: {escape(g['reason'])}[/]: {escape(g['detail'])}", highlight=False)
    if rerun is not None:
        console.print(f"recording: {escape(rerun)} (adaptive-mpc review {escape(shlex.quote(rerun))})", highlight=False)
    if plot is not None:
        console.print(f"figure: {escape(plot)}", highlight=False)


@app.command()
def benchmark(
    scenario: Annotated[str, typer.Option(help="scenario name or path to a .toml file")] = "urban",
    optimizers: Annotated[str, typer.Option(help="comma-separated optimizer names, or a preset: paper-bo, "
                                                 "paper-all, peers")] = "paper-all",
    seeds: Annotated[int, typer.Option(help="seeds 0..N-1 of every optimizer", min=1, max=1000)] = 10,
    budget_evals: Annotated[int | None, typer.Option(help="evaluations per run", min=1)] = None,
    budget_steps: Annotated[int | None, typer.Option(help="simulation steps per run, overhead included "
                                                          "(default: the preset's, as in the paper)", min=1)] = None,
    out: Annotated[str | None, typer.Option(help="directory of the runs and the report (default: "
                                                 "runs/benchmark-<scenario>)")] = None,
    workers: Annotated[int | None, typer.Option(help="runs in parallel, each evaluating serially (default: one "
                                                     "per core)", min=1)] = None,
    backend: Annotated[str, typer.Option(help="process (runs on this machine) or ray (every run a task on the "
                                              "cluster at --address; --out on storage all nodes see)")] = "process",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray)")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Rand/Grid/peers: points per iteration", min=1)] = None,
    time_model: TimeModelOption = "measured",
    batch_rule: Annotated[str | None, typer.Option(help=BATCH_RULE_HELP + " (default: paper for the paper presets, "
                                                        "robust otherwise)")] = None,
    start_from_default: Annotated[bool, typer.Option(help="MOBO variants and peers: open every run's initial "
                                                         "design with the scenario's default theta (the other "
                                                         "optimizers draw theirs as always)")] = False,
    analyse_only: Annotated[bool, typer.Option("--analyse-only", help="report on the archives under --out "
                                               "without running anything")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as one JSON object")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Compare optimizers as the paper does: every (optimizer, seed) calibration to its own archive
    under --out (rerunning resumes them), then HV over steps, medians, quartiles, one-sided tests
    and figures."""
    from adaptive_mpc.tuning import benchmark as bm
    from adaptive_mpc.tuning.executors import available_cores
    from adaptive_mpc.viz.benchmark_report import markdown, write_report

    try:
        names, preset = bm.resolve_optimizers(optimizers)
        if budget_evals is not None and budget_steps is not None:
            raise ConfigError("give either --budget-evals or --budget-steps, not both")
        if budget_evals is None and budget_steps is None:
            if preset not in bm.PRESET_BUDGET_STEPS:
                raise ConfigError("give --budget-evals or --budget-steps (only the paper presets have a default)")
            budget_steps = bm.PRESET_BUDGET_STEPS[preset]
        sc, _ = load_scenario(scenario)
        directory = Path(out) if out is not None else Path("runs") / f"benchmark-{sc.id}"
        if directory.exists() and not directory.is_dir():
            raise ConfigError(f"--out {directory} is a file, not a directory")
        cfg = bm.BenchmarkConfig(scenario=scenario, optimizers=names, seeds=tuple(range(seeds)), out=directory,
                                 budget_evals=budget_evals, budget_steps=budget_steps,
                                 workers=workers or available_cores(), batch_size=batch_size,
                                 backend=backend, address=address,
                                 time_model=_time_model(time_model),
                                 batch_rule=batch_rule or ("paper" if preset in bm.PRESET_BUDGET_STEPS else "robust"),
                                 start_from_default=start_from_default)
        stopped = False
        if not analyse_only:
            stopped = _run_benchmark(cfg, sc.id, len(names) * seeds, budget_evals or budget_steps,
                                     "evaluations" if budget_evals else "steps_used", progress)
        if stopped and not any((directory / "runs").glob("*.sqlite")):
            raise typer.Exit(code=130)
        report = bm.analyse(cfg)
        written = write_report(report, directory)
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    if stopped:
        err.print(f"stopped: the report covers what is archived under {escape(str(directory / 'runs'))}; "
                  f"the same command resumes every unfinished run", highlight=False)
    report.pop("_curves", None)
    report["written"] = {k: str(v) for k, v in written.items()}
    if as_json:
        print(json.dumps(report))
    else:
        print(markdown(report))
        console.print(f"report and figures: {escape(str(directory))}", highlight=False)
    if stopped:
        raise typer.Exit(code=130)


def _run_benchmark(cfg, scenario_id: str, runs: int, budget: int, unit: str, progress: bool) -> bool:
    """Every run of the benchmark under a progress bar over the whole budget (every run's evaluations
    or steps); True if Ctrl-C stopped it."""
    from adaptive_mpc.tuning import benchmark as bm

    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"),
                  TimeElapsedColumn(), console=err, transient=False, disable=not progress) as bar:
        task = bar.add_task(f"benchmark {scenario_id}", total=runs * budget, status=f"0/{runs} runs")
        spent: dict[tuple[str, int], float] = {}
        finished: list[dict] = []

        def show(latest: str) -> None:
            bar.update(task, completed=sum(spent.values()), status=f"{len(finished)}/{runs} runs; {latest}")

        def on_progress(p: dict) -> None:
            spent[p["optimizer"], p["seed"]] = min(float(p[unit]), budget)
            show(f"{p['optimizer']} seed {p['seed']}: {p['evaluations']} evals, HV {p['hypervolume']:.4f}")

        def on_run(r: dict) -> None:
            finished.append(r)
            spent[r["optimizer"], r["seed"]] = budget
            show(f"finished {r['optimizer']} seed {r['seed']}: HV {r['hypervolume']:.4f}")

        try:
            bm.run_benchmark(cfg, on_run, on_progress)
        except KeyboardInterrupt:
            return True
    return False


@app.command()
def review(
    file: Annotated[str, typer.Argument(help="a .rrd recording written with --rerun")],
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as one JSON object")] = False,
    open_viewer: Annotated[bool | None, typer.Option("--open/--no-open", help="open the rerun viewer "
                                                     "(default: when a display exists)")] = None,
) -> None:
    """Summarize a recording (entities, time range, events, crash) and open it in the rerun viewer."""
    from adaptive_mpc.viz import review as rv

    try:
        summary = rv.summarize(rv.read_recording(file))
        if open_viewer and not rv.display_available():
            raise ConfigError("--open needs a display")
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    if open_viewer or (open_viewer is None and rv.display_available()):
        rv.open_viewer(file)
        summary["viewer"] = "opened"
    if as_json:
        print(json.dumps(summary))
        return
    table = Table(title=f"review {file}: {summary['kind']} {summary['name']!r}", show_header=False)
    for timeline, (lo, hi) in summary["time_ranges"].items():
        unit = " s" if timeline == "sim_time" else ""
        table.add_row(f"timeline {timeline}", f"{lo:g} … {hi:g}{unit}")
    table.add_row("events", f"{summary['events']} ({summary['warnings']} warnings)")
    if summary["kind"] in ("run", "mission"):
        table.add_row("crash", f"[red]{summary['crash']}[/]" if summary["crashed"] else "[green]none[/]")
    if summary["kind"] == "mission":
        sw = summary["switches"]
        table.add_row("switches", f"{sw['total']} in all")
        for leg, counts in sw["per_situation"].items():
            into = ", ".join(f"{n} into {name}" for name, n in counts.items()) or "none"
            table.add_row(f"  leg {leg}", f"{sw['per_leg'][leg]}: {into}")
    if summary["kind"] == "calibration":
        table.add_row("evaluations", f"{summary['evaluations']} ({summary['crashed_evaluations']} crashed)")
    table.add_row("entities", "\n".join(f"{e}  ({n} rows)" for e, n in summary["entities"].items()))
    console.print(table)


table_app = typer.Typer(no_args_is_help=True, help="Pareto lookup tables.")
app.add_typer(table_app, name="table")


@table_app.command("show")
def table_show(
    file: Annotated[str, typer.Argument(help="a Pareto table written by calibrate")],
    situation: Annotated[str | None, typer.Option(help="show this situation's objectives and time share instead "
                                                       "of the whole run's")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the table as one JSON object")] = False,
) -> None:
    """Print a Pareto table: one row per theta on the whole-run front or a situation's front."""
    from adaptive_mpc.schedule.table import load_table

    try:
        t = load_table(file)
        if situation is not None and situation not in t.situations:
            raise ConfigError(f"--situation {situation!r} is not one of the table's: {', '.join(t.situations) or 'none'}")
    except AdaptiveMPCError as exc:
        _fail(str(exc))
    if as_json:
        print(t.model_dump_json())
        return
    what = f"situation {situation!r}" if situation else "whole run"
    table = Table(title=escape(f"{t.scenario_id}: {len(t.rows)} rows from {t.evaluations} evaluations "
                               f"({t.crashes} crashed), {t.optimizer} seed {t.seed}, HV {t.hypervolume:.4f}; "
                               f"objectives over the {what}"))
    for name in ("θ1", "θ2", "θ3", "θ4", "θ5"):
        table.add_column(name, justify="right")
    for name, unit in zip(t.objective_names, t.objective_units, strict=True):
        table.add_column(escape(f"{name} [{unit}]"), justify="right")
    if situation:
        table.add_column("time share", justify="right")
    if t.situations:
        table.add_column("fronts")
    for row in t.rows:
        if situation:
            sit = row.situations[situation]
            values = [f"{sit.objectives[n]:.4f}" if sit.objectives else "–" for n in t.objective_names]
            values.append(f"{sit.time_share:.1%}")
        else:
            values = [f"{row.objectives[n]:.4f}" for n in t.objective_names]
        table.add_row(*(f"{v:.2f}" for v in row.theta), *values, *([", ".join(row.fronts)] if t.situations else []))
    console.print(table)


if __name__ == "__main__":
    app()
