import dataclasses

import numpy as np
import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.sim.loop import run_closed_loop
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.registry import closed_loop_kinds

#: how closely the two solvers' default-θ objectives agree: the urban loop has no discrete event a
#: last-bit difference can flip; every other world (lane changes, parking legs) is held to 2 %
SOLVER_RTOL = {"urban": 1e-4}
SOLVER_RTOL_WITH_EVENTS = 2e-2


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


@pytest.mark.parametrize("name", closed_loop_kinds())
def test_the_condensed_daqp_rti_agrees_with_the_sparse_qrqp_one(name):
    """Both solve the same Gauss-Newton QP of each RTI step exactly (DAQP on the condensed QP,
    qrqp on the sparse one; their steps agree to ~1e-12). On the urban loop the default θ's
    objectives agree to 1e-4 relative (measured: 1e-13). Highway and parking runs have discrete
    events that a last-bit difference can flip: on highway seed 2 a lane change one step apart at
    step 559 (J2 0.7 % apart), in parking a leg ending one step apart (1e-13 noise on qrqp's own
    QP steps moves parking's objectives by 1e-3 too): there the outcome agrees, the objectives to 2 %."""
    from adaptive_mpc.scenario import load_scenario
    from adaptive_mpc.sim.simulation import make_simulation

    rtol = SOLVER_RTOL.get(name, SOLVER_RTOL_WITH_EVENTS)
    scenario, _ = load_scenario(name)
    results = {}
    for solver in ("rti-gn-daqp", "rti-gn-qrqp"):
        sim = make_simulation(scenario, solver=solver)
        results[solver] = sim.evaluate(sim.default_theta)
    a, b = results["rti-gn-daqp"], results["rti-gn-qrqp"]
    assert a.feasible and b.feasible and a.reason == b.reason and abs(a.steps - b.steps) <= 3
    np.testing.assert_allclose(a.objectives, b.objectives, rtol=rtol, atol=0)


def test_the_default_qp_solution_keeps_its_bounds_where_the_qp_is_ill_conditioned(urban):
    """θ = (4, -3, 4, -3, 4): q_xy = 10^4 beside r_omega = 10^-3, the condensed Hessian's condition
    number ~4e8. Every step DAQP returns keeps the input and state bounds of the QP (qrqp, at
    this θ, returned steps 83 beyond them while reporting success, and the lap crashed)."""
    from adaptive_mpc.sim.simulation import make_simulation

    sim = make_simulation(urban)
    solver = sim.mpfc._solver
    worst = []

    class Checked:
        ng = solver.ng

        def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0):
            sol = solver(w0, p, lbx, ubx, lam_x0, lam_g0)
            if sol.ok:
                worst.append(max(np.max(lbx - sol.w), np.max(sol.w - ubx)))
            return sol

    sim.mpfc._solver = Checked()
    try:
        r = sim.evaluate([4.0, -3.0, 4.0, -3.0, 4.0])
    finally:
        sim.mpfc._solver = solver
    assert len(worst) > 800 and max(worst) < 1e-6
    assert r.feasible
