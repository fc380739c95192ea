"""The fast traffic path (``sim.worlds.fast_road``) against highway-env's own ``env.step``: the same
episode, vehicle for vehicle and step for step.

Every traffic step records each vehicle's position, heading, speed, lane, target lane and crash
flag (on the fast path highway-v0's IDM vehicles are ``FastIDMVehicle``s); the fast and the plain
path must agree on all of them (the discrete ones exactly, the continuous ones to 1e-9: they
differ in the last bits that ``math`` and numpy round differently) and on the closed loop's
trajectory and ending.
The default suite drives a few seconds of 2 seeds per world, and an ego at full throttle into the
traffic, a parked car or a wall (the closed loop's episodes have no collision); ``-m slow`` drives
whole episodes of 10 seeds with the default θ and two calibrated rows.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import make_simulation
from tests.conftest import ROOT, highway_env_kinds

TOL = 1e-9
#: seeds whose first seconds at full throttle end in a crash (into the traffic, a parked car, a wall)
COLLISION_SEEDS = {"highway": (0, 2), "parking": (0, 3)}


def snapshot(road) -> dict:
    """Every vehicle's state on ``road`` now."""
    vehicles = road.vehicles
    return {
        "xy": np.array([v.position for v in vehicles]),
        "heading": np.array([v.heading for v in vehicles], dtype=float),
        "speed": np.array([v.speed for v in vehicles], dtype=float),
        "lane": [v.lane_index for v in vehicles],
        "target": [getattr(v, "target_lane_index", None) for v in vehicles],
        "crashed": [bool(v.crashed) for v in vehicles],
    }


def assert_same_steps(steps_f: list[dict], steps_p: list[dict]) -> float:
    """The discrete states equal at every step; the largest difference of the continuous ones."""
    assert len(steps_f) == len(steps_p) > 1
    worst = 0.0
    for k, (a, b) in enumerate(zip(steps_f, steps_p, strict=True)):
        for key in ("lane", "target", "crashed"):
            assert a[key] == b[key], f"{key} differs at traffic step {k}"
        for key in ("xy", "heading", "speed"):
            worst = max(worst, float(np.max(np.abs(a[key] - b[key]), initial=0.0)))
    return worst


class TrafficRecorder:
    """A closed-loop hook that, from the first MPC step of an episode on, records every vehicle of
    the env's road after every traffic step (wrapping that road's ``step``)."""

    def __init__(self, world):
        self.world = world
        self.steps: list[dict] = []

    def snapshot(self) -> dict:
        return snapshot(self.world.env.unwrapped.road)

    def __call__(self, ctx) -> None:
        if ctx.k != 0:
            return
        road = self.world.env.unwrapped.road
        step = road.step

        def recorded(dt: float) -> None:
            step(dt)
            self.steps.append(self.snapshot())

        road.step = recorded
        self.steps = [self.snapshot()]


def drive(sim, seed: int, theta) -> tuple:
    """(outcome, recorded traffic steps, the world's lane changes) of one episode."""
    sim.seed = seed
    recorder = TrafficRecorder(sim.world)
    out = sim.run(theta, hooks=[recorder])
    return out, recorder.steps, list(getattr(sim.world, "lane_changes", []))


def max_difference(fast: tuple, plain: tuple) -> float:
    """The largest difference of any continuous value; asserts the discrete ones are equal."""
    (out_f, steps_f, changes_f), (out_p, steps_p, changes_p) = fast, plain
    assert (out_f.reason, out_f.detail) == (out_p.reason, out_p.detail)
    assert changes_f == changes_p
    worst = assert_same_steps(steps_f, steps_p)
    ta, tb = out_f.trajectory, out_p.trajectory
    assert ta.n == tb.n
    worst = max(worst, float(np.nanmax(np.abs(ta.plant[: ta.n] - tb.plant[: tb.n]))))
    return worst


