"""The optimizers take the number of objectives from the problem: on two objectives with a crash
region every acquisition and crash model runs without falling back, its points stay in the box,
and the MOBO variants find more hypervolume than random points do.

The problem is two of the synthetic spheres (``sim.synthetic.Spheres``: every variable matters, as
for the MPC weights). On a two-objective DTLZ2 at such budgets random points do as well as the MOBO
variants (as on the three-objective one: at 20 evaluations, seeds 0-2, TSEMO-A-VDP 0.49 and Rand
0.55 on average), so a comparison there could not tell a working acquisition from a broken one."""

import numpy as np
import pytest

from adaptive_mpc.tuning.indicators import hypervolume, pareto_mask, reference_point
from adaptive_mpc.tuning.optimizers import MOBO_SPECS, make_optimizer
from tests.extras import needs

DIM = 5
CENTRES = np.array([[0.25, 0.30, 0.70, 0.35, 0.60], [0.75, 0.25, 0.30, 0.60, 0.35]])
CRASH_CENTRE, CRASH_RADIUS = CENTRES[1] + 0.15 * (CENTRES[0] - CENTRES[1]), 0.2  # over one end of the Pareto set
FULL_STEPS = 1000.0


def two_spheres(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """y_i = |x - c_i|^2 / (0.2 d), normalized so that 0.2 d is the reference; inside the crash ball a
    run crashes (NaN) after steps by how deep it got, outside it finishes with a margin by how far
    it stayed. Objectives, feasibility, steps and margins, as ``Optimizer.tell`` takes them."""
    y = np.stack([np.sum((x - c) ** 2, axis=1) for c in CENTRES], axis=1) / (0.2 * DIM)
    depth = np.linalg.norm(x - CRASH_CENTRE, axis=1) / CRASH_RADIUS
    ok = depth >= 1
    y[~ok] = np.nan
    steps = np.where(ok, FULL_STEPS, np.round(FULL_STEPS * (1 - depth)))
    margin = np.where(ok, np.clip(depth - 1, 0, 1), np.nan)
    return y, ok, steps, margin


def run(name: str, batches: list[int], seed: int = 0) -> tuple[list[np.ndarray], np.ndarray, list[str]]:
    """The asks, every evaluation's objectives and every ask's notes of ``name`` on ``two_spheres``."""
    opt = make_optimizer(name, DIM, seed, n_objectives=2)
    asks, ys, notes = [], [], []
    for n in batches:
        x = opt.ask(n)
        y, ok, steps, margin = two_spheres(x)
        opt.tell(x, y, ok, steps, margin)
        asks.append(x)
        ys.append(y)
        notes += opt.ask_notes
    return asks, np.vstack(ys), notes


def random_hypervolume(evaluations: int, seeds=range(10)) -> float:
    """The mean hypervolume of as many uniform random points."""
    return float(np.mean([hypervolume(two_spheres(np.random.default_rng(s).random((evaluations, DIM)))[0],
                                      reference_point(2)) for s in seeds]))


@pytest.mark.parametrize("name", ["TSEMO-A-VDP", "TSEMO-A-VDPF", "TSEMO-A-VDPF-warp", "EIM-1-VDP",
                                  "qLogNEHVI-A-VDP", "qLogNEHVI-A-VDPF"])
def test_each_mobo_acquisition_runs_on_two_objectives_and_beats_random_points(name):
    """At 35 evaluations (25 for EIM's one point per ask) the median over seeds 0-2 beats random
    points' mean. One seed's path can go astray: EIM's seed 0 reaches 0.51 with botorch 0.18.1 and
    gpytorch 1.15.2 (its GPs, fitted on the five initial points, extrapolate to a corner of the box
    and EIM stays near the box's faces), seeds 1 and 2 0.85 and 0.87; random points 0.67."""
    batches = [5] + [5] * 6 if MOBO_SPECS[name].batch == "A" else [5] + [1] * 20
    hvs, crashed = [], False
    for seed in range(3):
        asks, y, notes = run(name, batches, seed)
        assert asks[0].shape == (5, DIM)  # the initial design
        for x, n in zip(asks[1:], batches[1:], strict=True):
            assert x.ndim == 2 and x.shape[1] == DIM and 1 <= len(x) <= n
        points = np.vstack(asks)
        assert np.all((points >= 0) & (points <= 1))
        assert not any("failed" in note for note in notes), notes
        crashed |= bool(np.isnan(y[:, 0]).any())
        front = y[pareto_mask(y)]
        assert len(front) and front.shape[1] == 2 and np.all(np.isfinite(front))
        hvs.append(hypervolume(y, reference_point(2)))
    assert crashed  # the crash models had crashes to model
    assert np.median(hvs) > random_hypervolume(len(y)), (name, hvs)


@pytest.mark.parametrize("name", ["Rand", "NSGA-II", "MOPSO", "MOPSO-MC"])
def test_the_baselines_run_on_two_objectives(name):
    asks, y, _ = run(name, [10, 10, 10])
    points = np.vstack(asks)
    assert points.shape[1] == DIM and np.all((points >= 0) & (points <= 1))
    assert y.shape == (len(points), 2) and np.all(np.isfinite(y[pareto_mask(y)]))
    assert len(asks[0]) == (10 if name == "Rand" else 100)  # the populations are the optimizers' own


@needs("optuna")
def test_a_peer_runs_on_two_objectives():
    asks, y, _ = run("Optuna-TPE", [4, 4])
    assert np.vstack(asks).shape == (8, DIM) and y.shape == (8, 2)


def two_objective_dtlz2(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """pymoo's DTLZ2 with two objectives (its front the quarter circle y1^2 + y2^2 = 1), crashing
    inside the same ball as ``two_spheres``."""
    from pymoo.problems import get_problem

    y = get_problem("dtlz2", n_var=DIM, n_obj=2).evaluate(x) / 2.0
    ok = np.linalg.norm(x - CRASH_CENTRE, axis=1) >= CRASH_RADIUS
    y[~ok] = np.nan
    return y, ok, np.where(ok, FULL_STEPS, 1.0), np.where(ok, 1.0, np.nan)


@pytest.mark.parametrize("name", ["TSEMO-A-VDPF-warp", "EIM-1-VDP", "qLogNEHVI-A-VDPF"])
def test_each_acquisition_runs_on_a_two_objective_dtlz2(name):
    """What the optimizer is told decides its objective count: on DTLZ2 with two objectives each
    acquisition proposes new points of the box, and its front improves on the initial design's."""
    opt = make_optimizer(name, DIM, 1, n_objectives=2)
    told_x, told_y = [], []
    for n in [6] + [3] * 3:
        x = opt.ask(n)
        assert x.shape[1] == DIM and 1 <= len(x) <= n and np.all((x >= 0) & (x <= 1))
        assert not any(np.allclose(p, q) for p in x for q in told_x), "proposed a told point again"
        y, ok, steps, margin = two_objective_dtlz2(x)
        opt.tell(x, y, ok, steps, margin)
        assert not any("failed" in note for note in opt.ask_notes), opt.ask_notes
        told_x += list(x)
        told_y.append(y)
    y = np.vstack(told_y)
    assert y.shape[1] == 2 and np.all(np.isfinite(y[pareto_mask(y)]))
    assert hypervolume(y, reference_point(2)) > hypervolume(y[:6], reference_point(2))
