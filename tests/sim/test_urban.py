"""Closed-loop behaviour on the urban loop (each run drives a full lap, ~2 s)."""

import numpy as np
import pytest

from adaptive_mpc.control import mpfc as mpfc_module
from adaptive_mpc.control.weights import ThetaError, theta_to_weights
from adaptive_mpc.sim.objectives import Reason

# found by a coarse 3^5 scan of the box (levels -3, 0.5, 4): see README "Crash regions"
LATERAL_ERROR_THETA = [-3.0, 0.5, 0.5, 0.5, 0.5]  # q_xy tiny next to q_psi: the car drifts off the lane
LAP_NOT_COMPLETED_THETA = [0.5, 0.5, -3.0, -3.0, -3.0]  # r_v tiny: nothing pushes the car along the path


def test_lap_is_about_84_s_like_the_paper(urban_sim):
    lap = urban_sim.world.speed.lap_time_s()
    assert 80 < lap < 88
    assert 8000 < lap / urban_sim.scenario.simulation.plant_dt_s < 8800


def test_default_theta_completes_the_lap_accurately(default_result):
    r = default_result
    assert r.feasible and r.reason == "ok", r.detail
    j1, j2, j3 = r.objectives
    assert j2 < 0.3  # lateral RMS error in m
    assert 0.0 < j1 < 0.5  # speed RMS error in m/s
    assert 0.3 < j3 < 3.0  # RMS total acceleration in m/s^2: a loop with corners is never 0
    assert 8000 < r.steps < 9000


def test_default_run_records_every_channel(urban_sim):
    out = urban_sim.run(urban_sim.default_theta)
    traj = out.trajectory
    assert out.reason == Reason.OK
    assert traj.n == len(traj["t_s"]) and np.all(np.isfinite(traj.plant[: traj.n]))
    assert np.allclose(np.diff(traj["t_s"]), urban_sim.scenario.simulation.plant_dt_s)
    assert traj.n_mpc == int(np.ceil(traj.n / 10))
    assert np.max(np.abs(traj["e_lat_m"])) < 1.5
    assert traj["s_m"][-1] >= urban_sim.world.lane.length_m
    # the speed limits are respected up to the tracking error
    assert np.max(traj["v_mps"] - urban_sim.world.speed.limit(traj["s_m"])) < 0.5
    assert np.all(traj.mpc_signal("success") == 1.0)


def test_same_theta_gives_identical_objectives(urban_sim, default_result):
    again = urban_sim.evaluate(urban_sim.default_theta)
    assert again.objectives == default_result.objectives
    assert again.steps == default_result.steps


def test_lateral_error_crash(urban_sim):
    r = urban_sim.evaluate(LATERAL_ERROR_THETA)
    assert not r.feasible and r.reason == Reason.LATERAL_ERROR
    assert all(np.isnan(r.objectives))
    assert "lateral error" in r.detail
    assert r.steps < 8000  # the run stops at the crash


def test_lap_not_completed_crash(urban_sim):
    r = urban_sim.evaluate(LAP_NOT_COMPLETED_THETA)
    assert not r.feasible and r.reason == Reason.LAP_NOT_COMPLETED, r.detail
    assert all(np.isnan(r.objectives))
    limit = urban_sim.scenario.simulation.time_limit_factor * urban_sim.world.speed.lap_time_s()
    assert r.steps == pytest.approx(limit / 0.01, abs=10)


def test_set_weights_mid_run_changes_behaviour_without_rebuilding(urban_sim):
    switch_k = 300  # 30 s into the lap
    builds_before = mpfc_module._build.cache_info()
    solver_before = urban_sim.mpfc.solver_id
    smooth = theta_to_weights([1.0, 1.0, 1.0, 1.0, 1.0])  # comfort-leaning: larger q_a, r_a, r_omega

    def hook(ctx):
        if ctx.k == switch_k:
            ctx.mpfc.set_weights(smooth)

    base = urban_sim.run(urban_sim.default_theta).trajectory
    swapped = urban_sim.run(urban_sim.default_theta, hooks=[hook]).trajectory
    n_switch = switch_k * 10
    assert np.array_equal(base.plant[:n_switch], swapped.plant[:n_switch])
    after = slice(n_switch + 200, min(base.n, swapped.n))
    assert swapped.n > n_switch + 2000, "the swapped run should go on driving"
    assert np.mean(np.abs(swapped["e_lat_m"][after])) > 1.5 * np.mean(np.abs(base["e_lat_m"][after]))
    assert urban_sim.mpfc.solver_id == solver_before
    assert mpfc_module._build.cache_info().misses == builds_before.misses
    assert np.allclose(urban_sim.mpfc.weights, smooth.as_vector())
    acc = lambda tr: np.hypot(tr["a_lat_mps2"], tr["a_long_mps2"])[after]  # noqa: E731
    assert np.sqrt(np.mean(acc(swapped) ** 2)) < np.sqrt(np.mean(acc(base) ** 2))


def test_out_of_box_theta_is_refused_before_any_simulation(urban_sim):
    with pytest.raises(ThetaError):
        urban_sim.evaluate([0, 0, 0, 0, 5])


@pytest.mark.parametrize("solver", ["ipopt", "fatrop", "sqp-gn-qrqp"])
def test_every_solver_completes_the_default_lap_alike(urban, default_result, solver):
    from adaptive_mpc.sim.simulation import make_simulation

    r = make_simulation(urban, solver=solver).evaluate(default_result.theta)
    assert r.feasible, r.detail
    assert np.allclose(r.objectives, default_result.objectives, rtol=0.05)
