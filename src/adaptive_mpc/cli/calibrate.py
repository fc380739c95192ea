"""``adaptive-mpc calibrate``: a calibration into a Pareto table, then its refinement."""


import shlex
import signal
from dataclasses import fields
from typing import Annotated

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
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.pipeline import refine_after_calibration, refines
from adaptive_mpc.scenario import MAX_SEED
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
    """Calibrate a scenario into a Pareto lookup table.

    A multi-objective optimization of theta; the table holds its Pareto front.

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
                                        start_from_default=start_from_default,
                                        time_model=time_model_value(time_model), batch_rule=batch_rule,
                                        reevaluate_episodes=reevaluate_episodes, perturb=perturb)
        run = Calibration(cfg)  # refuses an existing archive, a bad scenario, ... before any progress is shown
        summary = _calibrate(run, progress, rerun, rerun_spawn, signals)
    except ArchiveExistsError as exc:
        fail(f"{exc}; add --resume to continue it, or give another --archive or --out")
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_calibration_run

        plot_calibration_run(plot, run, summary)
    outputs = {key: value for key, value in (("rerun", rerun), ("plot", plot)) if value is not None}
    stage = _refine_stage(cfg, summary.table, progress) if refines(run.scenario, summary, refine_schedule) else None
    _report(run, summary, stage, outputs, as_json, signals, refine_schedule)


def _report(run, summary, stage, outputs: dict, as_json: bool, signals: list[int], refine: bool) -> None:
    """Print the calibration (and its refinement); a stopped one says how to continue and exits
    130 (or 128 + the signal; 2 where the executor stopped it)."""
    if as_json:
        d = summary.to_dict()
        d.pop("history")
        present.print_json(d | outputs | {"refinement": stage.refinement if stage is not None else None})
    else:
        present.calibration(summary, outputs)
        if stage is not None and stage.refinement is not None:
            present.refinement(stage.refinement)
    if stage is not None and stage.status == "stopped":
        raise typer.Exit(code=130)
    if summary.stopped:
        why = summary.stop_reason or f"stopped by {_signal_name(signals)}"
        where = (" (with --address of a new cluster, or without --backend and --address on this machine)"
                 if summary.stop_reason else "")
        present.note(f"{escape(why)}: {summary.evaluations} evaluations done, {summary.pending} pending; the table "
                     f"holds what is done. Continue with:\n  {escape(resume_command(run, refine))}{where}")
        raise typer.Exit(code=2 if summary.stop_reason else 128 + (signals[0] if signals else signal.SIGINT))


def _calibrate(run, progress: bool, rerun: str | None, rerun_spawn: bool, signals: list[int]):
    """``run.run()`` under a progress bar, a recording observer where asked, and the signal
    handlers of ``_stop_on_signals``; exits 128 + the signal where nothing was written."""
    cfg = run.cfg
    with status_bar(progress) as bar:
        task = bar.add_task(f"calibrate {cfg.optimizer}", total=cfg.budget_evals or cfg.budget_steps, status="")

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

        run.on_progress, run.on_reevaluation = on_progress, on_reevaluation
        rec = None
        if rerun is not None or rerun_spawn:
            from adaptive_mpc.viz.calibration_log import CalibrationRecorder, calibration_blueprint
            from adaptive_mpc.viz.recording import open_recording

            title = f"{run.scenario.id} with {cfg.optimizer}, seed {cfg.seed}"
            rec = open_recording(f"calibrate {title}", rerun, rerun_spawn, calibration_blueprint())
            run.observers.add(CalibrationRecorder(rec, run.ideal, run.reference, cfg.budget_evals,
                                                  cfg.budget_steps, title))
        previous = _stop_on_signals(run, signals)
        try:
            return run.run()
        except KeyboardInterrupt:
            present.note(f"stopped by {_signal_name(signals)} before any evaluation finished; nothing was written")
            raise typer.Exit(code=128 + (signals[0] if signals else signal.SIGINT)) from None
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            if rec is not None:
                rec.disconnect()


def _refine_stage(cfg, table_path: str, progress: bool):
    """The calibration's refinement stage (``pipeline.refine_after_calibration``) under a progress
    bar, its notes shown."""
    with status_bar(progress) as bar:
        task = bar.add_task("refine schedule", total=None, status="")

        def on_done(done: int, total: int, stage: str) -> None:
            bar.update(task, completed=done, total=total, status=f"{stage}: {done}/{total} runs")

        stage = refine_after_calibration(cfg, table_path, on_done)
    if stage.status == "skipped":
        present.warn(stage.note)
    elif stage.status == "stopped":
        present.note("stopped: the finished runs are cached. " + stage.note)
    return stage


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


def resume_command(run, refine: bool = True) -> str:
    """The calibrate command that continues ``run``: its scenario, optimizer, seed, budget, table
    and archive, every other setting that differs from its default, and ``--no-refine`` where the
    run was told not to refine."""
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
            args.append(flag if value else "--no-" + flag[2:])
        else:
            args += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    if not refine:
        args.append("--no-refine")
    return " ".join(shlex.quote(a) for a in [*args, "--resume"])
