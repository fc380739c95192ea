"""highway-env's traffic, stepped without its repeated work: the fast traffic path of the highway and
parking worlds.

highway-env stays the traffic model: its vehicles (IDM, MOBIL, the kinematic bicycle), its lanes,
its collision rules and its random generator, called in its order. What changes is only how often
the same numbers are computed:

- ``Road.neighbour_vehicles`` scans every vehicle and object for every query (about 27 lane
  projections per call, tens of thousands of calls per episode). ``FastRoad`` projects all of them
  onto a lane once per traffic step, in numpy, keeps the ones on it sorted by their longitudinal
  coordinate and answers each query by bisection, with the scan's tie rules (the last of equal
  leaders, the first of equal followers, in the road's order).
- Each vehicle's lane-local coordinates are asked for several times per step (its closest lane,
  the lane it follows, IDM's gaps): ``RememberingLane`` computes them once per position and step.
- Each vehicle's step looks for its closest lane with a dozen numpy scalar calls per lane:
  ``FastNetwork`` evaluates ``AbstractLane.distance_with_heading`` for a straight lane in plain
  floats, the same operations in the same order, the first of equal distances winning as in
  ``np.argmin``.
- ``Road.step`` runs highway-env's polygon test for every pair of vehicles and objects; a numpy
  broad phase, highway-env's bounding circles and then the rectangles' own axes, each with a
  margin, leaves it only the pairs that can touch (a parked car's neighbours and the lot's walls
  are inside its circle at every step).
- A vehicle at rest with no acceleration, no impact and no crash (a parked car) would move by zero
  and find its lane again: its step is skipped.
- highway-env's IDM and MOBIL clip their commands with ``np.clip``, a Python-level numpy call on
  each scalar, several times per vehicle and step: ``FastIDMVehicle`` evaluates the same equations
  with comparisons instead (a clip returns one of its inputs, so the value is the same), and keeps
  numpy's own ``arcsin``, ``arctan``, ``tan`` and ``power``, whose last bits differ from ``math``'s.
- ``step_policy`` is ``AbstractEnv.step`` without the observation, reward, termination and info,
  which nothing in the closed loop reads, and without intermediate frames (a recording renders
  after each step itself).

The numbers are the plain path's, bit for bit: the projections are the same floating-point
operations as ``StraightLane.local_coordinates`` and exact for lanes along an axis (products with 0
and +-1, as in highway-v0 and parking-v0); the broad phase only drops pairs for which highway-env's
own tests find no contact, by more than a margin that covers the last bits of their arithmetic, so
the exact test decides every collision in the original order (tests/test_fast_traffic.py compares
every vehicle at every step with the plain path).

``unsupported_reason`` names what this was not checked against: a highway-env release other than
``TESTED_HIGHWAY_ENV`` (it subclasses their ``Road``, ``RoadNetwork`` and ``StraightLane`` and
relies on the order of their calls), lanes that are not straight along an axis, neighbour search
across connected lanes, recorded vehicle histories. There the worlds fall back to the plain path
with a warning rather than refuse: the results stay right, only slower.
"""

from __future__ import annotations

import bisect
import importlib.metadata
import math
import os
import warnings

import numpy as np
from highway_env import utils
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

# the highway-env releases whose Road, Vehicle and StraightLane these subclasses were checked against
TESTED_HIGHWAY_ENV = ("1.12",)
# "plain" selects highway-env's own Road.step for every world built without an explicit choice
TRAFFIC_ENV = "ADAPTIVE_MPC_TRAFFIC"
# extra reach of the broad phase: far above the rounding of a norm, far below any gap that matters
BROAD_PHASE_SLACK_M = 1e-6

_F64 = np.dtype(np.float64)
_VELOCITIES = (RoadObject.velocity, Vehicle.velocity)
_SCALARS = (float, int, np.float64)


