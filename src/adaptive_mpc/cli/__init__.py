"""Command-line interface: parses, calls the library, prints (results on stdout, progress on stderr).

Each command turns its options into the library's settings object (whose defaults the options
show), calls the library and hands the result to a presenter (``cli.present``). The project's own
errors (``AdaptiveMPCError``) become one line on stderr and exit status 2; bad flag values are
refused by the parser with the flag named (also status 2). Anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

import json
import math
import shlex
import signal
import time
import warnings
from dataclasses import fields
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape

from adaptive_mpc.cli import present
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import sim_time_bar, sim_time_hook, status_bar
from adaptive_mpc.control.mpfc import SOLVERS
from adaptive_mpc.control.weights import parse_theta
from adaptive_mpc.errors import AdaptiveMPCError, ConfigError
from adaptive_mpc.output_files import check_output_file
from adaptive_mpc.scenario import DEFAULT_SCENARIO, MAX_SEED, load_scenario, scenario_names
from adaptive_mpc.schedule.mission import MissionSettings, mission_names
from adaptive_mpc.schedule.refine import MIN_CANDIDATES, RUNS_PER_STEP, RefineError
from adaptive_mpc.schedule.scheduler import DWELL_S, NEAR_TIE, RAMP_S
from adaptive_mpc.schedule.validate import HELD_OUT_FIRST_SEED, ValidateSettings
from adaptive_mpc.sim.objectives import N_OBJECTIVES, finite_or_none
from adaptive_mpc.sim.registry import has_world
from adaptive_mpc.sim.simulation import SimulationSettings
from adaptive_mpc.tuning.benchmark.run import DEFAULT_PRESET, DEFAULT_SEEDS
from adaptive_mpc.tuning.calibrate import DEFAULT_BUDGET_EVALS, DEFAULT_REEVALUATE_EPISODES, CalibrationSettings
from adaptive_mpc.tuning.optimizers import DEFAULT as DEFAULT_OPTIMIZER
from adaptive_mpc.tuning.optimizers import OPTIMIZERS, PEERS

OPTIMIZER_HELP = (", ".join(f"{name} (the default: measured best on the urban loop at 100 and 300 evaluations)"
                             if name == DEFAULT_OPTIMIZER else name for name in OPTIMIZERS if name not in PEERS)
                  + f", or the peers {', '.join(PEERS)} (extra 'peers')")
SIM = SimulationSettings()
CAL = CalibrationSettings.asked()
RUN = MissionSettings()
VAL = ValidateSettings()

HELP = ("Tune and schedule the cost weights of a path-following MPC for automated vehicles.\n\n"
        "Start with `adaptive-mpc run` (the tour mission, scheduled from the shipped tables) or `adaptive-mpc "
        "simulate --scenario urban`; `adaptive-mpc scenario list` names the scenarios and missions, `adaptive-mpc "
        "scenario copy urban my_town.toml` starts one's own. Results go to stdout (`--json` on every command that "
        "reports), progress and messages to stderr.")

app = typer.Typer(add_completion=False, no_args_is_help=True, help=HELP,
                  context_settings={"help_option_names": ["-h", "--help"]})


def _version(value: bool) -> None:
    if value:
        from adaptive_mpc import __version__

        print(f"adaptive-mpc {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    """Tune and schedule the cost weights of a path-following MPC for automated vehicles."""


RerunOption = Annotated[str | None, typer.Option("--rerun", help="write a rerun recording to this .rrd file")]
RerunSpawnOption = Annotated[bool, typer.Option("--rerun-spawn", help="stream a rerun recording to a new viewer "
                                                                      "(needs a display)")]
PlotOption = Annotated[str | None, typer.Option("--plot", help="write a figure to this .png file")]
# the options of the commands that drive missions (run, validate)
SCENARIO_HELP = f"scenario name ({', '.join(scenario_names()) or 'none found'}) or path to a .toml file"
MISSION_NAMES = ", ".join(mission_names()) or "none found"
MissionOption = Annotated[str, typer.Option(help=f"mission name ({MISSION_NAMES}) or path to a .toml "
                                                 "file")]
TablesOption = Annotated[str | None, typer.Option(help="directory of the Pareto tables <kind>.json (default: the "
                                                       "shipped calibration/)")]
PolicyOption = Annotated[str | None, typer.Option(help="situation policy (default: scenarios/situations.toml)")]
AllowStaleOption = Annotated[bool, typer.Option("--allow-stale", help="schedule legs from tables made for another "
                                                "scenario or scenario version of their kind (warns)")]
PerturbOption = Annotated[str | None, typer.Option(
    "--perturb", help="drive the perturbed car: standard perturbations (heavy, light, wet, delay, noise, wind) "
                      "and .toml files of one's own, comma-separated (default: the nominal car)")]
LiveSelectionOption = Annotated[bool, typer.Option("--live-selection", help="select every situation's row live from "
                                                   "the table, also where the table has a refined schedule for "
                                                   "the policy's preferences")]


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
    """--time-model measured|paper|S -> the CalibrationSettings value."""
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


def _share(value: float) -> float:
    if not (math.isfinite(value) and 0.0 < value <= 1.0):
        raise typer.BadParameter(f"must lie in (0, 1], got {value:g}")
    return value


def _caught(caught: list) -> list[str]:
    return list(dict.fromkeys(str(w.message) for w in caught))


@app.command()
def simulate(
    scenario: Annotated[str, typer.Option(help=SCENARIO_HELP)]
    = SIM.scenario,
    theta: Annotated[str | None, typer.Option(help="five exponents t1,...,t5 in [-3, 4]; default: the scenario's")] = None,
    solver: Annotated[str | None, typer.Option(help=f"MPC solver: {', '.join(SOLVERS)}; default: the scenario's")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    seed: Annotated[int | None, typer.Option(help="highway/parking: episode seed (default: the scenario's)",
                                             min=0, max=MAX_SEED)] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar on stderr")] = True,
    perturb: PerturbOption = None,
    rerun: RerunOption = None,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
) -> None:
    """Drive one closed-loop run with the weights of theta and report objectives and crash flag."""
    try:
        settings = SimulationSettings(scenario, None if theta is None else parse_theta(theta, "--theta"), solver, seed,
                                      perturb)
        _check_outputs(rerun, rerun_spawn, plot)
        sim, th = settings.build()
    except AdaptiveMPCError as exc:
        fail(str(exc))
    sc = sim.scenario
    title = f"{sc.id}" + (f" seed {sim.seed}" if sim.episodic else "") + f", {sim.mpfc.config.solver}" + \
        ("" if sim.perturbation.nominal else f", perturbed: {sim.perturbation.name}")
    recorder = None
    if rerun is not None or rerun_spawn:
        from adaptive_mpc.viz.recording import RunRecorder

        recorder = RunRecorder(sim)
    t0 = time.perf_counter()
    with sim_time_bar(progress, transient=True) as bar:
        task = bar.add_task(f"{sc.id} run", total=sim.duration_s, sim_t=0.0)
        try:
            outcome = sim.run(th, hooks=[sim_time_hook(bar, task, sim.duration_s)]
                              + ([recorder] if recorder is not None else []))
        except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
            fail(str(exc))
    res = sim.result(th, [(sim.seed, outcome)], time.perf_counter() - t0)
    d = res.to_dict()
    summary = {
        "scenario": sc.id, "theta": list(res.theta), "feasible": res.feasible, "reason": res.reason,
        "objectives": d["objectives"], "steps": res.steps, "wall_time_s": res.wall_time_s,
        "solve_time_ms": {"median": finite_or_none(res.solve_time_ms_median),
                          "p99": finite_or_none(res.solve_time_ms_p99)},
        "solver": sim.mpfc.config.solver, "codegen": sim.mpfc.codegen_status, "detail": res.detail,
        "margin": d["margin"], "situations": d["situations"], "perturbation": sim.perturbation.name,
    }
    if sim.episodic:
        summary["seed"] = sim.seed
        summary["sim_time_s"] = outcome.duration_s
    if recorder is not None:
        from adaptive_mpc.viz.recording import log_run, log_summary, open_recording, run_blueprint

        rec = open_recording(f"simulate {title}", rerun, rerun_spawn, run_blueprint())
        log_run(rec, recorder, outcome, th, title)
        log_summary(rec, summary)
        rec.disconnect()
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_run

        plot_run(plot, outcome, sim.world, f"simulate {title}, θ = ({', '.join(f'{v:g}' for v in th)})")
    if not present.json_out(summary, rerun, plot, as_json):
        present.simulation(summary, res, outcome, sc.crash.e_lat_max_m)


@app.command()
def calibrate(
    scenario: Annotated[str, typer.Option(help=SCENARIO_HELP)] = CAL.scenario,
    optimizer: Annotated[str, typer.Option(help=OPTIMIZER_HELP)] = CAL.optimizer,
    seed: Annotated[int, typer.Option(help="random seed of the optimizer", min=0, max=MAX_SEED)] = CAL.seed,
    budget_evals: Annotated[int | None, typer.Option(help=f"stop after this many evaluations (default: "
                                                          f"{DEFAULT_BUDGET_EVALS} when no --budget-steps is given)",
                                                     min=1)] = None,
    budget_steps: Annotated[int | None, typer.Option(help="stop after this many simulation steps, overhead "
                                                          "included (the paper's measure)", min=1)] = None,
    out: Annotated[str | None, typer.Option(help="Pareto table path, .json (default: runs/<scenario>.json)")]
    = None,
    archive: Annotated[str | None, typer.Option(help="SQLite archive (default: beside the table, .sqlite)")] = None,
    resume: Annotated[bool, typer.Option(help="continue the run stored in the archive")] = CAL.resume,
    backend: Annotated[str, typer.Option(help="process (one worker per core), serial or ray")] = CAL.backend,
    workers: Annotated[int | None, typer.Option(help="number of workers (default: one per core)", min=1)] = None,
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray)")] = None,
    levels: Annotated[int, typer.Option(help="Grid: levels per dimension", min=2, max=12)] = CAL.levels,
    batch_size: Annotated[int | None, typer.Option(help="Rand/Grid: points per iteration (default: 4 per worker)",
                                                   min=1)] = None,
    overhead_share: Annotated[float, typer.Option(help="adaptive batch size: the desired ratio p_o,des of "
                                                       "optimizer overhead to simulation time per iteration, in (0, 1]",
                                                  callback=_share)] = CAL.overhead_share,
    time_model: TimeModelOption = CAL.time_model,
    batch_rule: Annotated[str, typer.Option(help=BATCH_RULE_HELP)] = CAL.batch_rule,
    start_from_default: Annotated[bool, typer.Option(help="MOBO variants and peers: open the initial design with "
                                                         "the scenario's default theta")] = CAL.start_from_default,
    reevaluate_episodes: Annotated[int | None, typer.Option(
        help=f"after the optimizer, drive every row of the table again on episode seeds 0..N-1 and build the "
             f"table on those (default: {DEFAULT_REEVALUATE_EPISODES} for worlds with episodes, none without; "
             "0: no re-evaluation)", min=0, max=1000)] = None,
    perturb: PerturbOption = CAL.perturb,
    refine_schedule: Annotated[bool, typer.Option(
        "--refine/--no-refine", help="driving scenarios: then choose each situation's row in closed loop on the "
                                     "training episodes and store it in the table (adaptive-mpc refine)")] = True,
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
    from adaptive_mpc.tuning.calibrate import Calibration

    signals: list[int] = []
    try:
        _check_outputs(rerun, rerun_spawn, plot)
        cfg = CalibrationSettings.asked(scenario=scenario, optimizer=optimizer, seed=seed, budget_evals=budget_evals,
                                      budget_steps=budget_steps, out=out, archive=archive, resume=resume,
                                      backend=backend, workers=workers, address=address, levels=levels,
                                      batch_size=batch_size, overhead_share=overhead_share,
                                      start_from_default=start_from_default, time_model=_time_model(time_model),
                                      batch_rule=batch_rule, reevaluate_episodes=reevaluate_episodes, perturb=perturb)
        with status_bar(progress) as bar:
            task = bar.add_task(f"calibrate {optimizer}", total=cfg.budget_evals or cfg.budget_steps, status="")

            def on_progress(p: dict) -> None:
                for text in p.get("notes", ()):
                    present.warn(f"iteration {p['iteration']}: {text}")
                done = p["evaluations"] if p["budget_evals"] else p["steps_used"]
                bar.update(task, completed=done, status=(
                    f"{p['evaluations']} evals, {p['crashes']} crashed, HV {p['hypervolume']:.4f}, "
                    f"batch {p['batch_size']}, overhead {p['overhead_share']:.1%}"))

            reeval_task: list = []

            def on_reevaluation(done: int, total: int, episodes: int) -> None:
                if not reeval_task:
                    reeval_task.append(bar.add_task("re-evaluate rows", total=total, status=""))
                bar.update(reeval_task[0], completed=done, total=total,
                           status=f"{done}/{total} rows on {episodes} episodes each")

            run = Calibration(cfg, on_progress, on_reevaluation=on_reevaluation)
            rec = None
            if rerun is not None or rerun_spawn:
                from adaptive_mpc.viz.calibration_log import CalibrationRecorder, calibration_blueprint
                from adaptive_mpc.viz.recording import open_recording

                title = f"{run.scenario.id} with {optimizer}, seed {seed}"
                rec = open_recording(f"calibrate {title}", rerun, rerun_spawn, calibration_blueprint())
                run.observers.add(CalibrationRecorder(rec, run.ideal, run.reference, cfg.budget_evals,
                                                      cfg.budget_steps, title))
            previous = _stop_on_signals(run, signals)
            try:
                summary = run.run()
            except KeyboardInterrupt:
                present.note(f"stopped by {_signal_name(signals)} before any evaluation finished; nothing was "
                             "written")
                raise typer.Exit(code=128 + (signals[0] if signals else signal.SIGINT)) from None
            finally:
                for signum, handler in previous.items():
                    signal.signal(signum, handler)
                if rec is not None:
                    rec.disconnect()
    except ArchiveExistsError as exc:
        fail(f"{exc}; add --resume to continue it, or give another --archive or --out")
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_calibration

        front = np.array([list(row.objectives.values()) for row in run.table().rows]).reshape(-1, N_OBJECTIVES)
        plot_calibration(plot, np.array([r.result.objectives for r in run.rows]).reshape(-1, N_OBJECTIVES),
                         np.array([r.result.feasible for r in run.rows]), np.array([r.iteration for r in run.rows]),
                         front, summary.history, f"calibrate {summary.scenario} with {summary.optimizer}, "
                                                 f"seed {summary.seed}",
                         None if has_world(load_scenario(scenario)[0]) else ("f1", "f2", "f3"))
    outputs = {key: value for key, value in (("rerun", rerun), ("plot", plot)) if value is not None}
    refined = None
    if refine_schedule and not summary.stopped and has_world(run.scenario):
        refined = _refine_after_calibration(cfg, summary.table, progress)
        if refined is False:
            raise typer.Exit(code=130)
    if as_json:
        d = summary.to_dict()
        d.pop("history")
        present.print_json(d | outputs | {"refinement": refined})
    else:
        present.calibration(summary, outputs)
        if refined:
            present.refinement(refined)
    if summary.stopped:
        why = summary.stop_reason or f"stopped by {_signal_name(signals)}"
        where = (" (with --address of a new cluster, or without --backend and --address on this machine)"
                 if summary.stop_reason else "")
        present.note(f"{escape(why)}: {summary.evaluations} evaluations done, {summary.pending} pending; the table "
                     f"holds what is done. Continue with:\n  {escape(resume_command(run))}{where}")
        raise typer.Exit(code=2 if summary.stop_reason else 128 + (signals[0] if signals else signal.SIGINT))


def _refine_after_calibration(cfg, table_path: str, progress: bool) -> dict | None | bool:
    """The refinement stage of a calibration: its summary; None where there is nothing to refine
    (no row, or every schedule crashed: warned, the table stays as it is); False when stopped."""
    import os

    from adaptive_mpc.schedule.refine import RefineSettings
    from adaptive_mpc.schedule.table import load_table

    if not load_table(table_path).rows:
        present.warn("no row to refine: the table keeps live selection")
        return None
    workers = 1 if cfg.backend == "serial" else cfg.workers or os.cpu_count() or 1
    settings = RefineSettings(table_path, scenario=cfg.scenario, workers=workers, perturb=cfg.perturb)
    try:
        result = _refine(settings, None, progress)
    except RefineError as exc:
        present.warn(f"refinement skipped: {exc}")
        return None
    if result is None:
        present.note("the table is written without a refined schedule; the same command with --resume refines it")
        return False
    return result.to_dict() | {"table": table_path}


def _stop_on_signals(run, received: list[int]) -> dict:
    """SIGINT/SIGTERM: the first asks the run to stop after the evaluations in flight, the second
    abandons them (KeyboardInterrupt). Returns the handlers to restore."""

    def handler(signum, frame):
        received.append(signum)
        if len(received) > 1:
            present.note(f"\n{signal.Signals(signum).name} again: abandoning the evaluations in flight")
            raise KeyboardInterrupt
        run.request_stop()
        present.note(f"\n{signal.Signals(signum).name}: stopping after the evaluations in flight "
                     "(signal again to abandon them; they stay pending for --resume)")

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


def _signal_name(received: list[int]) -> str:
    return signal.Signals(received[0]).name if received else "SIGINT"


#: CalibrationSettings fields that are no option of calibrate's (tests declare the overhead)
_NOT_OPTIONS = ("declared_overhead_s", "resume", "out", "archive")


def resume_command(run) -> str:
    """The calibrate command that continues ``run``: its scenario, optimizer, seed, budget, table
    and archive, and every other setting that differs from its default."""
    cfg = run.cfg
    args = ["adaptive-mpc", "calibrate", "--scenario", cfg.scenario, "--optimizer", cfg.optimizer,
            "--seed", str(cfg.seed), "--out", str(run.files.table), "--archive", str(run.files.archive)]
    changed = cfg.changed()
    for f in fields(cfg):
        if f.name in _NOT_OPTIONS or f.name in ("scenario", "optimizer", "seed") or f.name not in changed:
            continue
        value = changed[f.name]
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            args.append(flag)
        else:
            args += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return " ".join(shlex.quote(a) for a in [*args, "--resume"])


@app.command()
def run(
    mission: Annotated[str | None, typer.Option(help=f"mission name ({MISSION_NAMES}) or path to a "
                                                     f".toml file (default: {RUN.mission})")] = None,
    scenario: Annotated[str | None, typer.Option(help="drive this one scenario (a name or .toml file, e.g. a copy "
                                                      "made by adaptive-mpc scenario copy) instead of a "
                                                      "mission")] = None,
    tables: TablesOption = None,
    policy: PolicyOption = None,
    ramp_s: Annotated[float | None, typer.Option(help=f"seconds over which theta ramps to a new row (default: "
                                                      f"{RAMP_S:g})", min=0.01, max=60.0)] = None,
    instant: Annotated[bool, typer.Option("--instant", help="switch weights at once instead of ramping")] = RUN.instant,
    dwell_s: Annotated[float, typer.Option(help="minimum seconds in a situation before the next switch", min=0.0,
                                           max=600.0)] = DWELL_S,
    tolerance: Annotated[float, typer.Option(help="rows within this of the best achievement count as tied; the "
                                                  "one nearest the weights in force is taken", min=0.0,
                                             max=0.99)] = NEAR_TIE,
    fixed_row: Annotated[list[str] | None, typer.Option("--fixed-row", help="LEG=ROW: hold that row of the leg's "
                                                        "table for the whole leg (repeatable)")] = None,
    fixed_theta: Annotated[list[str] | None, typer.Option("--fixed-theta", help="[LEG=]t1,...,t5: hold theta for "
                                                          "that leg, or for every leg (repeatable)")] = None,
    seed: Annotated[int | None, typer.Option(help="episode seed of every highway-env leg (default: the mission's)",
                                             min=0, max=MAX_SEED)] = None,
    allow_stale: AllowStaleOption = RUN.allow_stale,
    live_selection: LiveSelectionOption = not RUN.refined,
    perturb: PerturbOption = None,
    supervise: Annotated[bool, typer.Option("--supervisor/--no-supervisor", help="the runtime supervisor: on an "
                                                 "anomaly (lateral error near the limit, failed solves, a "
                                                 "non-finite state, a frozen localization) revert to the "
                                                 "table's safe row")] = RUN.supervise,
    rerun: Annotated[str | None, typer.Option("--rerun", help="write the recording to this .rrd file (default: "
                                              "runs/<mission>.rrd)")] = None,
    no_rerun: Annotated[bool, typer.Option("--no-rerun", help="write no recording")] = False,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
    baseline: Annotated[str, typer.Option(help="default: also drive every leg with its scenario's default θ held, "
                                               "the score's baseline in the same run; none: skip it")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress per leg on stderr")] = True,
) -> None:
    """Drive a mission: its legs back to back, the weights scheduled by situation from the tables.
    The score: 0 = the fronts' ideal in every situation, 1 = their nadir (lower is better), beside
    it the scenario's default θ held fixed (--baseline)."""
    try:
        if baseline not in ("default", "none"):
            raise ConfigError(f"--baseline must be default or none, got {baseline!r}")
        if mission is not None and scenario is not None:
            raise ConfigError("give either --mission or --scenario, not both")
        settings = MissionSettings(mission or RUN.mission, tables, policy, ramp_s, instant, dwell_s, tolerance,
                                   tuple(fixed_row or ()), tuple(fixed_theta or ()), seed, allow_stale,
                                   not live_selection, perturb, supervise, scenario)
        loaded = settings.load()
        if no_rerun and (rerun is not None or rerun_spawn):
            raise ConfigError("--no-rerun contradicts --rerun/--rerun-spawn")
        if rerun is None and not rerun_spawn and not no_rerun:
            rerun = f"runs/{loaded[0].name}.rrd"
        _check_outputs(rerun, rerun_spawn, plot)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            prepared = settings.prepare(loaded)  # before the progress bars: refusals and warnings first
        m = prepared.mission
    except AdaptiveMPCError as exc:
        fail(str(exc))
    notes = _caught(caught)
    for text in notes:
        present.warn(text)
    recorders: dict = {}
    with sim_time_bar(progress, transient=False) as bar:
        tasks = {g.name: bar.add_task(f"{g.name} ({g.scenario.id})", total=prepared.runner.simulation(g).duration_s,
                                      sim_t=0.0, start=False) for g in m.legs}

        def hooks(leg, sim):
            task = tasks[leg.name]
            bar.start_task(task)
            out = [sim_time_hook(bar, task, sim.duration_s)]
            if rerun is not None or rerun_spawn:
                from adaptive_mpc.viz.recording import RunRecorder

                recorders[leg.name] = RunRecorder(sim)
                out.append(recorders[leg.name])
            return out

        def on_leg(i, leg):
            if i > 0:
                prev = m.legs[i - 1].name
                bar.update(tasks[prev], completed=bar.tasks[tasks[prev]].total)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                result = prepared.run(hooks, on_leg)
            except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
                fail(str(exc))
        last = m.legs[-1].name
        bar.update(tasks[last], completed=bar.tasks[tasks[last]].total)
        base = None
        if baseline == "default":  # every leg with its scenario's default theta held: the same legs, seeds, car
            held = {g.name: np.asarray(g.scenario.controller.default_theta, dtype=float) for g in m.legs}
            base_tasks = {g.name: bar.add_task(f"{g.name}, the default θ held", start=False, sim_t=0.0,
                                               total=prepared.runner.simulation(g).duration_s) for g in m.legs}

            def base_hooks(leg, sim):
                bar.start_task(base_tasks[leg.name])
                return [sim_time_hook(bar, base_tasks[leg.name], sim.duration_s)]

            def base_leg(i, leg):  # the leg before has ended: its bar full
                if i > 0:
                    done = base_tasks[m.legs[i - 1].name]
                    bar.update(done, completed=bar.tasks[done].total)

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    base = prepared.runner.run(None, held, hooks=base_hooks, on_leg=base_leg, seed=settings.seed)
                except AdaptiveMPCError as exc:
                    fail(str(exc))
            for task in base_tasks.values():
                bar.update(task, completed=bar.tasks[task].total)
    for text in _caught(caught):
        if text not in notes:
            notes.append(text)
            present.warn(text)
    title = settings.title(m.name)
    summary = result.to_dict() | settings.describe() | {"warnings": notes}
    summary["score_scale"] = "0 = the fronts' ideal in every situation, 1 = their nadir; lower is better"
    if base is not None:
        b = base.to_dict()
        summary["baseline"] = {"theta": "default", "score": b["score"],
                               "legs": [{"name": g["name"], "score": g["score"], "reason": g["reason"]}
                                        for g in b["legs"]]}
        summary["gain_over_baseline"] = (None if b["score"] is None or summary["score"] is None or not b["score"]
                                         else 1.0 - summary["score"] / b["score"])
    if recorders:
        from adaptive_mpc.viz.recording import log_mission, log_summary, mission_blueprint, open_recording

        scheduler = prepared.scheduler
        rec = open_recording(f"run {title}", rerun, rerun_spawn, mission_blueprint())
        log_mission(rec, result, recorders, {k: scheduler.policy.for_world(k).preferences for k in scheduler.tables})
        log_summary(rec, summary)
        rec.disconnect()
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_mission

        plot_mission(plot, result, f"{title}: score {result.score:.4f}")
    if not present.json_out(summary, rerun, plot, as_json):
        present.mission(summary, title)


