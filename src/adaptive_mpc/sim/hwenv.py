"""The MPFC driving a highway-env ego through ``ContinuousAction``: the pieces both worlds share.

highway-env's ego (``dynamical=False``) is a forward-Euler kinematic bicycle about its centre,
x' = v cos(psi + beta), y' = v sin(psi + beta), psi' = v sin(beta) / l_r, v' = a with
beta = atan(l_r tan(delta) / L) and l_r = L / 2, taking the acceleration a and the steering
angle delta of each action without delay. The MPFC predicts with exactly that bicycle
(``HIGHWAY_ENV_CAR``: l_f = l_r = 2.5 m) plus its actuator states, which live here on the
controller side: the steering angle integrates the commanded steering-wheel rate, the
acceleration follows its target with a first-order lag. Each action sends the mean of both over
the coming interval, so highway-env's held input moves the car as far as the prediction's ramp.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable

import numpy as np

from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.trajectory import PLANT_CHANNELS
from adaptive_mpc.vehicle.params import BMW_320I, VehicleParams

# highway-env's default vehicle: 5 m x 2 m, centre reference, steering within +-pi/4 (its
# ContinuousAction default). The plant-only fields (mass, tyres) are unused in these worlds.
HIGHWAY_ENV_CAR = dataclasses.replace(
    BMW_320I, l_f_m=2.5, l_r_m=2.5, length_m=5.0, width_m=2.0, delta_max_rad=math.pi / 4,
    delta_rate_max_radps=0.5, accel_time_constant_s=0.2, accel_max_mps2=3.0, brake_max_mps2=5.0,
)


@dataclasses.dataclass(frozen=True)
class Box:
    """An oriented rectangle: centre, heading, length (along the heading) and width."""

    x: float
    y: float
    heading: float
    length: float
    width: float

    def distance(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Euclidean distance of points to the rectangle (0 inside)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        dx, dy = px - self.x, py - self.y
        lon, lat = np.abs(dx * c + dy * s) - self.length / 2, np.abs(-dx * s + dy * c) - self.width / 2
        return np.hypot(np.maximum(lon, 0.0), np.maximum(lat, 0.0))

    def corners(self) -> np.ndarray:
        """(4, 2) corners, counter-clockwise from the front left (in x-right, y-up terms)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        lon = np.array([1.0, -1.0, -1.0, 1.0]) * self.length / 2
        lat = np.array([1.0, 1.0, -1.0, -1.0]) * self.width / 2
        return np.column_stack([self.x + lon * c - lat * s, self.y + lon * s + lat * c])

    @classmethod
    def of(cls, thing) -> Box:
        """The footprint of a highway-env vehicle or road object."""
        return cls(float(thing.position[0]), float(thing.position[1]), float(thing.heading), float(thing.LENGTH),
                   float(thing.WIDTH))



# called after each highway-env step with (MPC step index, RGB frame) when frames are rendered
FrameHook = Callable[[int, np.ndarray], None]


def quiet_pygame() -> None:
    """highway-env imports pygame, which greets on stdout: keep stdout for results."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def action_config(vehicle: VehicleParams) -> dict:
    """highway-env ``ContinuousAction`` whose [-1, 1] box maps onto the car's own limits."""
    return {
        "type": "ContinuousAction",
        "acceleration_range": [-vehicle.brake_max_mps2, vehicle.accel_max_mps2],
        "steering_range": [-vehicle.delta_max_rad, vehicle.delta_max_rad],
        "longitudinal": True,
        "lateral": True,
        "dynamical": False,
        "clip": True,
    }


def _to_unit(value: float, lo: float, hi: float) -> float:
    """Inverse of highway-env's ``lmap`` onto [lo, hi]."""
    return float(np.clip(2.0 * (value - lo) / (hi - lo) - 1.0, -1.0, 1.0))


