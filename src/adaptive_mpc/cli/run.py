"""``adaptive-mpc run``: drive a mission scheduled from the tables."""


import warnings
from typing import Annotated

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
from adaptive_mpc.schedule.scheduler import DWELL_S, RAMP_S
from adaptive_mpc.schedule.selection import NEAR_TIE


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
    """Drive a mission, the weights scheduled by situation.

    Its legs run back to back, each situation's row taken from the tables. The score: 0 = the fronts' ideal in every situation, 1 = their nadir (lower is better), beside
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
    except AdaptiveMPCError as exc:
        fail(str(exc))
    notes = caught_messages(caught)
    for text in notes:
        present.warn(text)
    recorders: dict = {} if rerun is not None or rerun_spawn else None
    try:
        result, base = _drive(prepared, progress, recorders, baseline == "default", notes)
    except KeyboardInterrupt:
        present.note("stopped by SIGINT: no recording, figure or report was written")
        raise typer.Exit(code=130) from None
    except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
        fail(str(exc))
    _report(prepared, result, prepared.summary(result, base, notes), recorders, rerun, rerun_spawn, plot, as_json)


def _report(prepared, result, summary: dict, recorders: dict | None, rerun: str | None, rerun_spawn: bool,
            plot: str | None, as_json: bool) -> None:
    """The recording, the figure and the printed summary of a driven mission."""
    title = prepared.settings.title(prepared.mission.name)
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


class _LegBars:
    """A bar per leg over simulated time; each ends at its leg's simulated duration (not at the
    nominal one a world allows, which a parking leg rarely uses whole)."""

    def __init__(self, bar, prepared, label: str = ""):
        self.bar = bar
        self.tasks = {g.name: bar.add_task(f"{g.name}{label}" if label else f"{g.name} ({g.scenario.id})",
                                           total=prepared.runner.simulation(g).duration_s, sim_t=0.0, start=False)
                      for g in prepared.mission.legs}

    def hooks(self, leg, sim, recorders: dict | None = None) -> list:
        task = self.tasks[leg.name]
        self.bar.start_task(task)
        out = [sim_time_hook(self.bar, task, sim.duration_s)]
        if recorders is not None:
            from adaptive_mpc.viz.recording import RunRecorder

            recorders[leg.name] = RunRecorder(sim)
            out.append(recorders[leg.name])
        return out

    def done(self, i: int, leg_result) -> None:
        t = leg_result.outcome.duration_s
        self.bar.update(self.tasks[leg_result.leg.name], total=max(t, 1e-9), completed=t, sim_t=t)


def _drive(prepared, progress: bool, recorders: dict | None, with_baseline: bool, notes: list[str]):
    """The scheduled mission and, where asked, its baseline (``PreparedMission.run_baseline``),
    under bars per leg; the warnings of the run not shown before are shown and added to ``notes``."""
    base = None
    with sim_time_bar(progress, transient=False) as bar:
        bars = _LegBars(bar, prepared)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = prepared.run(lambda leg, sim: bars.hooks(leg, sim, recorders), on_leg_done=bars.done)
        if with_baseline:
            held = _LegBars(bar, prepared, ", the default θ held")
            base = prepared.run_baseline(held.hooks, on_leg_done=held.done)
    for text in caught_messages(caught):
        if text not in notes:
            notes.append(text)
            present.warn(text)
    return result, base
