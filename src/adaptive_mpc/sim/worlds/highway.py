"""The highway scenario: highway-env's multi-lane road with seeded IDM/MOBIL traffic, the MPFC
driving the ego, and a small rule-based behaviour layer above it.

The behaviour layer, evaluated at every MPC step:

- desired speed: the set speed, capped by a time-gap rule to the leader in the ego's lane,
  v_des = v_lead + (gap - d_0 - T v) / tau_gap (constant-time-gap following);
- overtaking: when a leader is near and an adjacent lane lets the ego drive faster by a margin
  (the same rule applied to that lane's leader), change to it if its gaps are safe: ahead at
  least d_0 + T_lc v, behind as much for the follower plus what it closes during the change;
  the transition is a smooth S-shaped path of two opposite arcs.

The reference is the ego lane's centre line, parametrized by x (highway-v0 lanes are straight
along x); a lane change replaces it by the same line up to the start of the manoeuvre, the
S-curve and the target lane's centre line, so the MPFC's arc length s stays valid across it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.reference import ReferencePath, Segment
from adaptive_mpc.scenario import HighwayScenario
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.world import Box, Interval, StepContext, WorldEvent
from adaptive_mpc.sim.worlds.hwenv import (
    HIGHWAY_ENV_CAR,
    EgoDriver,
    HighwayEnvWorld,
    ObservationStandIn,
    choose_traffic,
    clip_scalar,
    ego_pose,
    env_config,
    make_env,
)
from adaptive_mpc.vehicle.params import VehicleParams

PATH_LENGTH_M = 20000.0  # longer than any episode drives
PATH_BACK_M = 30.0  # the path starts this far behind the ego: projections never fall before s = 0


@dataclass
class LaneChange:
    from_lane: int
    to_lane: int
    start_s: float
    end_s: float


def s_curve(d_m: float, length_m: float) -> list[Segment]:
    """Two opposite arcs that move a path sideways by ``d_m`` over ``length_m`` along it.

    Each arc turns by phi = 2 atan(d / X) with radius R = X / (2 sin phi), X = length_m: lateral
    2 R (1 - cos phi) = d, longitudinal 2 R sin phi = X, heading continuous.
    """
    phi = 2.0 * math.atan(abs(d_m) / length_m)
    radius = length_m / (2.0 * math.sin(phi))
    kappa = math.copysign(1.0 / radius, d_m)
    return [Segment(radius * phi, kappa), Segment(radius * phi, -kappa)]


class SpeedCommand:
    """v_s,des for the MPFC: one value per MPC step, set by the behaviour layer."""

    def __init__(self, v_mps: float):
        self.v_mps = v_mps

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return np.full(np.shape(s), self.v_mps)


class EgoObservation(ObservationStandIn):
    """highway-env's ``Kinematics`` observation of the ego alone (presence, x, y, vx, vy), unnormalized,
    in numpy. highway-env builds it per ``env.step()`` through pandas and a neighbour search (a third
    of a highway step's cost, for an observation nothing here reads), and with ``vehicles_count = 1``
    returns more rows than its own space."""

    def __init__(self, original):
        if list(original.features) != ["presence", "x", "y", "vx", "vy"] or original.vehicles_count != 1:
            raise ValueError("EgoObservation stands in for Kinematics with vehicles_count = 1 and default features")
        super().__init__(original)

    def observe(self) -> np.ndarray:
        v = self.original.observer_vehicle
        return np.array([[1.0, v.position[0], v.position[1], v.velocity[0], v.velocity[1]]],
                        dtype=self._space.dtype)


class HighwayWorld(HighwayEnvWorld):
    """highway-env's ``highway-v0`` configured by the scenario, plus the ego's reference and behaviour:
    a ``World`` for the closed loop (one plant row per MPC interval, highway-env's clock)."""

    def __init__(self, scenario: HighwayScenario, vehicle: VehicleParams = HIGHWAY_ENV_CAR, render: bool = False,
                 fast_traffic: bool | None = None):
        self.scenario = scenario
        self.vehicle = vehicle
        self.clock = h = scenario.highway
        self.config = env_config(vehicle, h, h.episode_s) | {
            # nothing reads highway-env's observation: the ego's own row, unnormalized (EgoObservation)
            "observation": {"type": "Kinematics", "vehicles_count": 1, "normalize": False, "clip": False},
            "lanes_count": h.lanes,
            "vehicles_count": h.vehicles,
            "vehicles_density": h.vehicles_density,
            "initial_lane_id": h.initial_lane,
            "ego_spacing": 2,
            "offroad_terminal": False,
        }
        self.env = make_env("highway-v0", self.config, render, EgoObservation)
        self.fast_traffic = choose_traffic(fast_traffic)
        self.speed = SpeedCommand(h.set_speed_mps)
        self.steps_per_record = h.simulation_frequency_hz // h.policy_frequency_hz
        self.initial_path = None  # the ego's lane is the episode's
        self.nominal_duration_s = h.episode_s
        self.lane = 0
        self.change: LaneChange | None = None
        self.lane_changes: list[LaneChange] = []
        self._x_origin = 0.0
        self._segments: list[Segment] = []
        self._cooldown_until_s = 0.0
        self.path: ReferencePath | None = None
        self.events: list[WorldEvent] = []
        self.leader: tuple[float, float] | None = None  # (gap, speed) of the leader in the ego's lane
        self.driver: EgoDriver | None = None
        self.on_frame = None
        self._mpfc = None
        self._pose = np.zeros(4)
        self._s = 0.0

    @property
    def road(self):
        return self.env.unwrapped.road

    @property
    def ego(self):
        return self.env.unwrapped.vehicle

    def traffic(self) -> list[Box]:
        """Footprints of the other vehicles now."""
        return [Box.of(v) for v in self.road.vehicles if v is not self.ego]

    def obstacles(self) -> dict[str, list[Box]]:
        return {}

    def goal(self) -> Box | None:
        return None

    def map_lines(self, x_range: tuple[float, float]) -> dict[str, list[np.ndarray]]:
        """Road edges and lane markings between two x positions, as (2, 2) polylines."""
        lines: dict[str, list[np.ndarray]] = {"edges": [], "lane_lines": []}
        for lane in self.road.network.lanes_list():
            s = np.clip(np.array(x_range) - lane.start[0], 0.0, lane.length)
            for side, kind in zip((-0.5, 0.5), lane.line_types, strict=True):
                if kind:  # highway-env LineType: 0 none, 1 striped, 2 and 3 continuous
                    pts = np.array([lane.position(float(si), side * lane.width) for si in s])
                    lines["lane_lines" if kind == 1 else "edges"].append(pts)
        return lines

    def lane_y(self, lane: int) -> float:
        return float(self.road.network.get_lane(("0", "1", lane)).position(0.0, 0.0)[1])

    # -- the World protocol ---------------------------------------------------------------------
    def reset(self, seed: int, mpfc) -> None:
        """highway-env's episode ``seed`` with the scenario's traffic speeds, the ego on its lane."""
        self._reset_env(seed)
        self._spread_traffic_speeds()
        self.lane = self.ego.lane_index[2]
        self._x_origin = float(self.ego.position[0]) - PATH_BACK_M
        self._segments = [Segment(PATH_LENGTH_M)]
        self.change = None
        self.lane_changes = []  # before the path: it starts in the first lane change's lane
        self.path = self._build_path()
        self._cooldown_until_s = 0.0
        self.leader = None
        self.speed.v_mps = self.scenario.highway.set_speed_mps
        self._drive_with(mpfc)
        mpfc.set_gear(1)
        mpfc.set_tracking_point(0.0)
        mpfc.set_path(self.path)
        self._pose = ego_pose(self.ego, 0.0)
        self._s = float(self.path.project(self._pose[0], self._pose[1], self.s_of(self._pose[0]))[0])

    def observe(self, k: int) -> StepContext:
        t = k * self.driver.ts
        if self.update(self._s, t):
            self._mpfc.set_path(self.path)
            c = self.change
            self.leader = self._gap_ahead(self.lane)  # the leader in the target lane
            self.events.append(WorldEvent(k, f"lane change {c.from_lane} → {c.to_lane}"))
        v = float(self._pose[3])
        ahead = self.leader
        phase = (min(max((self._s - self.change.start_s) / (self.change.end_s - self.change.start_s), 0.0), 1.0)
                 if self.change is not None else 0.0)
        status = {"lane": self.lane, "lane_change": self.change is not None, "lane_change_phase": phase,
                  "time_gap_s": ahead[0] / v if ahead is not None and v > 0.1 else math.inf}
        return StepContext(k=k, t_s=t, state=self.driver.act.mpc_state(self._pose), s_m=self._s, v_mps=v,
                           v_des_mps=self.speed.v_mps, status=status, mpfc=self._mpfc)

    def advance(self, k: int, res) -> Interval:
        self._pose, self._s, interval = self.driver.interval(k, res, self._pose, self.path, self._s,
                                                             lambda _s: self.speed.v_mps)
        if not self.ego.on_road:
            interval.events[Reason.OFF_ROAD] = (0, f"off the road at t = {(k + 1) * self.driver.ts:.1f} s")
        return interval

    def time_up(self, traj) -> tuple[Reason, str]:
        h = self.scenario.highway
        driven = float(traj["s_m"][-1] - traj.mpc_signal("s_path_m")[0]) if traj.n else 0.0
        needed = h.min_mean_speed_mps * h.episode_s
        if driven < needed:
            return Reason.TIMEOUT, (f"{driven:.0f} m driven in {h.episode_s:g} s, less than the {needed:.0f} m of "
                                    f"{h.min_mean_speed_mps:g} m/s")
        return Reason.OK, ""

    # -- the episode and the behaviour layer --------------------------------------------------------

    def _spread_traffic_speeds(self) -> None:
        """Give each IDM vehicle a desired speed from the scenario's range (highway-env's own start
        speeds, 70-80 % of the limit, soon settle into one platoon speed), drawn from the env's seeded
        generator, so that slow and fast lanes exist and overtaking pays."""
        lo, hi = self.scenario.highway.traffic_speed_mps
        rng = self.env.unwrapped.np_random
        for v in self.road.vehicles:
            if v is not self.ego:
                v.target_speed = float(rng.uniform(lo, hi))
                v.speed = min(float(v.speed), v.target_speed)

    def _build_path(self) -> ReferencePath:
        y0 = self.lane_y(self.lane_changes[0].from_lane if self.lane_changes else self.lane)
        return ReferencePath(self._segments, self._x_origin, y0, 0.0, closed=False)

    def s_of(self, x: float) -> float:
        return x - self._x_origin

    def _gap_ahead(self, lane: int):
        """(gap to the leader in ``lane``, leader speed) or None without a leader."""
        front, _ = self.road.neighbour_vehicles(self.ego, ("0", "1", lane))
        if front is None:
            return None
        return float(front.position[0] - self.ego.position[0]) - self.vehicle.length_m, float(front.speed)

    def _achievable_speed(self, lane: int, v: float) -> float:
        """The time-gap rule's speed in ``lane``."""
        return self._speed_behind(self._gap_ahead(lane), v)

    def _speed_behind(self, ahead: tuple[float, float] | None, v: float) -> float:
        """v_lead + (gap - d_0 - T v) / tau_gap for a leader ``ahead`` = (gap, v_lead), capped by the set speed."""
        b = self.scenario.behaviour
        v_set = self.scenario.highway.set_speed_mps
        if ahead is None:
            return v_set
        gap, v_lead = ahead
        return float(clip_scalar(v_lead + (gap - b.standstill_gap_m - b.time_gap_s * v) / b.gap_time_constant_s, 0.0,
                                 v_set))

    def update(self, s_ego: float, t_s: float) -> bool:
        """Set v_des and decide on lane changes at path position ``s_ego``; True when the path changed."""
        b = self.scenario.behaviour
        v = max(float(self.ego.speed), 0.0)
        if self.change is not None and s_ego >= self.change.end_s:
            self.change = None
            self._cooldown_until_s = t_s + b.lane_change_cooldown_s
        ahead = self.leader = self._gap_ahead(self.lane)
        here = self._speed_behind(ahead, v)
        self.speed.v_mps = here
        if self.change is not None or t_s < self._cooldown_until_s:
            return False
        if ahead is None or ahead[0] > b.overtake_lookahead_m:
            return False
        options = [(self._achievable_speed(lane, v), lane) for lane in (self.lane - 1, self.lane + 1)
                   if 0 <= lane < self.scenario.highway.lanes and self._lane_safe(lane, v)]
        best = max(options, default=None)
        if best is not None and best[0] >= here + b.overtake_speed_margin_mps:
            self._start_change(best[1], s_ego, v)
            return True
        return False

    def _lane_safe(self, lane: int, v: float) -> bool:
        """Gaps ahead and behind in ``lane`` are safe for a change: the one ahead at least
        d_0 + T_lc v, the one behind as large plus what the follower closes during the change."""
        b = self.scenario.behaviour
        ego = self.ego
        front, rear = self.road.neighbour_vehicles(ego, ("0", "1", lane))
        length = self.vehicle.length_m
        if front is not None:
            gap = float(front.position[0] - ego.position[0]) - length
            if gap < b.standstill_gap_m + b.lane_change_time_gap_s * v:
                return False
        if rear is not None:
            gap = float(ego.position[0] - rear.position[0]) - length
            closing = max(float(rear.speed) - v, 0.0)
            if gap < b.standstill_gap_m + b.lane_change_time_gap_s * float(rear.speed) + closing * b.lane_change_s:
                return False
        return True

    def _start_change(self, target: int, s_ego: float, v: float) -> None:
        b = self.scenario.behaviour
        length = max(v, 5.0) * b.lane_change_s
        start = s_ego + b.lane_change_delay_s * max(v, 5.0)
        kept = _truncate(self._segments, start)
        tail = PATH_LENGTH_M
        self._segments = kept + s_curve(self.lane_y(target) - self.lane_y(self.lane), length) + [Segment(tail)]
        change = LaneChange(self.lane, target, start, start + length)
        self.lane_changes.append(change)
        self.change = change
        self.lane = target
        self.path = self._build_path()


def _truncate(segments: list[Segment], s: float) -> list[Segment]:
    """The segments up to arc length ``s`` (the last one cut there)."""
    out, acc = [], 0.0
    for seg in segments:
        if acc + seg.length_m >= s:
            if s - acc > 1e-6:
                out.append(Segment(s - acc, seg.kappa_per_m))
            return out
        out.append(seg)
        acc += seg.length_m
    return out
