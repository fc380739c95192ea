"""Pieces of the calibration machinery: batch size, indicators, VDP, operators, crash handling."""


import numpy as np
import pytest

from adaptive_mpc.tuning.batch import adaptive_batch_size, full_evaluation_time_s, robust_batch_size
from adaptive_mpc.tuning.crash import GAMMA_START, any_dominates, constant_crash_value, virtual_data_points
from adaptive_mpc.tuning.indicators import hypervolume, normalize_objectives, pareto_mask
from adaptive_mpc.tuning.optimizers.acquisitions import euclidean_eim, greedy_hypervolume_batch
from adaptive_mpc.tuning.optimizers.mopso import MOPSO, feasible_first_winner
from adaptive_mpc.tuning.optimizers.nsga2 import NSGAII, LineCrossover
from adaptive_mpc.tuning.surrogate import GPSurrogate
from tests.conftest import DATA


def test_adaptive_batch_size_formula():
    assert adaptive_batch_size(None, None) == 1
    assert adaptive_batch_size(1.0, 0.5) == 10  # ceil(1 / (0.2 * 0.5))
    assert adaptive_batch_size(0.2, 1.0) == 1  # exactly the desired share
    assert adaptive_batch_size(0.2001, 1.0) == 2
    assert adaptive_batch_size(0.0, 1.0) == 1
    assert adaptive_batch_size(3.0, 2.0, p_desired=0.1) == 15


def test_a_batch_shortened_by_crashes_does_not_inflate_the_next_batch():
    """The urban case from the archives: a 2.6 s ask after a batch whose one run crashed after 0.235 s,
    with five full laps of ~20 s (paper time) before it. The paper's rule reads the crash as cheap
    simulation; the robust rule prices a full evaluation."""
    times = [20.1, 19.8, 20.4, 20.0, 19.9, 0.235]
    feasible = [True] * 5 + [False]
    assert adaptive_batch_size(2.6, 0.235) == 56  # the paper's S_k from the last batch's mean
    assert full_evaluation_time_s(times, feasible) == 20.0  # the feasible runs' median
    assert robust_batch_size(2.6, full_evaluation_time_s(times, feasible), previous_batch=1, observations=6) == 1
    # with no feasible run yet, all runs are the estimate
    assert full_evaluation_time_s([1.0, 3.0], [False, False]) == 2.0
    assert full_evaluation_time_s([], []) is None


def test_the_robust_batch_grows_at_most_twofold_and_stays_a_quarter_of_the_data():
    # the paper's ratio alone would give ceil(40 / (0.2 * 1)) = 200
    assert robust_batch_size(40.0, 1.0, previous_batch=8, observations=1000) == 16
    assert robust_batch_size(40.0, 1.0, previous_batch=500, observations=100) == 25
    assert robust_batch_size(40.0, 1.0, previous_batch=5, observations=3) == 1  # at least one point
    assert robust_batch_size(0.1, 1.0, previous_batch=8, observations=1000) == 1  # cheap asks: one point
    assert robust_batch_size(None, None, previous_batch=5, observations=5) == 1


def test_hypervolume_and_pareto_mask():
    y = np.array([[0.5, 0.5, 0.5], [0.6, 0.6, 0.6], [np.nan] * 3, [0.2, 0.9, 0.9], [1.5, 0.1, 0.1]])
    assert pareto_mask(y).tolist() == [True, False, False, True, True]
    assert hypervolume(y[:1]) == pytest.approx(0.125)
    # the NaN row and the row beyond the reference add nothing
    assert hypervolume(y) == pytest.approx(hypervolume(y[[0, 1, 3]]))
    assert hypervolume(np.empty((0, 3))) == 0.0