class ControllerActuators:
    """Steering angle and acceleration states of the controller, and the action they send."""

    def __init__(self, vehicle: VehicleParams, sample_time_s: float):
        self.vehicle = vehicle
        self.ts = sample_time_s
        self.delta = 0.0
        self.a = 0.0

    def reset(self) -> None:
        self.delta = self.a = 0.0

    def mpc_state(self, pose: np.ndarray) -> np.ndarray:
        """The measured (x, y, psi, v) and the actuator states: the MPFC's (x, y, psi, v, delta, a)."""
        return np.array([pose[0], pose[1], pose[2], pose[3], self.delta, self.a])

    def advance(self, u: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Apply (a_target, steering-wheel rate) over one interval: the action for highway-env and
        the mean acceleration and steering angle it carries."""
        p, ts = self.vehicle, self.ts
        a_target = float(np.clip(u[0], -p.brake_max_mps2, p.accel_max_mps2))
        rate = float(np.clip(u[1], -p.steering_wheel_rate_max_radps, p.steering_wheel_rate_max_radps))
        delta_next = float(np.clip(self.delta + rate / p.steering_ratio * ts, -p.delta_max_rad, p.delta_max_rad))
        delta_mean = 0.5 * (self.delta + delta_next)
        tau = p.accel_time_constant_s
        decay = math.exp(-ts / tau)
        a_mean = a_target + (self.a - a_target) * tau / ts * (1.0 - decay)
        self.a = a_target + (self.a - a_target) * decay
        self.delta = delta_next
        action = np.array([_to_unit(a_mean, -p.brake_max_mps2, p.accel_max_mps2),
                           _to_unit(delta_mean, -p.delta_max_rad, p.delta_max_rad)], dtype=np.float32)
        return action, a_mean, delta_mean


class StepRecorder:
    """Rows of the trajectory at the MPC rate from highway-env's ego, accelerations from the
    measured change of speed and heading over each interval."""

    def __init__(self, traj, ts: float):
        self.traj, self.ts = traj, ts
        self._row = np.empty((1, len(PLANT_CHANNELS)))

    def record(self, k: int, t_s: float, before: np.ndarray, after: np.ndarray, v_des: float, e_lat: float,
               s_m: float, u: np.ndarray, delta: float) -> None:
        """``before``/``after``: (x, y, psi, v) at the start and the end of MPC interval k."""
        row = self._row[0]
        row[0] = t_s + self.ts
        row[1:5] = after
        row[5] = v_des
        row[6] = e_lat
        row[7] = s_m
        row[8] = 0.5 * (before[3] + after[3]) * (after[2] - before[2]) / self.ts
        row[9] = (after[3] - before[3]) / self.ts
        row[10:12] = u
        row[12] = delta
        row[13] = k
        self.traj.append_plant(self._row)


def ego_pose(ego, psi_near: float) -> np.ndarray:
    """(x, y, psi, v) of a highway-env vehicle, psi unwrapped to within pi of ``psi_near``."""
    psi = float(ego.heading)
    psi += 2 * np.pi * round((psi_near - psi) / (2 * np.pi))
    return np.array([ego.position[0], ego.position[1], psi, ego.speed], dtype=float)


class ObservationStandIn:
    """A numpy stand-in for one of highway-env's observation objects: the same space, its own
    ``observe``. highway-env builds several of its observations through pandas every step, for
    values nothing in the closed loop reads."""

    def __init__(self, original):
        self.original = original
        self._space = original.space()

    def space(self):
        return self._space


def make_env(env_id: str, config: dict, render: bool, stand_in: type[ObservationStandIn],
             attrs: tuple[str, ...] = ("observation_type",)):
    """``gym.make(env_id)`` with ``stand_in(original)`` for the observation objects ``attrs``, from
    every ``define_spaces()`` (each reset) on; RGB frames possible when ``render``."""
    quiet_pygame()
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    env = gym.make(env_id, config=config, render_mode="rgb_array" if render else None)
    u = env.unwrapped
    define = u.define_spaces

    def define_spaces() -> None:
        define()
        for name in attrs:
            setattr(u, name, stand_in(getattr(u, name)))

    u.define_spaces = define_spaces
    return env


def env_config(vehicle: VehicleParams, world, episode_s: float) -> dict:
    """The settings both worlds give highway-env: the ego's action box and the two clocks."""
    return {
        "action": action_config(vehicle),
        "duration": episode_s + 1.0,  # the episode ends here, not at highway-env's truncation
        "policy_frequency": world.policy_frequency_hz,
        "simulation_frequency": world.simulation_frequency_hz,
    }


class EgoLoop:
    """One MPC interval on a highway-env ego: solve, act, step the env, measure, record, check.

    ``interval`` returns the crash (reason, detail) every world shares — non-finite state,
    collision, lateral error, persistent solver failure — or None; the world adds its own.
    """

    def __init__(self, env, mpfc, vehicle: VehicleParams, crash, traj, on_frame: FrameHook | None):
        self.env, self.mpfc, self.crash, self.traj, self.on_frame = env, mpfc, crash, traj, on_frame
        self.ts = mpfc.config.sample_time_s
        self.act = ControllerActuators(vehicle, self.ts)
        self.rec = StepRecorder(traj, self.ts)
        self.failures = 0
        self.status = ""

    def interval(self, k: int, pose: np.ndarray, path, s_guess: float, v_des_of, track_offset_m: float = 0.0):
        """-> (new pose, s, e_lat of the tracking point on ``path``, crash or None)."""
        t = k * self.ts
        res = self.mpfc.step(self.act.mpc_state(pose))
        self.failures = 0 if res.success else self.failures + 1
        self.status = res.status
        self.traj.append_mpc(t, res.s, res.solve_time_s, res.success, res.fallback, res.status,
                             res.predicted_states)
        action, _, delta = self.act.advance(res.u)
        self.env.step(action)
        if self.on_frame is not None:
            self.on_frame(k, self.env.render())
        ego = self.env.unwrapped.vehicle
        new = ego_pose(ego, pose[2])
        px = new[0] + track_offset_m * math.cos(new[2])
        py = new[1] + track_offset_m * math.sin(new[2])
        s, e_lat = (float(v) for v in path.project(px, py, s_guess))
        self.rec.record(k, t, pose, new, v_des_of(s), e_lat, s, res.u, delta)
        when = f"at t = {t + self.ts:.1f} s"
        if not np.all(np.isfinite(new)):
            return new, s, e_lat, (Reason.NAN_STATE, f"non-finite ego state {when}")
        if ego.crashed:
            return new, s, e_lat, (Reason.COLLISION, f"collision {when} at ({new[0]:.1f}, {new[1]:.1f}) m")
        if abs(e_lat) > self.crash.e_lat_max_m:
            return new, s, e_lat, (Reason.LATERAL_ERROR, f"lateral error {e_lat:+.2f} m {when}")
        if self.failures >= self.crash.max_consecutive_solver_failures:
            return new, s, e_lat, (Reason.SOLVER_FAILURE,
                                   f"{self.failures} consecutive MPC failures {when} ({res.status})")
        return new, s, e_lat, None