def fast_by_default() -> bool:
    """The traffic path a world takes when not told: fast, unless ``ADAPTIVE_MPC_TRAFFIC=plain``."""
    value = os.environ.get(TRAFFIC_ENV, "fast")
    if value not in ("fast", "plain"):
        raise ValueError(f"{TRAFFIC_ENV} must be 'fast' or 'plain', not {value!r}")
    return value == "fast"


def highway_env_version() -> str:
    return importlib.metadata.version("highway-env")


def version_tested(version: str | None = None) -> bool:
    """Whether this highway-env release is one the fast path was proved identical on."""
    version = highway_env_version() if version is None else version
    return any(version == v or version.startswith(v + ".") for v in TESTED_HIGHWAY_ENV)


def unsupported_reason(env) -> str | None:
    """Why the fast path must not replace this env's road (None: it may)."""
    if not version_tested():
        tested = ", ".join(f"{v}.x" for v in TESTED_HIGHWAY_ENV)
        return f"highway-env {highway_env_version()} (the fast traffic path is tested on {tested})"
    road = env.road
    if road.neighbour_vehicles_connected_lanes:
        return "neighbour search across connected lanes"
    if road.record_history:
        return "recorded vehicle histories"
    for lane in road.network.lanes_list():
        if type(lane) not in (StraightLane, RememberingLane) or 0.0 not in lane.direction:
            return f"a lane that is not straight along an axis ({type(lane).__name__})"
    return None


class RememberingLane(StraightLane):
    """A ``StraightLane`` that keeps the local coordinates of each position asked for until the road
    forgets them (each traffic step): highway-env asks for the same vehicle's coordinates on the
    same lane several times per step."""

    _memo: dict[bytes, tuple[float, float]]

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        if type(position) is not np.ndarray or position.dtype is not _F64 or position.shape != (2,):
            return super().local_coordinates(position)
        key = position.tobytes()  # the exact value: equal bits, equal coordinates
        found = self._memo.get(key)
        if found is None:
            found = self._memo[key] = super().local_coordinates(position)
        return found


class FastNetwork(RoadNetwork):
    """A ``RoadNetwork`` of straight lanes along the axes whose closest-lane search runs in plain
    floats: (position - start) . direction is exact there (products with 0 and +-1), the heading
    term is ``wrap_to_pi`` with Python's float remainder, which rounds as numpy's."""

    _lane_constants: list[tuple]

    def _remember_lanes(self) -> None:
        """The lanes' constants in the graph's order (``get_closest_lane_index``'s order)."""
        self._lane_constants = [
            ((_from, _to, _id), *(float(v) for v in (*lane.start, *lane.direction, *lane.direction_lateral)),
             float(lane.length), float(lane.heading))
            for _from, to_dict in self.graph.items() for _to, lanes in to_dict.items() for _id, lane in enumerate(lanes)]

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None):
        """``RoadNetwork.get_closest_lane_index``: the least |r| + max(s - l, 0) + max(-s, 0) +
        |wrap(heading - lane heading)| (heading weight 1), the first of equals."""
        if heading is None or type(position) is not np.ndarray or position.shape != (2,):
            return super().get_closest_lane_index(position, heading)
        px, py = float(position[0]), float(position[1])
        h = float(heading)
        best, best_d = None, math.inf
        for index, sx, sy, d0, d1, l0, l1, length, lane_heading in self._lane_constants:
            dx, dy = px - sx, py - sy
            s = dx * d0 + dy * d1
            r = dx * l0 + dy * l1
            angle = abs(((h - lane_heading + math.pi) % (2 * math.pi)) - math.pi)
            d = abs(r) + max(s - length, 0) + max(0 - s, 0) + 1.0 * angle
            if math.isnan(d):  # np.argmin's rules, from highway-env itself
                return super().get_closest_lane_index(position, heading)
            if d < best_d:
                best, best_d = index, d
        return best if best is not None else super().get_closest_lane_index(position, heading)


