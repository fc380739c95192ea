"""Highway and parking scenarios on highway-env, driven by the MPFC."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import rsplan

from adaptive_mpc.scenario import ScenarioError, load_scenario
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.simulation import make_simulation
from adaptive_mpc.sim.worlds.parking import legs_of
from tests.conftest import highway_env_kinds


@pytest.fixture(scope="module")
def highway():
    return make_simulation(load_scenario("highway")[0])


@pytest.fixture(scope="module")
def highway_default(highway):
    out = highway.run(highway.default_theta)
    return out, list(highway.world.lane_changes)


@pytest.fixture(scope="module")
def parking():
    return make_simulation(load_scenario("parking")[0])


def test_highway_default_theta_completes_with_a_lane_change(highway, highway_default):
    out, changes = highway_default
    assert out.reason == Reason.OK, out.detail
    assert out.duration_s == pytest.approx(highway.scenario.highway.episode_s)
    assert len(changes) >= 1
    # the ego really moved sideways by a lane width on each change
    y = out.trajectory["y_m"]
    assert np.ptp(y) >= 0.9 * 4.0
    # and stayed on its reference through them
    assert np.max(np.abs(out.trajectory["e_lat_m"])) < 0.5


def test_highway_tiny_path_weight_crashes_with_lateral_error(highway):
    r = highway.evaluate([-3.0, -1.0, 0.0, 0.0, 1.0])
    assert not r.feasible
    assert r.reason == Reason.LATERAL_ERROR.value
    assert all(math.isnan(j) for j in r.objectives)


def test_highway_is_deterministic_per_seed():
    sc = load_scenario("highway")[0]
    short = sc.model_copy(update={"highway": sc.highway.model_copy(update={"episode_s": 8.0})})
    a = make_simulation(short).run(short.controller.default_theta).trajectory
    b = make_simulation(short).run(short.controller.default_theta).trajectory
    assert a.n == b.n == 80
    np.testing.assert_array_equal(a.plant[: a.n], b.plant[: b.n])
    other = make_simulation(short)
    other.seed = 1
    c = other.run(short.controller.default_theta).trajectory
    assert not np.array_equal(a["y_m"], c["y_m"]) or not np.array_equal(a["x_m"], c["x_m"])


@pytest.mark.parametrize("seed", range(5))
def test_parking_default_theta_parks_within_tolerance(parking, seed):
    parking.seed = seed
    out = parking.run(parking.default_theta)
    assert out.reason == Reason.OK, out.detail
    obstacles = parking.world.obstacles()
    assert len(obstacles["parked"]) == parking.scenario.parking.parked_vehicles and len(obstacles["walls"]) == 4
    dpos, dpsi = parking.world.pose_error()
    assert dpos <= 0.3 and dpsi <= 0.1
    assert abs(parking.world.ego.speed) < parking.scenario.parking.stop_speed_mps


def test_parking_legs_reproduce_the_reeds_shepp_path():
    start, goal = (0.0, 0.0, 4.0), (26.0, 11.5, math.pi / 2)
    rs = rsplan.path(start, goal, 7.0, 4.0, 0.05)
    legs = legs_of(rs)
    assert len(legs) == rs.number_of_cusp_points + 1
    assert sum(leg.path.length_m for leg in legs) == pytest.approx(rs.total_length, rel=1e-9)
    for a, b in itertools.pairwise(legs):
        assert a.gear == -b.gear
        assert np.allclose(a.path.end_pose[:2], b.path.start_pose[:2])
    # every waypoint lies on its leg's path
    wps = rs.waypoints()
    for leg in legs:
        pts = [w for w in wps if w.driving_direction == leg.gear]
        ps = leg.path.sample(np.linspace(0.0, leg.path.length_m, 20000))
        for w in pts:
            assert np.min(np.hypot(ps.x - w.x, ps.y - w.y)) < 0.01
    end = legs[-1].path.end_pose
    assert np.allclose(end[:2], goal[:2], atol=1e-6)
    heading = end[2] - (0.0 if legs[-1].gear == 1 else math.pi)
    assert math.isclose(math.remainder(heading - goal[2], 2 * math.pi), 0.0, abs_tol=1e-6)


@pytest.mark.parametrize(
    ("section", "field", "value", "message"),
    [
        ("highway", "vehicles", -3, "highway.vehicles"),
        ("highway", "simulation_frequency_hz", 15, "simulation_frequency_hz"),
        ("parking", "position_tolerance_m", "tight", "parking.position_tolerance_m"),
    ],
)
def test_malformed_scenario_names_the_field(tmp_path, section, field, value, message):
    name = "highway" if section == "highway" else "parking"
    text = (load_scenario.__globals__["resolve_scenario_path"](name)).read_text()
    lines = text.splitlines()
    at = lines.index(f"[{section}]")
    lines.insert(at + 1, f"{field} = {json.dumps(value)}")
    # drop the original line of that field, if any
    lines = [ln for i, ln in enumerate(lines) if not (ln.startswith(f"{field} =") and i != at + 1)]
    bad = tmp_path / f"{name}.toml"
    bad.write_text("\n".join(lines))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(bad)
    assert message in str(exc.value)


def test_sample_time_must_match_the_policy_rate(tmp_path):
    text = load_scenario.__globals__["resolve_scenario_path"]("highway").read_text()
    bad = tmp_path / "h.toml"
    bad.write_text(text.replace("sample_time_s = 0.1", "sample_time_s = 0.05").replace("horizon_steps = 20",
                                                                                       "horizon_steps = 40"))
    with pytest.raises(ScenarioError, match="1 / policy_frequency_hz"):
        load_scenario(bad)


@pytest.mark.parametrize("kind", highway_env_kinds())
def test_configured_environments_pass_gymnasium_env_checker(kind):
    from gymnasium.utils.env_checker import check_env

    sim = make_simulation(load_scenario(kind)[0])
    check_env(sim.world.env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("kind", highway_env_kinds())
def test_numpy_observations_equal_highway_envs_own(kind):
    from highway_env.envs.common.observation import observation_factory

    sim = make_simulation(load_scenario(kind)[0])
    env, u = sim.world.env, sim.world.env.unwrapped
    env.reset(seed=1)
    assert type(u.observation_type).__name__ in ("EgoObservation", "GoalObservation")
    own = observation_factory(u, env.unwrapped.config["observation"])
    rng = np.random.default_rng(0)
    for _ in range(12):
        obs, *_ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        want = own.observe()
        if type(u.observation_type).__name__ == "EgoObservation":
            # highway-env's own returns extra rows at vehicles_count = 1: its first is the ego
            np.testing.assert_allclose(obs, want[:1], rtol=1e-6)
            assert u.observation_space.contains(obs)
        else:  # a GoalObservation
            for key in ("observation", "achieved_goal", "desired_goal"):
                np.testing.assert_allclose(obs[key], want[key], rtol=1e-12, atol=1e-15)


def test_frames_are_rendered_when_asked():
    sc = load_scenario("parking")[0]
    short = sc.model_copy(update={"parking": sc.parking.model_copy(update={"episode_s": 0.5})})
    sim = make_simulation(short, render=True)
    frames = []
    sim.world.on_frame = lambda k, frame: frames.append(frame)
    sim.run(short.controller.default_theta)
    assert len(frames) == 5
    assert frames[0].ndim == 3 and frames[0].shape[2] == 3
    assert frames[0].std() > 0  # not a blank canvas