def test_constant_crash_value_is_the_reference_point():
    """A crashed run takes the scenario's reference point, normalized: 1 in every objective (by hand;
    e.g. dtlz2's reference 1.5 over its ideal 0); a finished run keeps its values."""
    y = np.array([[0.1, 0.2, 0.3], [np.nan] * 3, [0.7, np.nan, 0.4]])
    out = constant_crash_value(y, np.array([True, False, False]))
    assert out.tolist() == [[0.1, 0.2, 0.3], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    assert np.isnan(y[1]).all()  # the caller's array is left alone
    two = constant_crash_value(np.array([[np.nan, np.nan], [0.5, 0.25]]), np.array([False, True]))
    assert two.tolist() == [[1.0, 1.0], [0.5, 0.25]]  # as many objectives as the run has
    assert normalize_objectives([1.5, 1.5, 1.5], [0.0, 0.0, 0.0], [1.5, 1.5, 1.5]).tolist() == [1.0, 1.0, 1.0]


def _bowl(x):
    """All objectives share one minimum at c: the Pareto front is the single best point."""
    c = np.full(x.shape[1], 0.5)
    d = np.sum((x - c) ** 2, axis=1, keepdims=True)
    return np.hstack([d, d + 0.1, 2 * d])


def test_vdp_raises_gamma_until_no_virtual_point_dominates_the_front():
    rng = np.random.default_rng(0)
    x_ok = rng.uniform(0.0, 1.0, (30, 5))
    x_ok = x_ok[np.linalg.norm(x_ok - 0.5, axis=1) > 0.25]  # no success near the optimum
    x_crash = np.array([[0.5, 0.5, 0.5, 0.5, 0.5], [0.52, 0.48, 0.5, 0.5, 0.51]])  # crashes at the optimum
    x = np.vstack([x_ok, x_crash])
    y = np.vstack([_bowl(x_ok), np.full((2, 3), np.nan)])
    ok = np.r_[np.ones(len(x_ok), bool), np.zeros(2, bool)]

    surrogate = GPSurrogate()
    surrogate.fit(x_ok, y[ok])
    mu, sd = surrogate.predict(x_crash)
    front = y[ok][pareto_mask(y[ok])]
    worst = y[ok].max(axis=0)
    # the pessimistic prediction with the starting gamma would still dominate the front here
    assert any_dominates(np.minimum(mu + GAMMA_START * sd, worst), front)

    targets, gamma = virtual_data_points(x, y, ok, GPSurrogate())
    virtual = targets[~ok]
    assert gamma > GAMMA_START
    assert (gamma - GAMMA_START) % 0.5 == 0
    assert not any_dominates(virtual, front)
    assert np.all(virtual <= worst + 1e-12)  # bounded by the worst success
    assert np.array_equal(targets[ok], y[ok])


def test_vdp_keeps_gamma_when_nothing_dominates():
    rng = np.random.default_rng(1)
    x_ok = rng.uniform(0.3, 0.7, (25, 5))
    x_crash = np.array([[0.0, 0.0, 0.0, 0.0, 1.0]])  # a crash far out on the bowl's rim
    x = np.vstack([x_ok, x_crash])
    y = np.vstack([_bowl(x_ok), np.full((1, 3), np.nan)])
    ok = np.r_[np.ones(len(x_ok), bool), False]
    targets, gamma = virtual_data_points(x, y, ok, GPSurrogate())
    assert gamma == GAMMA_START
    assert not any_dominates(targets[~ok], y[ok][pareto_mask(y[ok])])


def test_euclidean_eim_matches_the_definition():
    mu = np.array([[0.3, 0.4, 0.5]])
    sd = np.array([[0.1, 0.2, 0.05]])
    front = np.array([[0.2, 0.5, 0.6], [0.4, 0.3, 0.4]])
    from scipy.stats import norm

    vals = []
    for f in front:
        z = (f - mu[0]) / sd[0]
        ei = (f - mu[0]) * norm.cdf(z) + sd[0] * norm.pdf(z)
        vals.append(np.sqrt(np.sum(ei**2)))
    assert euclidean_eim(mu, sd, front)[0] == pytest.approx(min(vals))


def test_greedy_selection_prefers_hypervolume_gain():
    front = np.array([[0.5, 0.5, 0.5]])
    cand_y = np.array([[0.6, 0.6, 0.6], [0.1, 0.1, 0.1], [0.4, 0.9, 0.2]])
    cand_x = np.arange(9.0).reshape(3, 3)
    picked = greedy_hypervolume_batch(cand_x, cand_y, front, 2, np.random.default_rng(0))
    assert np.array_equal(picked[0], cand_x[1])
    assert np.array_equal(picked[1], cand_x[2])  # the dominated candidate comes last


def test_line_crossover_children_lie_between_the_parents():
    rng = np.random.default_rng(0)
    parents = rng.random((2, 50, 5))
    child = LineCrossover()._do(None, parents, random_state=rng)[0]
    a, b = parents
    u = (child - a) / (b - a)
    assert np.allclose(u, u[:, :1])  # one u per child: on the line
    assert np.all((u >= 0) & (u <= 1))


def test_nsga2_crashes_get_inf_and_are_replaced_as_parents():
    opt = NSGAII(5, seed=0, pop_size=20)
    x = opt.ask(20)
    y = np.tile([0.5, 0.5, 0.5], (20, 1)) + 0.01 * np.arange(20)[:, None]
    ok = np.ones(20, bool)
    ok[:15] = False  # more crashes than truncation removes
    y[~ok] = np.nan
    opt.tell(x, y, ok)
    pop_x, pop_f = opt.population
    crashed = ~np.all(np.isfinite(pop_f), axis=1)
    assert crashed.sum() == 15 and np.all(pop_f[crashed] == np.inf)
    # surviving crashed parents now carry fresh random points, not the crashed ones
    assert not any(np.allclose(px, cx) for px in pop_x[crashed] for cx in x[~ok])
    assert opt.ask(20).shape == (20, 5)


def test_mopso_crash_rule_and_repository():
    rng = np.random.default_rng(0)
    a, b = np.array([0.1, 0.1, 0.1]), np.array([0.2, 0.2, 0.2])
    assert feasible_first_winner(True, True, a, b, rng) == 0
    assert feasible_first_winner(True, True, b, a, rng) == 1
    assert feasible_first_winner(False, True, a, b, rng) == 1  # feasible beats infeasible
    assert feasible_first_winner(True, False, b, a, rng) == 0
    wins = {feasible_first_winner(False, False, a, b, rng) for _ in range(50)}
    assert wins == {0, 1}  # two infeasible: a random winner

    opt = MOPSO(5, seed=0, n_pop=10)
    x = opt.ask(10)
    y = rng.random((10, 3))
    ok = np.ones(10, bool)
    ok[::2] = False
    y[~ok] = np.nan
    opt.tell(x, y, ok)
    assert np.all(np.isfinite(opt.rep_f)) and len(opt.rep_f) == pareto_mask(y[ok]).sum()
    x2 = opt.ask(10)
    y2 = rng.random((10, 3))
    opt.tell(x2, y2, np.ones(10, bool))
    # every particle that crashed first now has the feasible position as its personal best
    assert np.allclose(opt.pbest_x[~ok], x2[~ok])
    assert np.all(opt.pbest_ok)


def test_the_feasibility_model_reads_how_far_a_crashed_run_got_and_a_finished_one_stayed_away():
    from adaptive_mpc.tuning.optimizers.mobo import MOBO

    opt = MOBO(5, 0, crash="VDPF")
    y = np.array([[0.2, 0.3, 0.4], [np.nan] * 3, [0.3, 0.2, 0.5], [np.nan] * 3, [np.nan] * 3, [0.1, 0.1, 0.1]])
    opt.tell(np.random.default_rng(0).random((6, 5)), y, np.array([True, False, True, False, False, True]),
             np.array([8400, 2100, 8000, 8400, 0, 8200]), np.array([0.6, np.nan, 0.01, np.nan, np.nan, np.nan]))
    # full run: the finished runs' median steps (8200); a crash at the very end stays below the boundary,
    # a finished run that touched the limit above it; a finished run of unknown margin is +1
    assert opt.feasibility.targets(opt._ok, opt._steps, opt._margin) == pytest.approx(
        [0.6, 2100 / 8200 - 1.0, 0.05, -0.05, -1.0, 1.0])
    opt.feasibility.graded = False  # withheld: a crash is a crash, a finished run is a finished run
    assert opt.feasibility.targets(opt._ok, opt._steps, opt._margin).tolist() == [1.0, -1.0, 1.0, -1.0, -1.0, 1.0]
    blind = MOBO(5, 0, crash="VDPF")
    blind.tell(np.zeros((2, 5)), y[:2], np.array([True, False]))  # no steps, no margins told
    assert blind.feasibility.targets(blind._ok, blind._steps, blind._margin).tolist() == [1.0, -1.0]


@pytest.mark.parametrize("name", ["TSEMO-A-VDPF", "TSEMO-A-VDP", "TSEMO-A-C"])
def test_an_initial_design_that_all_crashed_still_gives_a_batch(name):
    from adaptive_mpc.tuning.optimizers import make_optimizer

    opt = make_optimizer(name, 5, 3)
    x = opt.ask(5)
    opt.tell(x, np.full((5, 3), np.nan), np.zeros(5, dtype=bool), np.array([100, 200, 50, 300, 20]))
    got = opt.ask(3)
    assert got.shape == (3, 5) and np.all((got >= 0) & (got <= 1))
    assert not any("space-filling" in n for n in opt.ask_notes), opt.ask_notes


def test_a_synthetic_crash_that_ends_early_reports_how_deep_it_lies():
    from adaptive_mpc.control.weights import unit_to_theta
    from adaptive_mpc.scenario import load_scenario
    from adaptive_mpc.sim.synthetic import SyntheticProblem

    sc, _ = load_scenario(str(DATA / "spheres_crash.toml"))
    problem = SyntheticProblem(sc)
    centre, radius = np.array(sc.crash_region.centre), sc.crash_region.radius
    direction = np.ones(5) / np.sqrt(5)
    for depth, want in ((0.25, 0.25), (0.9, 0.9)):
        r = problem.evaluate(unit_to_theta(centre + depth * radius * direction))
        assert not r.feasible and r.steps == round(8400 * want)
    outside = problem.evaluate(unit_to_theta(np.clip(centre + 1.1 * radius * direction, 0, 1)))
    assert outside.steps == 8400 and outside.margin == pytest.approx(0.1)  # a tenth of the radius outside