class _LaneOrder:
    """The road's vehicles and solid objects projected onto one lane: every one's longitudinal
    coordinate by its position in the road's order, and the ones on the lane sorted by it."""

    __slots__ = ("keys", "members", "s")

    def __init__(self, lane: StraightLane, xy: np.ndarray, entities: list):
        # (position - start) . direction, as StraightLane.local_coordinates
        dx, dy = xy[:, 0] - lane.start[0], xy[:, 1] - lane.start[1]
        s = dx * lane.direction[0] + dy * lane.direction[1]
        lat = dx * lane.direction_lateral[0] + dy * lane.direction_lateral[1]
        # AbstractLane.on_lane with neighbour_vehicles' margin of 1 m
        on = ((np.abs(lat) <= lane.width / 2 + 1) & (-lane.VEHICLE_LENGTH <= s)
              & (s < lane.length + lane.VEHICLE_LENGTH))
        idx = np.flatnonzero(on)
        order = idx[np.argsort(s[idx], kind="stable")]  # ties keep the road's order
        self.s = s.tolist()
        self.keys = s[order].tolist()
        self.members = [entities[i] for i in order]

    def neighbours(self, vehicle, s: float):
        """(leader, follower) of ``vehicle`` at coordinate ``s``: the scan's rules, ``s <= s_v`` ahead
        (the last of equals), ``s_v < s`` behind (the first of equals); the vehicle itself never."""
        keys, members = self.keys, self.members
        n = len(keys)
        split = bisect.bisect_left(keys, s)
        front = None
        i = split
        while i < n and members[i] is vehicle:
            i += 1
        if i < n:
            j = bisect.bisect_right(keys, keys[i], lo=i) - 1
            while members[j] is vehicle:  # stops at i at the latest
                j -= 1
            front = members[j]
        rear = None
        i = split - 1
        while i >= 0 and members[i] is vehicle:
            i -= 1
        if i >= 0:
            j = bisect.bisect_left(keys, keys[i], hi=i)
            while members[j] is vehicle:
                j += 1
            rear = members[j]
        return front, rear


class FastRoad(Road):
    """highway-env's ``Road`` with the neighbour search, the lane projections and the collision
    checks of a step computed once: installed on an env's road after its reset (``install``)."""

    _orders: dict[int, _LaneOrder]
    _entities: list | None  # what neighbour_vehicles scans: the vehicles, then the solid objects
    _xy: np.ndarray
    _rows: dict[int, int]  # id of an entity -> its place in _entities
    _lanes: list[RememberingLane]

    def _forget(self) -> None:
        """Drop what the last positions gave: called when the vehicles have moved (``step``)."""
        self._orders = {}
        self._entities = None
        for lane in self._lanes:
            lane._memo = {}

    def _order(self, lane: StraightLane) -> _LaneOrder:
        found = self._orders.get(id(lane))
        if found is None:
            if self._entities is None:
                self._entities = self.vehicles + [o for o in self.objects if not isinstance(o, Landmark)]
                self._rows = {id(e): i for i, e in enumerate(self._entities)}
                self._xy = np.array([e.position for e in self._entities], dtype=float).reshape(-1, 2)
            found = self._orders[id(lane)] = _LaneOrder(lane, self._xy, self._entities)
        return found

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """``Road.neighbour_vehicles`` from the lane's sorted order (same leader, same follower)."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        order = self._order(lane)
        row = self._rows.get(id(vehicle))
        s = order.s[row] if row is not None else lane.local_coordinates(vehicle.position)[0]
        return order.neighbours(vehicle, s)

    def step(self, dt: float) -> None:
        """``Road.step``: every vehicle moves in the road's order, then the collisions in highway-env's
        pair order, each pair that the broad phase keeps through highway-env's own test."""
        for vehicle in self.vehicles:
            if not _at_rest(vehicle):
                vehicle.step(dt)
        self._forget()
        self._collide(dt)

    def _collide(self, dt: float) -> None:
        """The pairs (vehicle, later vehicle or object) that highway-env's own test may find
        touching, through that test, row by row as ``Road.step`` visits them."""
        vehicles, entities = self.vehicles, self.vehicles + self.objects
        n, m = len(vehicles), len(entities)
        if n == 0 or m < 2:
            return
        boxes = _Boxes(entities)
        d = boxes.xy[:n, None, :] - boxes.xy[None, :, :]
        dist = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
        # RoadObject._is_colliding's circle test, with the speed of the first of the pair
        half = boxes.diagonal / 2
        reach = half[:n, None] + half[None, :] + boxes.speed[:n, None] * dt + BROAD_PHASE_SLACK_M
        near = (dist <= reach) & (np.arange(m)[None, :] > np.arange(n)[:, None])
        rows, cols = np.nonzero(near)  # row-major: Road.step's order
        if len(rows):
            keep = ~boxes.apart(rows, cols, dt)
            rows, cols = rows[keep], cols[keep]
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            entities[i].handle_collisions(entities[j], dt)