def short(kind: str, seconds: float):
    sc = load_scenario(kind)[0]
    return sc.model_copy(update={kind: getattr(sc, kind).model_copy(update={"episode_s": seconds})})


def pair(scenario) -> tuple:
    fast, plain = make_simulation(scenario), make_simulation(scenario)
    plain.world.fast_traffic = False
    return fast, plain


def calibrated_thetas(kind: str) -> list[list[float]]:
    """Two rows of the shipped calibration table, first and last."""
    rows = json.loads((ROOT / "calibration" / f"{kind}.json").read_text())["rows"]
    return [rows[0]["theta"], rows[-1]["theta"]]


def test_fast_path_is_the_default_and_installed():
    fast, plain = pair(short("highway", 0.3))
    assert fast.world.fast_traffic and not plain.world.fast_traffic
    fast.run(fast.default_theta)
    plain.run(plain.default_theta)
    assert type(fast.world.env.unwrapped.road).__name__ == "FastRoad"
    assert type(plain.world.env.unwrapped.road).__name__ == "Road"
    # highway-v0's traffic: IDMVehicle, each one a FastIDMVehicle on the fast path
    kinds = [{type(v).__name__ for v in sim.world.env.unwrapped.road.vehicles[1:]} for sim in (fast, plain)]
    assert kinds == [{"FastIDMVehicle"}, {"IDMVehicle"}]


def test_environment_variable_selects_the_plain_path(monkeypatch):
    monkeypatch.setenv("ADAPTIVE_MPC_TRAFFIC", "plain")
    assert not make_simulation(short("highway", 0.3)).world.fast_traffic
    monkeypatch.setenv("ADAPTIVE_MPC_TRAFFIC", "quick")
    with pytest.raises(ValueError, match="ADAPTIVE_MPC_TRAFFIC"):
        make_simulation(short("highway", 0.3))


def test_other_highway_env_versions_take_the_plain_path_with_a_warning(monkeypatch):
    from adaptive_mpc.sim.worlds import fast_road

    assert fast_road.version_tested("1.12.2") and not fast_road.version_tested("1.13.0")
    assert not fast_road.version_tested("1.120")
    monkeypatch.setattr(fast_road, "highway_env_version", lambda: "1.13.0")
    sim = make_simulation(short("highway", 0.3))
    with pytest.warns(RuntimeWarning, match="highway-env 1.13.0"):
        sim.run(sim.default_theta)
    assert type(sim.world.env.unwrapped.road).__name__ == "Road"


@pytest.mark.parametrize("kind", highway_env_kinds())
def test_short_episodes_match_the_plain_path(kind):
    fast, plain = pair(short(kind, 6.0))
    for seed in (1, 2):
        assert max_difference(drive(fast, seed, fast.default_theta), drive(plain, seed, plain.default_theta)) <= TOL


@pytest.mark.parametrize("kind, seed", [(kind, seed) for kind in highway_env_kinds()
                                        for seed in COLLISION_SEEDS.get(kind, (0, 1))])
def test_collisions_match_the_plain_path(kind, seed):
    """The ego at full throttle, straight on: it runs into the traffic ahead, a parked car or a
    wall, and the impacts and crashes of every vehicle follow highway-env's own step."""
    from adaptive_mpc.sim.worlds.fast_road import step_policy

    fast, plain = pair(short(kind, 0.3))
    runs = []
    for sim in (fast, plain):
        world = sim.world
        world._reset_env(seed)
        env = world.env.unwrapped
        steps = [snapshot(env.road)]
        for _ in range(80):
            if world._fast_now:
                step_policy(env, np.array([1.0, 0.0], dtype=np.float32))
            else:
                world.env.step(np.array([1.0, 0.0], dtype=np.float32))
            steps.append(snapshot(env.road))
        runs.append(steps)
    assert fast.world._fast_now and not plain.world._fast_now
    assert any(runs[1][-1]["crashed"])
    assert assert_same_steps(*runs) <= TOL


