"""The closed loop: MPFC and plant meet in a loop that reads like the experiment it runs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.control.mpfc import MPFC
from adaptive_mpc.scenario import Simulation
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.trajectory import PLANT_CHANNELS, Trajectory
from adaptive_mpc.sim.urban import UrbanWorld
from adaptive_mpc.vehicle.plant import Plant, straight_driving_state

# called before each MPC step with (mpc step index, time, controller): the place to hot-swap weights
MpcHook = Callable[[int, float, MPFC], None]


@dataclass
class RunOutcome:
    trajectory: Trajectory
    reason: Reason
    detail: str
    lap_time_s: float


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def run_lap(world: UrbanWorld, mpfc: MPFC, sim: Simulation, on_mpc_step: MpcHook | None = None) -> RunOutcome:
    """Drive one lap of the loop from a rolling start at v_des(0) until it ends or crashes."""
    dt = sim.plant_dt_s
    ts = mpfc.config.sample_time_s
    per_interval = int(round(ts / dt))
    if abs(per_interval * dt - ts) > 1e-9:
        raise ValueError(f"MPC sample time {ts} s is not a multiple of the plant step {dt} s")
    lap_nominal = world.speed.lap_time_s()
    max_steps = int(np.ceil(sim.time_limit_factor * lap_nominal / dt))
    lane, length = world.lane, world.lane.length_m

    start = lane.sample(0.0)
    plant = Plant(mpfc.vehicle, dt, per_interval, straight_driving_state(
        float(start.x), float(start.y), float(start.psi), float(world.speed(0.0))))
    mpfc.reset(_mpc_state(plant.state), 0.0)
    traj = Trajectory(max_steps + per_interval, max_steps // per_interval + 2, mpfc.config.horizon_steps)
    block = np.empty((per_interval, len(PLANT_CHANNELS)))
    s_prog, failures, k = 0.0, 0, 0

    while True:
        t = traj.n * dt
        if on_mpc_step is not None:
            on_mpc_step(k, t, mpfc)
        res = mpfc.step(_mpc_state(plant.state))
        failures = 0 if res.success else failures + 1
        traj.append_mpc(t, res.s, res.solve_time_s, res.success, res.fallback, res.status, res.predicted_states)

        xs, acc = plant.advance(res.u)
        s_proj, e_lat = lane.project(xs[:, 0], xs[:, 1], s_prog)
        block[:, 0] = t + dt * np.arange(1, per_interval + 1)
        block[:, 1:4] = xs[:, :3]
        block[:, 4] = xs[:, 3]
        block[:, 5] = world.speed(s_proj)
        block[:, 6] = e_lat
        block[:, 7] = s_proj
        block[:, 8] = acc[:, 1]
        block[:, 9] = acc[:, 0]
        block[:, 10:12] = res.u
        block[:, 12] = xs[:, 6]
        block[:, 13] = k

        events = {
            Reason.NAN_STATE: _first(~np.all(np.isfinite(xs), axis=1)),
            Reason.OFF_ROAD: _first(world.off_road(e_lat)),
            Reason.LATERAL_ERROR: _first(np.abs(e_lat) > sim.e_lat_max_m),
            Reason.OK: _first(s_proj >= length),
        }
        hits = {r: i for r, i in events.items() if i is not None}
        if hits:
            # the earliest event ends the run; on a tie a crash beats finishing
            reason = min(hits, key=lambda r: (hits[r], r == Reason.OK))
            end = hits[reason] + (reason != Reason.NAN_STATE)
            traj.append_plant(block[:end])
            detail = "" if reason == Reason.OK else _describe(reason, e_lat[hits[reason]], traj.n * dt)
            return RunOutcome(traj, reason, detail, traj.n * dt)
        traj.append_plant(block)
        s_prog = float(s_proj[-1])
        k += 1
        if failures >= sim.max_consecutive_solver_failures:
            return RunOutcome(traj, Reason.SOLVER_FAILURE,
                              f"{failures} consecutive MPC failures at t = {traj.n * dt:.2f} s ({res.status})", traj.n * dt)
        if traj.n >= max_steps:
            return RunOutcome(traj, Reason.LAP_NOT_COMPLETED,
                              f"{s_prog:.1f} of {length:.1f} m driven in the time limit of {max_steps * dt:.1f} s",
                              traj.n * dt)


def _mpc_state(x_plant: np.ndarray) -> np.ndarray:
    """Plant state -> the measured part of the MPC state (x, y, psi, v, delta, a)."""
    return x_plant[[0, 1, 2, 3, 6, 7]]


def _describe(reason: Reason, e_lat: float, t: float) -> str:
    if reason == Reason.NAN_STATE:
        return f"non-finite vehicle state at t = {t:.2f} s"
    return f"lateral error {e_lat:+.2f} m at t = {t:.2f} s"