class _Boxes:
    """The rectangles of the road's vehicles and objects now: centres, headings, half sizes, speeds."""

    def __init__(self, entities: list):
        self.xy = np.array([e.position for e in entities], dtype=float)
        self.heading = np.array([e.heading for e in entities], dtype=float)
        self.speed = np.array([e.speed for e in entities], dtype=float)
        self.diagonal = np.array([e.diagonal for e in entities], dtype=float)
        self.half_l = np.array([e.LENGTH for e in entities], dtype=float) / 2
        self.half_w = np.array([e.WIDTH for e in entities], dtype=float) / 2

    def apart(self, a: np.ndarray, b: np.ndarray, dt: float) -> np.ndarray:
        """For each pair (a[k], b[k]): whether highway-env's separating-axis test
        (``utils.are_polygons_intersecting``) surely finds neither an overlap nor one within ``dt``.

        That test projects both rectangles onto the axes of each, the first one's interval stretched
        by the pair's relative displacement over ``dt`` (velocity = speed along the heading); a gap
        on any axis means no contact now or then (the stretched interval holds the plain one). The
        gaps here are the same projections in closed form; a gap wider than the slack survives any
        rounding of highway-env's polygons.
        """
        c, s = np.cos(self.heading), np.sin(self.heading)
        xy, half_l, half_w = self.xy, self.half_l, self.half_w
        rel = (self.speed[a] * dt)[:, None] * np.column_stack([c[a], s[a]]) \
            - (self.speed[b] * dt)[:, None] * np.column_stack([c[b], s[b]])
        apart = np.zeros(len(a), dtype=bool)
        for owner in (a, b):
            for ux, uy in ((c[owner], s[owner]), (-s[owner], c[owner])):
                # centre and half extent of each rectangle along the axis u
                ca, cb = ux * xy[a, 0] + uy * xy[a, 1], ux * xy[b, 0] + uy * xy[b, 1]
                ea = np.abs(ux * c[a] + uy * s[a]) * half_l[a] + np.abs(uy * c[a] - ux * s[a]) * half_w[a]
                eb = np.abs(ux * c[b] + uy * s[b]) * half_l[b] + np.abs(uy * c[b] - ux * s[b]) * half_w[b]
                push = ux * rel[:, 0] + uy * rel[:, 1]
                lo_a, hi_a = ca - ea + np.minimum(push, 0.0), ca + ea + np.maximum(push, 0.0)
                gap = np.maximum(cb - eb - hi_a, lo_a - (cb + eb))
                apart |= gap > BROAD_PHASE_SLACK_M
        return apart


def _clip(x: float, low: float, high: float) -> float:
    """``np.clip`` of a scalar (NaN stays NaN): the same value, without numpy's call."""
    return low if x < low else min(x, high)


