import dataclasses

import numpy as np

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.sim.loop import run_closed_loop
from adaptive_mpc.sim.objectives import Reason


def _reset_at_start(urban_sim):
    """Default weights, controller reset at the start line; returns the measured state there."""
    ps = urban_sim.world.lane.sample(0.0)
    x = np.array([float(ps.x), float(ps.y), float(ps.psi), float(urban_sim.world.speed(0.0)), 0.0, 0.0])
    urban_sim.mpfc.set_weights(theta_to_weights(urban_sim.default_theta))
    urban_sim.mpfc.reset(x, 0.0)
    return x


def test_step_plans_along_the_lane_at_the_desired_speed(urban_sim):
    m = urban_sim.mpfc
    x = _reset_at_start(urban_sim)
    r = m.step(x)
    assert r.success and not r.fallback
    pred = r.predicted_states
    assert pred.shape == (urban_sim.mpfc.config.horizon_steps + 1, 7)
    assert np.allclose(pred[0, :6], x)
    # the plan follows the lane (straight here) and speeds up towards the 50 km/h section
    assert np.max(np.abs(pred[:, 1] - x[1])) < 0.05
    assert np.all(np.diff(pred[:, 6]) > 0)
    assert 0.0 < r.u[0] <= 3.0


def test_solver_failure_is_reported_not_raised(urban_sim):
    m = urban_sim.mpfc
    x = _reset_at_start(urban_sim)
    planned = m.step(x)
    bad = x.copy()
    bad[0] = np.nan
    r = m.step(bad)
    assert not r.success and r.fallback
    assert r.status  # says why
    # the fallback input is the previous plan's input for this interval
    assert np.all(np.isfinite(r.u))
    assert np.allclose(r.predicted_states[1:-1], planned.predicted_states[2:])


def test_persistent_solver_failure_crashes_the_run(urban, urban_sim):
    nan_weights = dataclasses.replace(theta_to_weights(urban_sim.default_theta), q_xy=float("nan"))
    urban_sim.mpfc.set_weights(nan_weights)
    out = run_closed_loop(urban_sim.world, urban_sim.mpfc, urban.crash)
    limit = urban.crash.max_consecutive_solver_failures
    assert out.reason == Reason.SOLVER_FAILURE
    assert f"{limit} consecutive MPC failures" in out.detail
    assert out.trajectory.n_mpc == limit
    assert np.all(out.trajectory.mpc_signal("fallback") == 1.0)
