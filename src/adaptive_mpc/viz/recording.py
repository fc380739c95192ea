"""rerun recordings of closed-loop runs: the map, the ego with its plan, the signals and the events.

A run is recorded in two parts. ``RunRecorder`` is a hook of the run: at each MPC step it keeps what
the trajectory does not hold (reference swaps, the other vehicles).
``log_run`` then writes the whole run in columns — one ``send_columns`` per signal, one per moving
entity — so that logging costs a small fraction of the run whatever its length.

Timelines: ``step`` counts recorded plant steps (the MPC rate on highway-env, the plant rate on the
urban loop), ``sim_time`` is the simulated time. Entity paths:

    world/map/*            road edges, lane lines, parking spots (static)
    world/obstacles/*      walls, parked cars (static); world/goal the parking spot
    world/reference        the reference path, re-logged when the controller swaps it
    world/traffic          the other vehicles' footprints (highway)
    world/ego/footprint    the ego's outline; world/ego/trail the last seconds driven
    world/ego/prediction   the MPC's predicted positions at each MPC step
    signals/*, inputs/*    time series: speed, lateral error, accelerations, the two inputs
    weights/*, theta/*     the cost weights in force and their exponents
    solver/*               solve time and success per MPC step
    events                 text log: start, lane changes, gear changes, weight switches, solver
                           failures, the crash and its reason or the finish
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from adaptive_mpc.control.weights import THETA_NAMES, Weights
from adaptive_mpc.sim.loop import RunOutcome
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.world import Box, StepContext

APP_ID = "adaptive-mpc"
WEIGHT_NAMES = tuple(Weights.__dataclass_fields__)
TRAIL_S = 10.0
COLOURS = {
    "edges": (200, 200, 200), "lane_lines": (140, 140, 140), "spots": (150, 150, 150),
    "walls": (90, 90, 90), "parked": (120, 120, 160), "goal": (60, 200, 90), "reference": (60, 200, 90),
    "traffic": (230, 120, 60), "ego": (70, 140, 255), "trail": (70, 140, 255), "prediction": (255, 200, 40),
}


def open_recording(name: str, path: str | Path | None = None, spawn: bool = False,
                   blueprint: rrb.Blueprint | None = None) -> rr.RecordingStream | None:
    """A recording stream to a ``.rrd`` file or a spawned viewer; None when neither is asked for."""
    if path is None and not spawn:
        return None
    rec = rr.RecordingStream(APP_ID)
    rec.send_recording_name(name)
    if spawn:
        rec.spawn(default_blueprint=blueprint)
    else:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rec.save(path, default_blueprint=blueprint)
    return rec


def run_blueprint() -> rrb.Blueprint:
    """Map on the left, time series in the middle, the event log on the right."""
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="signals/speed", name="speed [m/s]"),
        rrb.TimeSeriesView(origin="signals/lateral", name="lateral error [m]"),
        rrb.TimeSeriesView(origin="signals/accel", name="acceleration [m/s²]"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="inputs", name="inputs"),
            rrb.TimeSeriesView(origin="theta", name="θ"),
            rrb.TimeSeriesView(origin="weights", name="weights"),
            rrb.TimeSeriesView(origin="solver", name="solver"),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial2DView(origin="world", name="map"), series,
                       rrb.TextLogView(origin="events", name="events"), column_shares=[3, 3, 2]),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )


def outlines(x, y, psi, length, width) -> np.ndarray:
    """(n, 5, 2) closed outlines of n oriented rectangles (centre, heading, length, width)."""
    x, y, psi, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, psi, length, width)))
    lon = np.array([1.0, -1.0, -1.0, 1.0, 1.0]) * length[..., None] / 2
    lat = np.array([1.0, 1.0, -1.0, -1.0, 1.0]) * width[..., None] / 2
    c, s = np.cos(psi)[..., None], np.sin(psi)[..., None]
    return np.stack([x[..., None] + lon * c - lat * s, y[..., None] + lon * s + lat * c], axis=-1)


def box_outlines(boxes: list[Box]) -> np.ndarray:
    if not boxes:
        return np.zeros((0, 5, 2))
    return outlines(*np.array([(b.x, b.y, b.heading, b.length, b.width) for b in boxes]).T)


class RunRecorder:
    """Hook that keeps, per MPC step, reference swaps and the traffic (the weights in force are in
    the trajectory)."""

    def __init__(self, simulation):
        self.sim = simulation
        self.paths: list[tuple[int, object]] = []
        self.traffic: list[list[Box]] = []

    def __call__(self, ctx: StepContext) -> None:
        if not self.paths or ctx.mpfc.path is not self.paths[-1][1]:
            self.paths.append((ctx.k, ctx.mpfc.path))
        self.traffic.append(self.sim.world.traffic())


def _mpc_plant_steps(traj) -> np.ndarray:
    """The plant steps done when each MPC step starts (the ``step`` timeline of MPC-rate entities)."""
    return np.searchsorted(traj["t_s"], traj.mpc_signal("t_s") + 1e-9)


def _timeline(steps: np.ndarray, t_s: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=t_s)]


def _strips(rec, entity: str, indexes, strips, per_row, colour, radius: float) -> None:
    """Rows of line strips: ``strips`` (an (n, points, 2) array or a list of (points, 2) arrays) in
    rows of ``per_row[i]`` strips each."""
    if len(strips) == 0:
        return
    rec.send_columns(entity, indexes=indexes, columns=rr.LineStrips2D.columns(strips=strips).partition(per_row))
    rec.log(entity, rr.LineStrips2D.from_fields(colors=[colour], radii=[radius]), static=True)


def _scalars(rec, entity: str, indexes, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


SUMMARY_ENTITY = "summary"


def log_summary(rec: rr.RecordingStream, summary: dict) -> None:
    """The command's result (what ``--json`` prints: score, objectives, crash) as a static text
    document, which ``adaptive-mpc review`` reads back."""
    rec.log(SUMMARY_ENTITY, rr.TextDocument(json.dumps(summary, indent=1, default=str),
                                            media_type=rr.MediaType.TEXT), static=True)


def log_run(rec: rr.RecordingStream, recorder: RunRecorder, outcome: RunOutcome, theta, title: str,
            step0: int = 0, t0_s: float = 0.0, static_map: bool = True) -> None:
    """Write one finished run (its trajectory and what the recorder kept) into ``rec``; a mission's
    leg starts at ``step0`` and ``t0_s`` on the timelines and, with ``static_map`` False, clears the
    previous leg's world and logs its map at its start instead of once for all time."""

    def times(steps, t_s):
        return _timeline(np.asarray(steps) + step0, np.asarray(t_s, dtype=float) + t0_s)

    traj = outcome.trajectory
    t_mpc = traj.mpc_signal("t_s")
    mpc_steps = _mpc_plant_steps(traj)
    xy = np.column_stack([traj["x_m"], traj["y_m"]])
    x_range = (float(np.min(xy[:, 0])) - 60.0, float(np.max(xy[:, 0])) + 120.0) if traj.n else (0.0, 1.0)
    if not static_map:
        rec.set_time("step", sequence=int(step0))
        rec.set_time("sim_time", duration=float(t0_s))
        rec.log("world", rr.Clear(recursive=True))
    _log_map(rec, recorder.sim.world, x_range, static_map)
    _log_references(rec, recorder, traj, mpc_steps + step0, t_mpc + t0_s)
    _log_ego(rec, recorder, traj, xy, times, mpc_steps, t_mpc)
    weights, thetas = traj.weights_timeline, traj.theta_timeline
    _log_series(rec, traj, times, mpc_steps, t_mpc, weights, thetas)
    _log_events(rec, recorder, outcome, theta, title, mpc_steps + step0, t_mpc + t0_s, weights, thetas, step0, t0_s)


