"""The parking scenario: highway-env's ``parking-v0`` lot with walls and parked cars, a Reeds-Shepp
plan (rsplan) checked against them, and the MPFC driving it gear by gear.

Planning: Reeds-Shepp paths of the rear axle (the point whose velocity is along the heading
in both gears, which the MPFC is made to track) from the start pose to the goal spot for several turning radii and
final straight ("runway") lengths, each sampled every 0.1 m and checked with a footprint of
overlapping discs against the parked cars and the walls; the cheapest collision-free one wins
(length plus a cost per cusp, no leg shorter than a minimum).
The plan is split at its cusps into forward and reverse legs. Each leg is an open reference path
(straights and arcs, as the planner made it) in its direction of travel, with a desired speed
that accelerates to the cruise speed and comes to rest at the leg's end, v_des(s) =
min(v_cruise, sqrt(2 b (l - s))).

Success is stricter than highway-env's own rule (which ignores speed and accepts ~1.4 m): the
ego must stop (|v| below ``stop_speed_mps``) within ``position_tolerance_m`` of the spot's centre
and ``heading_tolerance_rad`` of its heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.errors import StateError
from adaptive_mpc.reference import ReferencePath, Segment
from adaptive_mpc.scenario import ParkingScenario
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.world import Box, Interval, StepContext, WorldEvent
from adaptive_mpc.sim.worlds.hwenv import (
    HIGHWAY_ENV_CAR,
    EgoDriver,
    HighwayEnvWorld,
    ObservationStandIn,
    choose_traffic,
    ego_pose,
    env_config,
    make_env,
)
from adaptive_mpc.vehicle.params import VehicleParams

PLAN_STEP_M = 0.1


class PlanningError(StateError):
    """No collision-free Reeds-Shepp path among the candidates."""


@dataclass
class Leg:
    """One gear of the plan: +1 forward, -1 reverse; ``path`` runs in the direction of travel."""

    gear: int
    path: ReferencePath


class LegSpeed:
    """v_s,des(s) of a leg: cruise, then constant deceleration to rest at its end."""

    def __init__(self, cruise_mps: float, decel_mps2: float):
        self.cruise, self.decel = cruise_mps, decel_mps2
        self.length = 0.0

    def __call__(self, s: np.ndarray) -> np.ndarray:
        return np.minimum(self.cruise, np.sqrt(2.0 * self.decel * np.maximum(self.length - np.asarray(s), 0.0)))


def footprint_discs(vehicle: VehicleParams, n: int = 4) -> tuple[np.ndarray, float]:
    """Centres (offsets along the body) and radius of n discs that cover the car's rectangle."""
    half = vehicle.length_m / (2 * n)
    offsets = -vehicle.length_m / 2 + half * (2 * np.arange(n) + 1)
    return offsets, math.hypot(half, vehicle.width_m / 2)


def path_clearance(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, obstacles: list[Box],
                   vehicle: VehicleParams) -> float:
    """Smallest distance between the footprint along rear-axle poses and any obstacle (negative = overlap)."""
    offsets, radius = footprint_discs(vehicle)
    offsets = offsets + vehicle.l_r_m
    cx = x[:, None] + offsets[None, :] * np.cos(yaw)[:, None]
    cy = y[:, None] + offsets[None, :] * np.sin(yaw)[:, None]
    best = np.inf
    for box in obstacles:
        best = min(best, float(box.distance(cx, cy).min()))
    return best - radius


def rear_axle(pose: tuple[float, float, float], vehicle: VehicleParams) -> tuple[float, float, float]:
    """The rear-axle pose of a car whose centre is at ``pose``: the point Reeds-Shepp curves describe."""
    x, y, yaw = pose
    return x - vehicle.l_r_m * math.cos(yaw), y - vehicle.l_r_m * math.sin(yaw), yaw