@app.command()
def validate(
    mission: MissionOption = VAL.mission,
    tables: TablesOption = None,
    policy: PolicyOption = None,
    seeds: Annotated[str | None, typer.Option(help="held-out episode seeds, e.g. 1000-1009 or 1000,1004 (default: "
                                                   f"the first --episodes seeds from {HELD_OUT_FIRST_SEED} on which "
                                                   "every leg can start); a table's calibration episodes are "
                                                   "refused")] = None,
    episodes: Annotated[int, typer.Option(help="held-out seeds to draw without --seeds", min=1,
                                          max=1000)] = VAL.episodes,
    sensitivity: Annotated[bool, typer.Option(help="also schedule at every tolerance, dwell and ramp of the "
                                                   "sensitivity grid")] = VAL.sensitivity,
    workers: Annotated[int | None, typer.Option(help="runs in parallel (default: one per core)", min=1)] = None,
    cache: Annotated[str | None, typer.Option(help="SQLite cache of finished runs; a rerun resumes from it "
                                                   "(default: <out>/runs.sqlite)")] = None,
    out: Annotated[str | None, typer.Option(help="directory of the report: report.md, report.json, gains.png "
                                                 "(default: runs/validate-<mission>)")] = None,
    allow_stale: AllowStaleOption = VAL.allow_stale,
    live_selection: LiveSelectionOption = not VAL.refined,
    perturb: PerturbOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as one JSON object")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Validate the schedule on held-out episodes: the mission scheduled against every row of each
    leg's table held fixed, the gain with a bootstrap interval, per leg beside the gain its table
    predicts, and its sensitivity to the scheduler's settings."""
    import os

    from adaptive_mpc.schedule import validate as val
    from adaptive_mpc.viz.validate_report import markdown, write_report

    try:
        settings = val.ValidateSettings(mission, tables, policy, None if seeds is None else val.parse_seeds(seeds),
                                        episodes, workers or os.cpu_count() or 1, cache, sensitivity, allow_stale,
                                        refined=not live_selection, perturb=perturb)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            planned = val.plan(settings)
        for text in _caught(caught):
            present.warn(text)
        out_dir = Path(out) if out is not None else Path("runs") / f"validate-{planned.mission.name}"
        store = val.RunCache(cache if cache is not None else out_dir / "runs.sqlite")
        try:
            with status_bar(progress) as bar:
                task = bar.add_task(f"validate {planned.mission.name}", total=len(planned.tasks), status="")
                t0 = time.perf_counter()

                def on_done(done: int, total: int) -> None:
                    bar.update(task, completed=done, status=f"{done}/{total} runs, seeds {len(planned.seeds)}")

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the scheduler's warnings were shown once above
                    try:
                        results = val.run_plan(planned, store, on_done)
                    except KeyboardInterrupt:
                        results = None
            if results is None:
                present.note(f"stopped: the finished runs are cached in {escape(str(store.path))}; the same "
                             "command resumes from them")
                raise typer.Exit(code=130)
            report = val.analyse(planned, results)
        finally:
            store.close()
        report["wall_time_s"] = time.perf_counter() - t0
        written = write_report(report, out_dir)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    report["written"] = {k: str(v) for k, v in written.items()}
    if as_json:
        present.print_json(report)
    else:
        print(markdown(report))
        present.console.print(f"report and figure: {escape(str(out_dir))}", highlight=False)


@app.command()
def refine(
    table: Annotated[str, typer.Argument(help="the Pareto table (.json) to refine, rewritten in place unless --out")],
    policy: PolicyOption = None,
    scenario: Annotated[str | None, typer.Option(help="the scenario the table was calibrated on, a name or a .toml "
                                                      "path (default: the table's scenario)")] = None,
    seeds: Annotated[str | None, typer.Option(help="training episode seeds, e.g. 0-9 (default: the table's "
                                                   "re-evaluation or calibration episodes); seeds from "
                                                   f"{HELD_OUT_FIRST_SEED} on are held out for validate")] = None,
    candidates: Annotated[int | None, typer.Option(help="rows tried per situation, the best by pessimistic "
                                                       f"achievement (default: {RUNS_PER_STEP} / episodes, at least "
                                                       f"{MIN_CANDIDATES})", min=1, max=1000)] = None,
    workers: Annotated[int | None, typer.Option(help="runs in parallel (default: one per core)", min=1)] = None,
    cache: Annotated[str | None, typer.Option(help="SQLite cache of finished runs; a rerun resumes from it "
                                                   "(default: the table's calibration archive)")] = None,
    out: Annotated[str | None, typer.Option(help="write the refined table here instead")] = None,
    perturb: Annotated[str | None, typer.Option("--perturb", help="refine on a perturbed car (default: the one the "
                                                                   "table was calibrated on)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Refine a table's schedule in closed loop: each situation's row chosen by scheduled runs on
    training episodes, stored in the table for the policy's preferences."""
    import os

    from adaptive_mpc.schedule import validate as val
    from adaptive_mpc.schedule.refine import RefineSettings

    try:
        settings = RefineSettings(table, policy, scenario, None if seeds is None else val.parse_seeds(seeds),
                                  candidates, workers=workers or os.cpu_count() or 1, cache=cache, perturb=perturb)
        result = _refine(settings, out, progress)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if result is None:
        raise typer.Exit(code=130)
    d = result.to_dict() | {"table": str(out or table)}
    if as_json:
        present.print_json(d)
    else:
        present.refinement(d)


def _refine(settings, out: str | None, progress: bool):
    """A refinement with a progress bar; None when stopped by Ctrl-C (the finished runs are cached)."""
    from adaptive_mpc.schedule.refine import refine_table

    with status_bar(progress) as bar:
        task = bar.add_task("refine schedule", total=None, status="")

        def on_done(done: int, total: int, stage: str) -> None:
            bar.update(task, completed=done, total=total, status=f"{stage}: {done}/{total} runs")

        try:
            return refine_table(settings, out, on_done)
        except KeyboardInterrupt:
            present.note("stopped: the finished runs are cached; the same command resumes from them")
            return None


@app.command()
def benchmark(
    scenario: Annotated[str, typer.Option(help=SCENARIO_HELP)] = DEFAULT_SCENARIO,
    optimizers: Annotated[str, typer.Option(help="comma-separated optimizer names, or a preset: paper-bo, "
                                                 "paper-all, peers")] = DEFAULT_PRESET,
    seeds: Annotated[str, typer.Option(help="N: seeds 0..N-1 of every optimizer; or the seeds, e.g. 20-29 or "
                                            "11,12,13 (fresh seeds for a report)")] = str(DEFAULT_SEEDS),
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
    show_plan: Annotated[bool, typer.Option("--plan", help="print what would run and the estimated CPU and wall "
                                            "time (one evaluation timed here), then exit")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as one JSON object")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Compare optimizers as the paper does: every (optimizer, seed) calibration to its own archive
    under --out (rerunning resumes them), then HV over steps, medians, quartiles, one-sided tests
    and figures."""
    from adaptive_mpc.tuning import benchmark as bm
    from adaptive_mpc.viz.benchmark_report import markdown, write_report

    try:
        cfg = bm.BenchmarkSettings.asked(scenario, optimizers, seeds, out, budget_evals, budget_steps, workers,
                                       batch_rule, batch_size=batch_size, backend=backend, address=address,
                                       time_model=_time_model(time_model), start_from_default=start_from_default)
        stopped = False
        if show_plan or not analyse_only:
            the_plan = bm.plan(cfg)
            if show_plan:
                if as_json:
                    present.print_json(the_plan)
                else:
                    present.console.print(escape(bm.describe_plan(the_plan)), highlight=False)
                return
            present.note(escape(bm.describe_plan(the_plan)) + "; Ctrl-C stops after the runs in flight and the "
                         "same command resumes")
        if not analyse_only:
            stopped = _run_benchmark(cfg, progress)
        if stopped and not any((cfg.out / "runs").glob("*.sqlite")):
            raise typer.Exit(code=130)
        report = bm.analyse(cfg)
        written = write_report(report, cfg.out)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if stopped:
        present.note(f"stopped: the report covers what is archived under {escape(str(cfg.out / 'runs'))}; "
                     f"the same command resumes every unfinished run")
    report.pop("_curves", None)
    report["written"] = {k: str(v) for k, v in written.items()}
    if as_json:
        present.print_json(report)
    else:
        print(markdown(report))
        present.console.print(f"report and figures: {escape(str(cfg.out))}", highlight=False)
    if stopped:
        raise typer.Exit(code=130)


def _run_benchmark(cfg, progress: bool) -> bool:
    """Every run of the benchmark under a progress bar over the whole budget (every run's evaluations
    or steps); True if Ctrl-C stopped it."""
    from adaptive_mpc.tuning import benchmark as bm

    runs, budget = len(cfg.optimizers) * len(cfg.seeds), cfg.budget_evals or cfg.budget_steps
    unit = "evaluations" if cfg.budget_evals else "steps_used"
    with status_bar(progress) as bar:
        name = load_scenario(cfg.scenario)[0].id
        task = bar.add_task(f"benchmark {name}", total=runs * budget, status=f"0/{runs} runs")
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
        fail(str(exc))
    if open_viewer or (open_viewer is None and rv.display_available()):
        rv.open_viewer(file)
        summary["viewer"] = "opened"
    if as_json:
        present.print_json(summary)
    else:
        present.review(file, summary)


scenario_app = typer.Typer(no_args_is_help=True, help="Scenarios and missions: list them, copy one to make one's own.")
app.add_typer(scenario_app, name="scenario")


@scenario_app.command("list")
def scenario_list(
    tables: TablesOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the list as one JSON object")] = False,
) -> None:
    """The scenarios and missions known by name, their files, and whether a table in the tables'
    directory was made from each scenario's file as it is now."""
    from adaptive_mpc.schedule.catalogue import catalogue

    try:
        found = catalogue(tables)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if as_json:
        present.print_json(found)
    else:
        present.catalogue(found)


@scenario_app.command("copy")
def scenario_copy(
    source: Annotated[str, typer.Argument(help="a scenario name (see scenario list) or .toml file")],
    dest: Annotated[str, typer.Argument(help="the new .toml file")],
    new_id: Annotated[str | None, typer.Option("--id", help="the copy's id (default: the file name's stem)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite DEST if it exists")] = False,
) -> None:
    """Write a copy of a scenario with a new id and a note on what to edit, ready to simulate,
    calibrate and schedule."""
    from adaptive_mpc.schedule.catalogue import copy_scenario

    try:
        path, scenario = copy_scenario(source, dest, new_id, force)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    q = shlex.quote(str(path))
    present.note(f"wrote {path} (scenario {scenario.id!r}, kind {scenario.kind}). Next:\n"
                 f"  adaptive-mpc simulate --scenario {q}\n"
                 f"  adaptive-mpc calibrate --scenario {q} --out my-tables/{scenario.kind}.json\n"
                 f"  adaptive-mpc run --scenario {q} --tables my-tables\n"
                 "docs/own-scenario.md walks through it")


table_app = typer.Typer(no_args_is_help=True, help="Pareto lookup tables.")
app.add_typer(table_app, name="table")


@table_app.command("show")
def table_show(
    file: Annotated[str, typer.Argument(help="a Pareto table written by calibrate")],
    situation: Annotated[str | None, typer.Option(help="show this situation's front only, sorted by the policy's "
                                                       "score, the row the scheduler takes marked with the "
                                                       "reason")] = None,
    policy: PolicyOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the table (with --situation: the situation's "
                                                         "view) as one JSON object")] = False,
) -> None:
    """Print a Pareto table: every row with its number, or one situation's front as the scheduler
    sees it."""
    from adaptive_mpc.schedule.table import load_table

    try:
        t = load_table(file)
        if situation is not None and situation not in t.situations:
            raise ConfigError(f"--situation {situation!r} is not one of the table's: {', '.join(t.situations) or 'none'}")
        view = None
        if situation is not None:
            from adaptive_mpc.schedule.explain import situation_view
            from adaptive_mpc.schedule.policy import load_policy

            worlds = load_policy(policy)[0].worlds
            if t.scenario_id not in worlds and t.policy_hash is not None:
                raise ConfigError(f"the policy has no world {t.scenario_id!r} for this table")
            world = worlds.get(t.scenario_id) or next(w for w in worlds.values() if set(t.situations) <= set(w.names))
            view = situation_view(t, situation, world)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if as_json:
        print(json.dumps(present.tidy(view)) if view is not None else t.model_dump_json())
    elif view is not None:
        present.situation_view(t, view)
    else:
        present.pareto_table(t, None)