def _log_map(rec, world, x_range: tuple[float, float], static: bool) -> None:
    """The map and what does not move: road lines, obstacles and the goal."""
    for name, lines in world.map_lines(x_range).items():
        rec.log(f"world/map/{name}", rr.LineStrips2D(lines, colors=[COLOURS[name]], radii=[0.08]), static=static)
    for name, boxes in world.obstacles().items():
        rec.log(f"world/obstacles/{name}", rr.LineStrips2D(box_outlines(boxes), colors=[COLOURS[name]],
                                                           radii=[0.1]), static=static)
    goal = world.goal()
    if goal is not None:
        rec.log("world/goal", rr.LineStrips2D(box_outlines([goal]), colors=[COLOURS["goal"]], radii=[0.06]),
                static=static)


def _log_references(rec, recorder: RunRecorder, traj, mpc_steps: np.ndarray, t_mpc: np.ndarray) -> None:
    """The reference, each time the controller was given another one (at its MPC step's time)."""
    s_mpc = traj.mpc_signal("s_path_m")
    for k, path in recorder.paths:
        if k >= traj.n_mpc:
            continue
        s0 = float(s_mpc[k]) if path.closed else 0.0
        span = path.length_m if path.closed else min(path.length_m, 2000.0)
        s = np.linspace(max(0.0, s0 - 50.0) if not path.closed else 0.0,
                        min(path.length_m, max(0.0, s0 - 50.0) + span), 800)
        p = path.sample(s)
        rec.set_time("step", sequence=int(mpc_steps[k]))
        rec.set_time("sim_time", duration=float(t_mpc[k]))
        rec.log("world/reference", rr.LineStrips2D([np.column_stack([p.x, p.y])], colors=[COLOURS["reference"]],
                                                   radii=[0.05]))