def plan_parking(start: tuple[float, float, float], goal: tuple[float, float, float], obstacles: list[Box],
                 vehicle: VehicleParams, turn_radii_m: list[float], runways_m: list[float],
                 clearance_m: float, cusp_cost_m: float, min_leg_m: float) -> tuple[list[Leg], float]:
    """The cheapest collision-free candidate between rear-axle poses, split into legs, and its clearance.

    Cost = length + ``cusp_cost_m`` per change of gear (each is a stop and a standstill steer);
    candidates with a leg shorter than ``min_leg_m`` are dropped: a car does not creep 1 m back and
    forth where the next radius or runway avoids it.
    """
    import rsplan

    best = None
    for radius in turn_radii_m:
        for runway in runways_m:
            cand = rsplan.path(start, goal, radius, runway, PLAN_STEP_M)
            legs = legs_of(cand)
            if min(leg.path.length_m for leg in legs) < min_leg_m:
                continue
            wps = cand.waypoints()
            x = np.array([w.x for w in wps])
            y = np.array([w.y for w in wps])
            yaw = np.array([w.yaw for w in wps])
            clear = path_clearance(x, y, yaw, obstacles, vehicle)
            cost = cand.total_length + cusp_cost_m * (len(legs) - 1)
            if clear >= clearance_m and (best is None or cost < best[0]):
                best = (cost, legs, clear)
    if best is None:
        raise PlanningError(f"no Reeds-Shepp candidate keeps {clearance_m} m from the parked cars and walls "
                            f"with legs of at least {min_leg_m} m (radii {turn_radii_m}, runways {runways_m})")
    return best[1], best[2]


def legs_of(rs_path) -> list[Leg]:
    """Split a Reeds-Shepp path at its cusps into legs of reference segments in travel direction.

    A segment of rsplan is an arc (or straight) of length |length| driven in ``direction``
    (its sign of ``length`` carries no geometry: rsplan's waypoints use the magnitude). Driving in
    reverse the car moves against its heading: the travel heading is yaw + pi, and the yaw changes
    by direction * turn / R per metre travelled, which is the travelled path's curvature.
    """
    legs: list[Leg] = []
    x, y, yaw = rs_path.start_pose
    for seg in rs_path.segments:
        length = abs(float(seg.length))
        if length <= 1e-9:
            continue
        gear = int(seg.direction)
        turn = {"left": 1.0, "right": -1.0, "straight": 0.0}[seg.type]
        piece = Segment(length, gear * turn / seg.turn_radius)
        travel = yaw + (0.0 if gear == 1 else math.pi)
        if legs and legs[-1][0] == gear:
            legs[-1][4].append(piece)
        else:
            legs.append((gear, x, y, travel, [piece]))
        x, y, travel_end = ReferencePath([piece], x, y, travel, closed=False).end_pose
        yaw = travel_end - (0.0 if gear == 1 else math.pi)
    return [Leg(gear, ReferencePath(pieces, x0, y0, psi0, closed=False)) for gear, x0, y0, psi0, pieces in legs]


class GoalObservation(ObservationStandIn):
    """parking-v0's ``KinematicsGoal`` observation in numpy: the same dict of
    (x, y, vx, vy, cos_h, sin_h) / scales for the ego and its goal.

    highway-env builds it through one-row pandas DataFrames and asks for it four times per
    ``env.step()`` (observation, reward, termination, info): two thirds of a parking step's cost.
    """

    FEATURES = ("x", "y", "vx", "vy", "cos_h", "sin_h")

    def __init__(self, original):
        if tuple(original.features) != self.FEATURES or original.normalize:
            raise ValueError(f"GoalObservation stands in for KinematicsGoal with features {self.FEATURES}")
        super().__init__(original)
        self.scales = np.asarray(original.scales, dtype=float)

    def observe(self) -> dict[str, np.ndarray]:
        v = self.original.observer_vehicle
        g = v.goal
        obs = np.array([v.position[0], v.position[1], v.velocity[0], v.velocity[1],
                        v.direction[0], v.direction[1]]) / self.scales
        goal = np.array([g.position[0], g.position[1], 0.0, 0.0,
                         math.cos(g.heading), math.sin(g.heading)]) / self.scales
        return {"observation": obs, "achieved_goal": obs.copy(), "desired_goal": goal}