class FastIDMVehicle(IDMVehicle):
    """highway-env's ``IDMVehicle``, its hot methods with ``np.clip`` replaced by ``_clip``: every
    other operation, its operands' types and its order are those of the method it mirrors. Installed
    on an existing vehicle by swapping its class after the reset (``install``): its constructor and
    ``randomize_behavior`` have drawn from the random generator as highway-env's, and nothing here
    draws."""

    def act(self, action: dict | str | None = None) -> None:
        """``IDMVehicle.act``: MOBIL, the steering controller, then IDM on the current (and the target)
        lane."""
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = _clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                         self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(self, front_vehicle, rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front_vehicle, rear_vehicle))
        Vehicle.act(self, {"steering": steering,
                           "acceleration": _clip(acceleration, -self.ACC_MAX, self.ACC_MAX)})

    def acceleration(self, ego_vehicle: Vehicle | None, front_vehicle: Vehicle | None = None,
                     rear_vehicle: Vehicle | None = None) -> float:
        """``IDMVehicle.acceleration``: IDM's free-road term, less the gap term behind a leader."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2)
        return acceleration

    def desired_gap(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True) -> float:
        """``IDMVehicle.desired_gap``, each vehicle's direction and velocity arrays built once per pose."""
        d0 = self.DISTANCE_WANTED
        tau = self.TIME_WANTED
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        if projected:
            ego_direction, ego_velocity = _direction_velocity(ego_vehicle)
            dv = np.dot(ego_velocity - _direction_velocity(front_vehicle)[1], ego_direction)
        else:
            dv = ego_vehicle.speed - front_vehicle.speed
        return d0 + ego_vehicle.speed * tau + ego_vehicle.speed * dv / (2 * np.sqrt(ab))

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """``ControlledVehicle.steering_control``: lateral offset to heading, heading to steering."""
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_future_heading = target_lane.heading_at(lane_coords[0] + self.speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(
            _clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return float(_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))


def _direction_velocity(vehicle) -> tuple[np.ndarray, np.ndarray]:
    """``RoadObject.direction`` and ``.velocity`` (speed * direction), kept on the vehicle while its
    heading and speed are the same objects (each step assigns new ones): read, never written."""
    heading, speed = vehicle.heading, vehicle.speed
    kept = vehicle.__dict__.get("_fast_pose")
    if kept is not None and kept[0] is heading and kept[1] is speed:
        return kept[2], kept[3]
    cls = type(vehicle)
    if (cls.direction is not RoadObject.direction or cls.velocity not in _VELOCITIES
            or type(heading) not in _SCALARS or type(speed) not in _SCALARS):  # immutable values only
        return vehicle.direction, vehicle.velocity
    direction = vehicle.direction
    velocity = speed * direction
    vehicle._fast_pose = (heading, speed, direction, velocity)
    return direction, velocity


def _at_rest(vehicle) -> bool:
    """A vehicle whose ``Vehicle.step`` would add zeros: no speed, no acceleration, no impact, not
    crashed (a parked car). Its lane, found again from the same pose, would be the same."""
    return (type(vehicle).step is Vehicle.step and vehicle.speed == 0 and vehicle.impact is None
            and not vehicle.crashed and vehicle.action.get("acceleration", 0) == 0)


def install(env) -> None:
    """Give ``env`` (unwrapped, after its reset) the fast road: the same object, its class and its
    lanes' classes replaced, so every vehicle's reference to it stays valid; its IDM vehicles become
    ``FastIDMVehicle``s the same way (their state and their draws untouched)."""
    road = env.road
    lanes = road.network.lanes_list()
    for lane in lanes:
        lane.__class__ = RememberingLane
    road.__class__ = FastRoad
    road._lanes = lanes
    road.network.__class__ = FastNetwork
    road.network._remember_lanes()
    road._forget()
    for vehicle in road.vehicles:
        if type(vehicle) is IDMVehicle:
            vehicle.__class__ = FastIDMVehicle


def step_policy(env, action) -> None:
    """One policy interval of ``env`` (unwrapped): ``AbstractEnv.step`` without the observation,
    reward, termination and info, which the closed loop does not read."""
    env.time += 1 / env.config["policy_frequency"]
    env.enable_auto_render = False  # intermediate frames: the recording renders after the step
    env._simulate(action)


def warn_plain(reason: str) -> None:
    warnings.warn(f"plain highway-env traffic: the fast path does not support {reason}", RuntimeWarning,
                  stacklevel=3)