def test_neighbours_match_the_scan_on_a_dense_road():
    """Every vehicle's leader and follower on every lane, fast against ``Road.neighbour_vehicles``,
    over a few traffic steps of a crowded road."""
    from highway_env.road.road import Road

    sim = make_simulation(short("highway", 0.3))
    sim.run(sim.default_theta)
    env = sim.world.env.unwrapped
    road = env.road
    for _ in range(20):
        road.act()
        road.step(0.1)
        for v in road.vehicles:
            for lane in road.network.all_side_lanes(v.lane_index):
                assert road.neighbour_vehicles(v, lane) == Road.neighbour_vehicles(road, v, lane)


def planned_seeds(sim, count: int) -> list[int]:
    """The first ``count`` seeds whose episode starts (a parking lot can leave no plan, on either
    path alike, before any traffic step)."""
    from adaptive_mpc.sim.simulation import startable_seeds

    return list(startable_seeds(sim, count))


@pytest.mark.slow
@pytest.mark.parametrize("kind", highway_env_kinds())
def test_whole_episodes_match_the_plain_path(kind):
    fast, plain = pair(load_scenario(kind)[0])
    seeds = planned_seeds(fast, 10)
    assert planned_seeds(plain, 10) == seeds
    worst = 0.0
    for theta in [fast.default_theta.tolist(), *calibrated_thetas(kind)]:
        for seed in seeds:
            d = max_difference(drive(fast, seed, theta), drive(plain, seed, theta))
            assert d <= TOL, (seed, theta, d)
            worst = max(worst, d)
    print(f"{kind}: seeds {seeds} x 3 θ, largest difference {worst:g}")
    assert math.isfinite(worst)


@pytest.mark.parametrize("kind", highway_env_kinds())
def test_closest_lane_matches_the_network_search(kind):
    """Random poses, and poses on the line between two lanes (equal distances: the first wins)."""
    from highway_env.road.road import RoadNetwork

    sim = make_simulation(short(kind, 0.3))
    sim.run(sim.default_theta)
    net = sim.world.env.unwrapped.road.network
    assert type(net).__name__ == "FastNetwork"
    rng = np.random.default_rng(3)
    xy = np.column_stack([rng.uniform(-60, 400, 3000), rng.uniform(-25, 25, 3000)])
    if kind == "highway":
        xy[:1000, 1] = rng.integers(0, 4, 1000) * 4.0 + 2.0
    headings = rng.uniform(-7, 7, len(xy))
    headings[::5] = np.round(headings[::5] / (np.pi / 2)) * (np.pi / 2)
    for p, h in zip(xy, headings, strict=True):
        p = np.array(p)
        assert net.get_closest_lane_index(p, np.float64(h)) == RoadNetwork.get_closest_lane_index(net, p, np.float64(h))


def test_broad_phase_drops_only_pairs_highway_env_finds_apart():
    """Random rectangles, many of them touching or about to: every pair the boxes call apart is
    one highway-env's own test finds neither intersecting nor about to intersect."""
    from highway_env.vehicle.kinematics import Vehicle

    from adaptive_mpc.sim.worlds.fast_road import _Boxes

    sim = make_simulation(short("highway", 0.3))
    sim.run(sim.default_theta)
    road = sim.world.env.unwrapped.road
    rng = np.random.default_rng(5)
    cars = [Vehicle(road, rng.uniform(-8, 8, 2), float(rng.uniform(-4, 4)), float(rng.uniform(-10, 30)))
            for _ in range(120)]
    for car in cars[::3]:
        car.heading = float(np.round(car.heading / (np.pi / 2)) * (np.pi / 2))
    rows, cols = np.triu_indices(len(cars), 1)
    apart = _Boxes(cars).apart(rows, cols, 0.1)
    assert 0.2 < apart.mean() < 0.9  # both kinds of pairs are there
    for i, j in zip(rows[apart], cols[apart], strict=True):
        touching, will, _ = cars[i]._is_colliding(cars[j], 0.1)
        assert not touching and not will