def _log_ego(rec, recorder: RunRecorder, traj, xy: np.ndarray, times, mpc_steps: np.ndarray,
             t_mpc: np.ndarray) -> None:
    """The ego, its trail and its plan at the MPC rate, and the traffic the recorder kept."""
    n, m = traj.n, traj.n_mpc
    t_plant = traj["t_s"]
    steps = np.arange(1, n + 1)
    ends = np.flatnonzero(np.diff(traj["mpc_step"], append=np.inf) != 0)  # last plant row of each MPC interval
    vehicle = recorder.sim.mpfc.vehicle
    ego_idx = times(steps[ends], t_plant[ends])
    ones = [1] * len(ends)
    footprints = outlines(xy[ends, 0], xy[ends, 1], traj["psi_rad"][ends], vehicle.length_m, vehicle.width_m)
    _strips(rec, "world/ego/footprint", ego_idx, footprints, ones, COLOURS["ego"], 0.08)
    trail_rows = max(1, int(np.searchsorted(t_plant, t_plant[0] + TRAIL_S))) if n else 1
    stride = max(1, len(t_plant) // max(1, len(ends)))
    _strips(rec, "world/ego/trail", ego_idx, [xy[max(0, i - trail_rows): i + 1: stride] for i in ends], ones,
            COLOURS["trail"], 0.05)
    _strips(rec, "world/ego/prediction", times(mpc_steps, t_mpc), traj.predictions[:m, :, :2], [1] * m,
            COLOURS["prediction"], 0.06)
    if any(recorder.traffic):
        rows = recorder.traffic[:m]
        _strips(rec, "world/traffic", times(mpc_steps[: len(rows)], t_mpc[: len(rows)]),
                box_outlines([b for row in rows for b in row]), [len(row) for row in rows], COLOURS["traffic"], 0.08)


def _log_series(rec, traj, times, mpc_steps: np.ndarray, t_mpc: np.ndarray, weights: np.ndarray,
                thetas: np.ndarray) -> None:
    """The time series: signals and inputs per plant step; the weights in force, their θ (both
    (n_mpc, ·)) and the solver per MPC step."""
    plant_idx = times(np.arange(1, traj.n + 1), traj["t_s"])
    a_lat, a_long = traj["a_lat_mps2"], traj["a_long_mps2"]
    for entity, values in (("signals/speed/v", traj["v_mps"]), ("signals/speed/v_des", traj["v_des_mps"]),
                           ("signals/lateral/e_lat", traj["e_lat_m"]), ("signals/accel/lateral", a_lat),
                           ("signals/accel/longitudinal", a_long), ("signals/accel/total", np.hypot(a_lat, a_long)),
                           ("inputs/a_target", traj["a_target_mps2"]),
                           ("inputs/steering_wheel_rate", traj["steering_wheel_rate_radps"]),
                           ("signals/steering_angle", traj["delta_rad"])):
        _scalars(rec, entity, plant_idx, values)
    w_idx = times(mpc_steps[: len(weights)], t_mpc[: len(weights)])
    for j, name in enumerate(WEIGHT_NAMES):
        _scalars(rec, f"weights/{name}", w_idx, weights[:, j])
    for j, name in enumerate(THETA_NAMES):
        _scalars(rec, f"theta/{name}", w_idx, thetas[:, j])
    mpc_idx = times(mpc_steps, t_mpc)
    _scalars(rec, "solver/solve_time_ms", mpc_idx, traj.mpc_signal("solve_time_s") * 1e3)
    _scalars(rec, "solver/success", mpc_idx, traj.mpc_signal("success"))


def _event(rec, step: int, t: float, text: str, level: str = rr.TextLogLevel.INFO) -> None:
    rec.set_time("step", sequence=int(step))
    rec.set_time("sim_time", duration=float(t))
    rec.log("events", rr.TextLog(text, level=level))


def _log_events(rec, recorder: RunRecorder, outcome: RunOutcome, theta, title: str, mpc_steps, t_mpc,
                weights: np.ndarray, thetas: np.ndarray, step0: int = 0, t0_s: float = 0.0) -> None:
    traj, world = outcome.trajectory, recorder.sim.world
    _event(rec, step0, t0_s, f"start: {title}, θ = ({', '.join(f'{v:g}' for v in theta)})")
    # one event per stretch of changing weights (a ramp changes them at every step), with where it ends
    changed = np.r_[False, np.any(weights[1:] != weights[:-1], axis=1)] if len(weights) else np.zeros(0, bool)
    for k in np.flatnonzero(changed & ~np.r_[False, changed[:-1]]):
        end = k
        while end + 1 < len(changed) and changed[end + 1]:
            end += 1
        ramp = f" over {t_mpc[end] - t_mpc[k] + (t_mpc[1] - t_mpc[0] if len(t_mpc) > 1 else 0):.1f} s" if end > k else ""
        _event(rec, mpc_steps[k], t_mpc[k], f"weights switched{ramp}: θ → ({', '.join(f'{v:.3g}' for v in thetas[end])})")
    for event in world.events:  # lane changes, parking legs
        if event.k < len(t_mpc):
            _event(rec, mpc_steps[event.k], t_mpc[event.k], event.text)
    ok = traj.mpc_signal("success")
    for k in np.flatnonzero((ok == 0) & (np.concatenate([[1.0], ok[:-1]]) != 0)):
        _event(rec, mpc_steps[k], t_mpc[k], f"MPC solve failed: {traj.mpc_status[k]}", rr.TextLogLevel.WARN)
    end_step, end_t = step0 + traj.n, t0_s + (float(traj["t_s"][-1]) if traj.n else 0.0)
    if outcome.reason == Reason.OK:
        _event(rec, end_step, end_t, f"finished after {outcome.duration_s:.1f} s")
    else:
        _event(rec, end_step, end_t, f"crash: {outcome.reason.value}: {outcome.detail}", rr.TextLogLevel.ERROR)


# -- missions -----------------------------------------------------------------------------------------
def mission_blueprint() -> rrb.Blueprint:
    """The map of the leg at the cursor; beside it the situation in force, the row and θ over the
    mission's time line, above speed and lateral error; the switches and the events on the right."""
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin="schedule/situation", name="situation in force"),
        rrb.Tabs(rrb.TimeSeriesView(origin="theta", name="θ"),
                 rrb.TimeSeriesView(origin="schedule/row", name="table row"),
                 rrb.TimeSeriesView(origin="schedule/ramp", name="ramp progress"),
                 rrb.TimeSeriesView(origin="mission/leg", name="legs")),
        rrb.TimeSeriesView(origin="signals/speed", name="speed [m/s]"),
        rrb.TimeSeriesView(origin="signals/lateral", name="lateral error [m]"),
        rrb.Tabs(rrb.TimeSeriesView(origin="signals/accel", name="acceleration [m/s²]"),
                 rrb.TimeSeriesView(origin="inputs", name="inputs"),
                 rrb.TimeSeriesView(origin="solver", name="solver")),
    )
    logs = rrb.Vertical(rrb.TextLogView(origin="schedule/switches", name="switches"),
                        rrb.TextLogView(origin="schedule/supervisor", name="supervisor"),
                        rrb.TextLogView(origin="events", name="events"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial2DView(origin="world", name="map"), series, logs, column_shares=[3, 3, 2]),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )


def log_mission(rec: rr.RecordingStream, result, recorders: dict, preferences: dict) -> None:
    """Write a finished mission (``schedule.mission.MissionResult``) into ``rec``: every leg as a run
    on the one time line, then the schedule — the situation in force (one 0/1 series per situation),
    the table row, the ramp progress, one event per switch (from/to situation and row, the
    preference, why), one per supervisor intervention (``schedule/supervisor``: its reason and the
    safe row) and each leg as a time range (``mission/leg/<name>`` is 1 during the leg).

    ``recorders[leg name]`` is the leg's ``RunRecorder``; ``preferences[kind][situation]`` its
    ``Preference``."""
    step0 = 0
    for lr in result.legs:
        traj = lr.outcome.trajectory
        title = f"leg {lr.leg.name} ({lr.leg.scenario.id}" + (f", seed {lr.leg.seed}" if lr.leg.seed is not None
                                                               else "") + f"), {lr.mode}"
        thetas = traj.theta_timeline
        theta0 = thetas[0] if len(thetas) else lr.result.theta  # in force at step 0
        log_run(rec, recorders[lr.leg.name], lr.outcome, theta0, title, step0, lr.t0_s, static_map=False)
        t_mpc = traj.mpc_signal("t_s")
        mpc_steps = _mpc_plant_steps(traj) + step0
        idx = _timeline(mpc_steps, t_mpc + lr.t0_s)
        m = len(t_mpc)
        if lr.decisions:
            d = lr.decisions[:m]
            names = list(dict.fromkeys(x.situation for x in d if x.situation is not None))
            for name in names:
                _scalars(rec, f"schedule/situation/{name}", idx, np.array([x.situation == name for x in d], float))
            _scalars(rec, "schedule/row", idx, np.array([x.row for x in d], float))
            _scalars(rec, "schedule/ramp", idx, np.array([x.ramp_progress for x in d], float))
            if any(x.supervisor for x in d):  # 1 while the supervisor holds the safe row
                _scalars(rec, "schedule/supervisor/holding", idx, np.array([bool(x.supervisor) for x in d], float))
            for k, x in enumerate(d):
                if x.intervention:
                    rec.set_time("step", sequence=int(mpc_steps[k]))
                    rec.set_time("sim_time", duration=float(t_mpc[k] + lr.t0_s))
                    rec.log("schedule/supervisor",
                            rr.TextLog(f"{lr.leg.name}: {x.why}", level=rr.TextLogLevel.WARN),
                            rr.AnyValues(leg=lr.leg.name, reason=x.supervisor, row=x.row))
        elif lr.fixed_row is not None:
            _scalars(rec, "schedule/row", idx, np.full(m, float(lr.fixed_row)))
        leg_t = np.array([t_mpc[0], t_mpc[-1]]) + lr.t0_s if m else np.array([lr.t0_s, lr.t0_s])
        leg_steps = np.array([mpc_steps[0], mpc_steps[-1]]) if m else np.array([step0, step0])
        for name in (g.leg.name for g in result.legs):
            on = 1.0 if name == lr.leg.name else 0.0
            _scalars(rec, f"mission/leg/{name}", _timeline(leg_steps, leg_t), np.array([on, on]))
        _event(rec, leg_steps[0], leg_t[0], f"leg {lr.leg.name} ({lr.leg.scenario.id}): "
               f"{leg_t[0]:.1f}–{leg_t[1]:.1f} s, {lr.mode}")
        prefs = preferences.get(lr.leg.kind, {})
        for sw in lr.switches:
            k = min(sw.k, m - 1)
            pref = prefs.get(sw.to_situation)
            importance = f", importance {list(pref.importance)}" if pref is not None else ""
            rec.set_time("step", sequence=int(mpc_steps[k]))
            rec.set_time("sim_time", duration=float(sw.t_s))
            rec.log("schedule/switches",
                    rr.TextLog(f"{lr.leg.name}: {sw.why}{importance}", level=rr.TextLogLevel.INFO),
                    rr.AnyValues(leg=lr.leg.name, from_situation=sw.from_situation or "",
                                 to_situation=sw.to_situation, from_row=sw.from_row, to_row=sw.to_row))
        step0 += traj.n
