"""``adaptive-mpc run``: drive a mission scheduled from the tables."""


import warnings
from typing import Annotated

import numpy as np
import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import (
    MISSION_NAMES,
    RUN,
    AllowStaleOption,
    LiveSelectionOption,
    PerturbOption,
    PlotOption,
    PolicyOption,
    RerunSpawnOption,
    TablesOption,
    caught_messages,
    check_outputs,
)
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import sim_time_bar, sim_time_hook
from adaptive_mpc.errors import AdaptiveMPCError, ConfigError
from adaptive_mpc.scenario import MAX_SEED
from adaptive_mpc.schedule.mission import MissionSettings
from adaptive_mpc.schedule.scheduler import DWELL_S, NEAR_TIE, RAMP_S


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
        check_outputs(rerun, rerun_spawn, plot)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            prepared = settings.prepare(loaded)  # before the progress bars: refusals and warnings first
        m = prepared.mission
    except AdaptiveMPCError as exc:
        fail(str(exc))
    notes = caught_messages(caught)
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
    for text in caught_messages(caught):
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
