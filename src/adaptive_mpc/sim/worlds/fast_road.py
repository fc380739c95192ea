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
  the lane it follows, IDM's gaps): the neighbour search reuses the step's projections, and
  ``AxisLane`` computes the others in plain floats, exact for a lane along an axis.
- Each vehicle's step looks for its closest lane with a dozen numpy scalar calls per lane:
  ``FastNetwork`` evaluates ``AbstractLane.distance_with_heading`` for a straight lane in plain
  floats, the same operations in the same order, the first of equal distances winning as in
  ``np.argmin``.
- ``Road.step`` runs highway-env's polygon test for every pair of vehicles and objects; a numpy
  broad phase over all pairs (highway-env's bounding circles), then the rectangles' own axes for
  the few pairs left, each with a margin, leaves it only the pairs that can touch (a parked car's
  neighbours and the lot's walls are inside its circle at every step).
- A vehicle at rest with no acceleration, no impact and no crash (a parked car) would move by zero
  and find its lane again: its step is skipped.
- highway-env's IDM vehicles do their scalar arithmetic through numpy calls, tens per vehicle and
  step: ``install`` makes them ``fast_vehicle.FastIDMVehicle``s, the same equations in plain floats
  with ``math``, whose transcendental functions differ from numpy's in the last bit of some
  results: the one place where the fast path's numbers are not the plain path's bit for bit.
- ``step_policy`` is ``AbstractEnv.step`` without the observation, reward, termination and info,
  which nothing in the closed loop reads, and without intermediate frames (a recording renders
  after each step itself).

Everything else is the plain path's bit for bit: the projections are exact for lanes along an
axis (products with 0 and +-1, as in highway-v0 and parking-v0); the broad phase only drops pairs
for which highway-env's own tests find no contact, by more than a margin that covers the last bits
of their arithmetic, so the exact test decides every collision in the original order. The IDM
vehicles' last bits stay last bits (``fast_vehicle``).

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
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from adaptive_mpc.sim.worlds.fast_vehicle import FastIDMVehicle

# the highway-env releases whose Road, Vehicle and StraightLane these subclasses were checked against
TESTED_HIGHWAY_ENV = ("1.12",)
# "plain" selects highway-env's own Road.step for every world built without an explicit choice
TRAFFIC_ENV = "ADAPTIVE_MPC_TRAFFIC"
# extra reach of the broad phase: far above the rounding of a norm, far below any gap that matters
BROAD_PHASE_SLACK_M = 1e-6

_F64 = np.dtype(np.float64)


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
        if type(lane) not in (StraightLane, AxisLane) or 0.0 not in lane.direction:
            return f"a lane that is not straight along an axis ({type(lane).__name__})"
    return None


class AxisLane(StraightLane):
    """A ``StraightLane`` along an axis whose local coordinates are computed in plain floats:
    (position - start) . direction with direction components 0 and +-1 takes only exact products
    and sums with zero, so the value is ``StraightLane.local_coordinates``' in any order of
    operations, without its array subtraction and two ``np.dot`` calls (highway-env asks for them
    several times per vehicle and step)."""

    _axes: tuple[float, float, float, float, float, float]

    def _remember_axes(self) -> None:
        self._axes = tuple(float(v) for v in (*self.start, *self.direction, *self.direction_lateral))

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        if type(position) is not np.ndarray or position.dtype is not _F64 or position.shape != (2,):
            return super().local_coordinates(position)
        x, y = position.tolist()
        sx, sy, d0, d1, l0, l1 = self._axes
        dx, dy = x - sx, y - sy
        return dx * d0 + dy * d1, dx * l0 + dy * l1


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
            # max(s - length, 0) and max(0 - s, 0), as comparisons: s - length > 0 exactly when s > length
            d = abs(r) + (s - length if s > length else 0) + (0 - s if s < 0 else 0) + 1.0 * angle
            if d != d:  # NaN: np.argmin's rules, from highway-env itself
                return super().get_closest_lane_index(position, heading)
            if d < best_d:
                best, best_d = index, d
        return best if best is not None else super().get_closest_lane_index(position, heading)


class _LaneOrder:
    """The road's vehicles and solid objects projected onto one lane: every one's longitudinal
    coordinate by its position in the road's order (``s``), and the ones on the lane sorted by it."""

    __slots__ = ("keys", "members", "s")

    def __init__(self, s: list[float], on: list[bool], entities: list):
        order = [i for i, inside in enumerate(on) if inside]
        order.sort(key=s.__getitem__)  # a stable sort: ties keep the road's order
        self.s = s
        self.keys = [s[i] for i in order]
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
    _rows: dict[int, int]  # id of an entity -> its place in _entities
    _lane_rows: dict[int, int]  # id of a lane -> its row in the lane arrays
    _lane_axes: np.ndarray  # per lane: start x, y, direction x, y, lateral direction x, y
    _lane_bounds: np.ndarray  # per lane: half width + 1 m, -vehicle length, length + vehicle length
    _s: list[list[float]]  # per lane, per entity: the longitudinal coordinate
    _on: list[list[bool]]  # per lane, per entity: on the lane within neighbour_vehicles' margins

    def _remember_lanes(self, lanes: list[StraightLane]) -> None:
        self._lane_rows = {id(lane): k for k, lane in enumerate(lanes)}
        self._lane_axes = np.array([[*lane.start, *lane.direction, *lane.direction_lateral] for lane in lanes],
                                   dtype=float).reshape(-1, 6)
        self._lane_bounds = np.array([[lane.width / 2 + 1, -lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH]
                                      for lane in lanes], dtype=float).reshape(-1, 3)

    def _forget(self) -> None:
        """Drop what the last positions gave: called when the vehicles have moved (``step``)."""
        self._orders = {}
        self._entities = None

    def _project(self) -> None:
        """Every entity onto every lane, in one pass: (position - start) . direction as
        ``StraightLane.local_coordinates``, and ``AbstractLane.on_lane`` with neighbour_vehicles'
        margin of 1 m."""
        self._entities = self.vehicles + [o for o in self.objects if not isinstance(o, Landmark)]
        self._rows = {id(e): i for i, e in enumerate(self._entities)}
        xy = np.array([e.position for e in self._entities], dtype=float).reshape(-1, 2)
        axes, bounds = self._lane_axes, self._lane_bounds
        dx, dy = xy[None, :, 0] - axes[:, 0:1], xy[None, :, 1] - axes[:, 1:2]
        s = dx * axes[:, 2:3] + dy * axes[:, 3:4]
        lat = dx * axes[:, 4:5] + dy * axes[:, 5:6]
        on = (np.abs(lat) <= bounds[:, 0:1]) & (bounds[:, 1:2] <= s) & (s < bounds[:, 2:3])
        self._s, self._on = s.tolist(), on.tolist()

    def _order(self, lane: StraightLane) -> _LaneOrder | None:
        """The lane's order this step (None: not a lane of the network as installed)."""
        found = self._orders.get(id(lane))
        if found is None:
            k = self._lane_rows.get(id(lane))
            if k is None:
                return None
            if self._entities is None:
                self._project()
            found = self._orders[id(lane)] = _LaneOrder(self._s[k], self._on[k], self._entities)
        return found

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """``Road.neighbour_vehicles`` from the lane's sorted order (same leader, same follower)."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        order = self._order(lane)
        if order is None:
            return super().neighbour_vehicles(vehicle, lane_index)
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
        for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
            if not boxes.apart_pair(i, j, dt):
                entities[i].handle_collisions(entities[j], dt)


class _Boxes:
    """The road's vehicles and objects now: centres, speeds and bounding circles as arrays for the
    circle test of all pairs; each one's rectangle, built when a pair that survived it asks."""

    def __init__(self, entities: list):
        self.entities = entities
        self.xy = np.array([e.position for e in entities], dtype=float).reshape(-1, 2)
        self.speed = np.array([e.speed for e in entities], dtype=float)
        self.diagonal = np.array([e.diagonal for e in entities], dtype=float)
        self._rects: dict[int, tuple[float, ...]] = {}

    def _rect(self, i: int) -> tuple[float, ...]:
        """(x, y, cos heading, sin heading, half length, half width, speed) of entity ``i``."""
        found = self._rects.get(i)
        if found is None:
            e = self.entities[i]
            h = float(e.heading)
            found = self._rects[i] = (float(e.position[0]), float(e.position[1]), math.cos(h), math.sin(h),
                                      e.LENGTH / 2, e.WIDTH / 2, float(e.speed))
        return found

    def apart_pair(self, i: int, j: int, dt: float) -> bool:
        """Whether highway-env's separating-axis test (``utils.are_polygons_intersecting``) surely
        finds neither an overlap of the rectangles ``i`` and ``j`` nor one within ``dt``.

        That test projects both rectangles onto the axes of each, the first one's interval stretched
        by the pair's relative displacement over ``dt`` (velocity = speed along the heading); a gap
        on any axis means no contact now or then (the stretched interval holds the plain one). The
        gaps here are the same projections in closed form, in plain floats; a gap wider than the
        slack survives any rounding of highway-env's polygons (and of ``math``'s cos and sin against
        numpy's).
        """
        ax, ay, ac, as_, al, aw, av = self._rect(i)
        bx, by, bc, bs, bl, bw, bv = self._rect(j)
        rx, ry = av * dt * ac - bv * dt * bc, av * dt * as_ - bv * dt * bs
        for ux, uy in ((ac, as_), (-as_, ac), (bc, bs), (-bs, bc)):
            ca, cb = ux * ax + uy * ay, ux * bx + uy * by
            ea = abs(ux * ac + uy * as_) * al + abs(uy * ac - ux * as_) * aw
            eb = abs(ux * bc + uy * bs) * bl + abs(uy * bc - ux * bs) * bw
            push = ux * rx + uy * ry
            hi_a = ca + ea + (push if push > 0.0 else 0.0)
            lo_a = ca - ea + (push if push < 0.0 else 0.0)
            if cb - eb - hi_a > BROAD_PHASE_SLACK_M or lo_a - (cb + eb) > BROAD_PHASE_SLACK_M:
                return True
        return False

    def apart(self, a: np.ndarray, b: np.ndarray, dt: float) -> np.ndarray:
        """``apart_pair`` of each pair (a[k], b[k])."""
        return np.array([self.apart_pair(i, j, dt) for i, j in zip(a.tolist(), b.tolist(), strict=True)],
                        dtype=bool)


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
        lane.__class__ = AxisLane
        lane._remember_axes()
    road.__class__ = FastRoad
    road._remember_lanes(lanes)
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
