"""The one closed loop: every world through one loop, hooks in order with a typed step context,
the weights in force recorded, and the same results as the three loops it replaced."""

import math

import numpy as np
import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.registry import closed_loop_kinds, world_kind
from adaptive_mpc.sim.simulation import make_simulation, result_of
from adaptive_mpc.sim.situations import COMMON_SIGNALS, ContextSignals

# Measured with run_lap / run_highway / run_parking just before they were replaced by the one loop.
BEFORE = [
    ("urban", None, 0, (0.06982267330890414, 0.11381973543066377, 1.8469325223231008), "ok", 8461),
    ("urban", [-3.0, 0.0, 0.0, 0.0, 0.0], 0, None, "lateral_error", 1859),
    ("highway", None, 0, (1.6547518255597398, 0.037799870495714656, 1.4060310877476765), "ok", 600),
    ("highway", [-2.0, 2.0, 1.0, 1.0, 1.0], 0, None, "lateral_error", 57),
    ("parking", None, 0, (0.4687645277430507, 0.050855502352401744, 0.7532394998686667), "ok", 240),
    ("parking", [1.0, -1.0, 0.0, 0.0, 1.0], 0, None, "lateral_error", 63),
]


@pytest.fixture(scope="module")
def sims():
    # the solver these references were measured with (the default's agreement with it: test_mpfc)
    return {name: make_simulation(load_scenario(name)[0], solver="rti-gn-qrqp") for name in closed_loop_kinds()}


@pytest.mark.parametrize("name, theta, seed, objectives, reason, steps", BEFORE)
def test_the_one_loop_reproduces_the_loops_it_replaced(sims, name, theta, seed, objectives, reason, steps):
    sim = sims[name]
    sim.seed = seed
    th = np.array(theta if theta is not None else sim.default_theta)
    out = sim.run(th)
    r = result_of(th, [(seed, out)], 0.0, sim.steps_per_record)
    assert r.reason == reason and r.steps == steps, r.detail
    if objectives is not None:
        np.testing.assert_allclose(r.objectives, objectives, rtol=1e-9, atol=0)


@pytest.mark.parametrize("name", closed_loop_kinds())
def test_every_world_runs_through_the_one_loop_with_a_typed_step_context(sims, name):
    """Every world of the registry: hooks in order at every MPC step, the step context typed, and
    every situation signal its rules may watch (common and the world's own) measured."""
    sim = sims[name]
    sim.seed = 0
    ts = sim.mpfc.config.sample_time_s
    calls, measured = [], set()

    def first(ctx):
        calls.append(("first", ctx.k))

    def second(ctx):
        calls.append(("second", ctx.k))
        assert ctx.t_s == pytest.approx(ctx.k * ts)
        assert ctx.state.shape == (6,) and np.isfinite(ctx.s_m)
        assert ctx.mpfc is sim.mpfc and np.isfinite(ctx.v_mps) and np.isfinite(ctx.v_des_mps)
        signals = ContextSignals(ctx)
        measured.update(n for n in (*COMMON_SIGNALS, *world_kind(name).signals) if not math.isnan(signals[n]))

    out = sim.run(sim.default_theta, hooks=[first, second])
    assert out.reason == Reason.OK, out.detail
    n = out.trajectory.n_mpc
    assert n > 0 and calls == [(hook, k) for k in range(n) for hook in ("first", "second")]
    assert measured == {*COMMON_SIGNALS, *world_kind(name).signals}


def test_hooks_run_in_order_and_see_the_world(sims):
    sim = sims["parking"]
    sim.seed = 0
    calls = []

    def first(ctx):
        calls.append(("first", ctx.k))

    def second(ctx):
        calls.append(("second", ctx.k))
        assert ctx.t_s == pytest.approx(ctx.k * 0.1)
        assert ctx.state.shape == (6,) and np.isfinite(ctx.s_m)
        assert {"leg", "legs", "gear", "goal_distance_m", "leg_left_m"} <= ctx.status.keys()
        assert ctx.mpfc is sim.mpfc and ctx.mpfc.gear == ctx.status["gear"]

    out = sim.run(sim.default_theta, hooks=[first, second])
    assert out.reason == Reason.OK
    n = out.trajectory.n_mpc
    assert calls == [(name, k) for k in range(n) for name in ("first", "second")]


