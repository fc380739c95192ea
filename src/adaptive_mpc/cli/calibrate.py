"""``adaptive-mpc calibrate``: a calibration into a Pareto table, then its refinement."""


import shlex
import signal
from dataclasses import fields
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import (
    BATCH_RULE_HELP,
    CAL,
    OPTIMIZER_HELP,
    SCENARIO_HELP,
    PerturbOption,
    PlotOption,
    RerunOption,
    RerunSpawnOption,
    TimeModelOption,
    check_outputs,
    share_in_unit,
    time_model_value,
)
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import status_bar
from adaptive_mpc.cli.refine import refine_with_progress
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.scenario import MAX_SEED, load_scenario
from adaptive_mpc.schedule.refine import RefineError
from adaptive_mpc.sim.objectives import N_OBJECTIVES
from adaptive_mpc.sim.registry import has_world
from adaptive_mpc.tuning.calibrate import DEFAULT_BUDGET_EVALS, DEFAULT_REEVALUATE_EPISODES, CalibrationSettings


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
                                                  callback=share_in_unit)] = CAL.overhead_share,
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
        check_outputs(rerun, rerun_spawn, plot)
        cfg = CalibrationSettings.asked(scenario=scenario, optimizer=optimizer, seed=seed, budget_evals=budget_evals,
                                      budget_steps=budget_steps, out=out, archive=archive, resume=resume,
                                      backend=backend, workers=workers, address=address, levels=levels,
                                      batch_size=batch_size, overhead_share=overhead_share,
                                      start_from_default=start_from_default, time_model=time_model_value(time_model),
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
        result = refine_with_progress(settings, None, progress)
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