class ParkingWorld(HighwayEnvWorld):
    """highway-env's ``parking-v0`` configured by the scenario, with the plan of the current episode:
    a ``World`` for the closed loop that drives the plan leg by leg, each in its gear."""

    def __init__(self, scenario: ParkingScenario, vehicle: VehicleParams = HIGHWAY_ENV_CAR, render: bool = False,
                 fast_traffic: bool | None = None):
        self.scenario = scenario
        self.vehicle = vehicle
        self.clock = p = scenario.parking
        self.config = env_config(vehicle, p, p.episode_s) | {
            "vehicles_count": p.parked_vehicles,
            "add_walls": True,
            "steering_range": vehicle.delta_max_rad,
        }
        self.env = make_env("parking-v0", self.config, render, GoalObservation,
                            ("observation_type", "observation_type_parking"))
        self.fast_traffic = choose_traffic(fast_traffic)
        self.speed = LegSpeed(p.cruise_speed_mps, p.decel_mps2)
        self.steps_per_record = p.simulation_frequency_hz // p.policy_frequency_hz
        self.initial_path = None  # the plan is the episode's
        self.nominal_duration_s = p.episode_s
        self.legs: list[Leg] = []
        self.clearance_m = math.nan
        self.goal_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.events: list[WorldEvent] = []
        self.driver: EgoDriver | None = None
        self.on_frame = None
        self.leg_index = 0
        self._mpfc = None
        self._pose = np.zeros(4)
        self._s = 0.0

    @property
    def ego(self):
        return self.env.unwrapped.vehicle

    def parked(self) -> list[Box]:
        return [Box.of(v) for v in self.env.unwrapped.road.vehicles if v is not self.ego]

    def walls(self) -> list[Box]:
        """The lot's walls (the goal landmark is not solid)."""
        return [Box.of(o) for o in self.env.unwrapped.road.objects if getattr(o, "solid", True) and o is not self.ego.goal]

    def obstacles(self) -> dict[str, list[Box]]:
        """Walls and parked cars as rectangles."""
        return {"walls": self.walls(), "parked": self.parked()}

    def map_lines(self, x_range=None) -> dict[str, list[np.ndarray]]:
        """The parking spots' side lines as (2, 2) polylines (walls and cars are ``obstacles``)."""
        spots = []
        for lane in self.env.unwrapped.road.network.lanes_list():
            for side in (-0.5, 0.5):
                spots.append(np.array([lane.position(0.0, side * lane.width),
                                       lane.position(lane.length, side * lane.width)]))
        return {"spots": spots}

    def goal(self) -> Box | None:
        return Box.of(self.ego.goal)

    def traffic(self) -> list[Box]:
        return []

    # -- the World protocol ---------------------------------------------------------------------
    def reset(self, seed: int, mpfc) -> None:
        """highway-env's episode ``seed`` and the Reeds-Shepp plan into its goal spot (PlanningError:
        no plan for this seed, whatever the weights)."""
        self._reset_env(seed)
        p = self.scenario.parking
        ego, goal = self.ego, self.ego.goal
        start = rear_axle((float(ego.position[0]), float(ego.position[1]), float(ego.heading)), self.vehicle)
        self.goal_pose = (float(goal.position[0]), float(goal.position[1]), float(goal.heading))
        self.legs, self.clearance_m = plan_parking(start, rear_axle(self.goal_pose, self.vehicle), self.parked() + self.walls(),
                                                   self.vehicle,
                                                   list(p.turn_radii_m), list(p.runways_m), p.clearance_m,
                                                   p.cusp_cost_m, p.min_leg_m)
        self._drive_with(mpfc)
        mpfc.set_tracking_point(-self.vehicle.l_r_m)  # the plan is the rear axle's
        first = self.legs[0]
        self._pose = ego_pose(self.ego, first.path.start_pose[2] - (0.0 if first.gear == 1 else math.pi))
        self.leg_index = 0
        self._s = self._start_leg(0)

    def observe(self, k: int) -> StepContext:
        leg = self.legs[self.leg_index]
        dpos, _ = self.pose_error()
        status = {"leg": self.leg_index, "legs": len(self.legs), "gear": leg.gear, "goal_distance_m": dpos,
                  "leg_left_m": leg.path.length_m - self._s}
        return StepContext(k=k, t_s=k * self.driver.ts, state=self.driver.act.mpc_state(self._pose), s_m=self._s,
                           v_mps=float(self._pose[3]), v_des_mps=leg.gear * float(self.speed(np.array(self._s))),
                           status=status, mpfc=self._mpfc)

    def advance(self, k: int, res) -> Interval:
        p = self.scenario.parking
        leg = self.legs[self.leg_index]
        self._pose, self._s, interval = self.driver.interval(
            k, res, self._pose, leg.path, self._s, lambda s, g=leg.gear: g * float(self.speed(np.array(s))),
            -self.vehicle.l_r_m)
        at_rest = abs(self._pose[3]) < p.stop_speed_mps and abs(self.driver.act.a) < 0.1
        if at_rest and leg.path.length_m - self._s < p.cusp_tolerance_m:
            if self.leg_index + 1 < len(self.legs):
                self.leg_index += 1
                self._s = self._start_leg(self.leg_index)
                self._mpfc.reset(self.driver.act.mpc_state(self._pose), self._s)
                self.events.append(WorldEvent(k + 1, f"leg {self.leg_index + 1} of {len(self.legs)} "
                                                     f"({'forward' if self.legs[self.leg_index].gear == 1 else 'reverse'})"))
                return interval
            dpos, dpsi = self.pose_error()
            t = (k + 1) * self.driver.ts
            if dpos <= p.position_tolerance_m and dpsi <= p.heading_tolerance_rad:
                interval.events[Reason.OK] = (0, "")
            else:
                interval.events[Reason.POSE_ERROR] = (0, f"stopped {dpos:.2f} m and {dpsi:.3f} rad from the spot at "
                                                         f"t = {t:.1f} s (tolerance {p.position_tolerance_m} m, "
                                                         f"{p.heading_tolerance_rad} rad)")
        return interval

    def time_up(self, traj) -> tuple[Reason, str]:
        dpos, _ = self.pose_error()
        return Reason.TIMEOUT, (f"not parked after {self.scenario.parking.episode_s:g} s (leg {self.leg_index + 1} "
                                f"of {len(self.legs)}, {dpos:.2f} m from the spot)")

    def _start_leg(self, i: int) -> float:
        """Give the controller leg i (path, gear, speed profile); the tracking point's s on it."""
        leg = self.legs[i]
        self.speed.length = leg.path.length_m
        self._mpfc.set_path(leg.path)
        self._mpfc.set_gear(leg.gear)
        l_r, pose = self.vehicle.l_r_m, self._pose
        s0, _ = leg.path.project(pose[0] - l_r * math.cos(pose[2]), pose[1] - l_r * math.sin(pose[2]), 0.0)
        return float(s0)

    # -- the episode ------------------------------------------------------------------------------
    def pose_error(self) -> tuple[float, float]:
        """Position and heading error of the ego against the goal spot."""
        ego = self.ego
        dpos = math.hypot(ego.position[0] - self.goal_pose[0], ego.position[1] - self.goal_pose[1])
        dpsi = (float(ego.heading) - self.goal_pose[2] + math.pi) % (2 * math.pi) - math.pi
        return dpos, abs(dpsi)