def _weights_by_hand(theta) -> list[float]:
    """The paper's N = 5 mapping written out, in the MPFC's parameter layout (q_xy, q_psi, q_a, r_a,
    r_omega, r_v, p_xy, p_psi, p_a): q_xy = p_xy = 10^t1, q_a = p_a = 10^t2, r_a = 10^t3,
    r_omega = 10^t4, r_v = 10^t5, q_psi = p_psi = 1."""
    t1, t2, t3, t4, t5 = (10.0 ** t for t in theta)
    return [t1, 1.0, t2, t3, t4, t5, t1, 1.0, t2]


def test_a_hooks_first_choice_is_in_force_from_step_0_warm_start_included(sims):
    """Choosing weights in the first hook equals starting the run with them."""
    sim = sims["urban"]
    chosen = theta_to_weights([2.0, -1.0, 0.0, 0.0, 1.0])

    def scheduler(ctx):
        if ctx.k == 0:
            ctx.mpfc.set_weights(chosen)

    hooked = sim.run(sim.default_theta, hooks=[scheduler]).trajectory
    direct = sim.run([2.0, -1.0, 0.0, 0.0, 1.0]).trajectory
    assert np.array_equal(hooked.plant[: hooked.n], direct.plant[: direct.n])
    assert np.allclose(hooked.weights_timeline, _weights_by_hand([2.0, -1.0, 0.0, 0.0, 1.0]), rtol=1e-12, atol=0)


def test_the_weights_in_force_are_recorded_per_mpc_step(sims):
    sim = sims["highway"]
    sim.seed = 0
    later = theta_to_weights([1.0, 0.0, 0.0, 0.0, 1.0])

    def switch(ctx):
        if ctx.k == 100:
            ctx.mpfc.set_weights(later)

    traj = sim.run(sim.default_theta, hooks=[switch]).trajectory
    w = traj.weights_timeline
    assert w.shape == (traj.n_mpc, 9)
    assert sim.default_theta.tolist() == [1.0, -1.0, 0.0, 0.0, 1.0]  # scenarios/highway.toml
    assert np.allclose(w[:100], _weights_by_hand([1.0, -1.0, 0.0, 0.0, 1.0]), rtol=1e-12, atol=0)
    assert np.allclose(w[100:], _weights_by_hand([1.0, 0.0, 0.0, 0.0, 1.0]), rtol=1e-12, atol=0)


def test_the_step_context_previews_the_reference_curvature(sims):
    sim = sims["urban"]
    previews = {}

    def look(ctx):
        if ctx.k in (0, 150):
            previews[ctx.k] = (ctx.s_m, ctx.curvature_preview())
        assert min(abs(ctx.status["speed_limit_mps"] - v) for v in (50 / 3.6, 30 / 3.6)) < 1e-9

    sim.run(sim.default_theta, hooks=[look])
    s0, k0 = previews[0]
    assert s0 == 0.0 and np.allclose(k0, 0.0)  # the first 185 m are straight
    lane = sim.world.lane
    s, kappa = previews[150]
    assert kappa.shape == (sim.mpfc.config.horizon_steps + 1,)
    np.testing.assert_allclose(kappa[0], lane.sample(s).kappa)


def test_highway_status_reports_lane_changes(sims):
    sim = sims["highway"]
    sim.seed = 0
    seen = []
    sim.run(sim.default_theta, hooks=[lambda ctx: seen.append(dict(ctx.status))])
    assert {"lane", "lane_change", "lane_change_phase", "time_gap_s"} <= seen[0].keys()
    changing = [s for s in seen if s["lane_change"]]
    assert changing and max(s["lane_change_phase"] for s in changing) > 0.9
    assert len(sim.world.events) >= 1 and all("lane change" in e.text for e in sim.world.events)


def test_an_episode_does_not_inherit_the_previous_ones_reference(sims):
    """The highway reference starts in the first lane change's lane: an episode built before the
    previous episode's lane changes were cleared started 8 m beside the ego (seed 1 after seed 0)."""
    sim = sims["highway"]
    fresh = make_simulation(load_scenario("highway")[0])
    fresh.seed = 1
    alone = fresh.run(fresh.default_theta)
    sim.seed = 0
    assert sim.run(sim.default_theta).reason == Reason.OK and sim.world.lane_changes
    sim.seed = 1
    after = sim.run(sim.default_theta)
    assert after.reason == alone.reason == Reason.OK, after.detail
    np.testing.assert_array_equal(after.trajectory["e_lat_m"], alone.trajectory["e_lat_m"])


def test_first_row_is_the_first_event_or_none():
    from adaptive_mpc.sim.world import first_row

    assert first_row(np.array([False, True, True])) == 1
    assert first_row(np.array([True])) == 0
    assert first_row(np.array([False, False])) is None
    assert first_row(np.zeros(0, dtype=bool)) is None  # an interval without rows has no event
