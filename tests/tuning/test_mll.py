"""The hand-written ML-II: the same objective as gpytorch's exact marginal likelihood, its gradient,
and fits at least as good as botorch's."""

import numpy as np
import pytest
import torch
from botorch.fit import fit_gpytorch_mll
from gpytorch.mlls import ExactMarginalLogLikelihood

from adaptive_mpc.tuning.mll import Hyper, best_start, fit_ml2, neg_mll, neg_mll_and_grad
from adaptive_mpc.tuning.surrogate import _loaded, _new_gp, _split


def _data(n=40, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.random((n, 5))
    y = np.c_[np.sum(x, axis=1), np.sum(x**2, axis=1), np.sin(5 * x[:, 0]) + 0.05 * rng.standard_normal(n)]
    return torch.as_tensor(x), torch.as_tensor(y)


HYPER = [Hyper(np.array([0.3, 0.5, 1.0, 2.0, 0.7]), 1.3, 0.01, 0.2), Hyper(np.full(5, 0.8), 0.5, 0.003, -0.1),
         Hyper(np.full(5, 0.2), 2.0, 0.05, 0.0)]


def _gpytorch_value(gp) -> np.ndarray:
    gp.train()
    mll = ExactMarginalLogLikelihood(gp.likelihood, gp)
    with torch.no_grad():
        return mll(gp(*gp.train_inputs), gp.train_targets).numpy()


def test_the_objective_is_gpytorchs_exact_marginal_likelihood_with_botorchs_noise_prior():
    x, y = _data()
    gp = _new_gp(x, y)
    _loaded(gp, HYPER)
    theta = torch.as_tensor(np.stack([h.vector() for h in HYPER]))
    value, _ = neg_mll_and_grad(theta, x, gp.train_targets)
    np.testing.assert_allclose(-value.numpy(), _gpytorch_value(gp), rtol=1e-6, atol=1e-7)


def test_the_gradient_matches_finite_differences():
    x, y = _data()
    y_std = _new_gp(x, y).train_targets
    theta = torch.as_tensor(np.stack([h.vector() for h in HYPER]))
    _, grad = neg_mll_and_grad(theta, x, y_std)
    eps, fd = 1e-6, torch.zeros_like(theta)
    for i in range(theta.shape[0]):
        for j in range(theta.shape[1]):
            up, down = theta.clone(), theta.clone()
            up[i, j] += eps
            down[i, j] -= eps
            fd[i, j] = (neg_mll_and_grad(up, x, y_std)[0][i] - neg_mll_and_grad(down, x, y_std)[0][i]) / (2 * eps)
    np.testing.assert_allclose(grad.numpy(), fd.numpy(), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_fit_is_as_good_as_botorchs_from_the_same_start(seed):
    """On smooth noisy functions (no ridge toward infinite lengthscales, as a pure quadratic has)."""
    rng = np.random.default_rng(seed)
    x, e = rng.random((60, 5)), 0.05 * rng.standard_normal((60, 3))
    y = np.c_[np.sin(3 * x[:, 0]) + np.cos(2 * x[:, 1]), x[:, 0] * x[:, 2] + 0.3 * np.sin(4 * x[:, 3]),
              np.sin(5 * x[:, 0]) * x[:, 4]] + e
    x, y = torch.as_tensor(x), torch.as_tensor(y)
    gp = _new_gp(x, y)
    gp.train()
    fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp))
    theirs = _gpytorch_value(gp)
    ours = _new_gp(x, y)
    _loaded(ours, fit_ml2(x, ours.train_targets, [Hyper.default(5)] * 3))
    assert np.all(_gpytorch_value(ours) >= theirs - 1e-3), (_gpytorch_value(ours), theirs)
    assert all(h.noise >= 1e-4 for h in _split(ours))  # botorch's noise floor holds


def test_a_bounded_fit_stops_after_its_iterations():
    x, y = _data()
    y_std = _new_gp(x, y).train_targets
    start = [Hyper.default(5)] * 3
    one = fit_ml2(x, y_std, start, maxiter=1)
    full = fit_ml2(x, y_std, start)

    def value(h):
        return neg_mll_and_grad(torch.as_tensor(np.stack([q.vector() for q in h])), x, y_std)[0].numpy()

    assert np.all(value(one) > value(full) + 1e-4)  # one step is not yet the optimum


def test_the_better_start_is_taken_per_output():
    x, y = _data()
    y_std = _new_gp(x, y).train_targets
    bad = Hyper(np.full(5, 0.01), 1e-3, 1e-4, 0.0)  # white noise of far too small a variance
    good = fit_ml2(x, y_std, [Hyper.default(5)] * 3)
    picked = best_start(x, y_std, [bad, good[1], bad], [Hyper.default(5)] * 3)
    assert np.allclose(picked[0].lengthscale, Hyper.default(5).lengthscale)
    assert np.allclose(picked[1].lengthscale, good[1].lengthscale)
    assert np.allclose(picked[2].lengthscale, Hyper.default(5).lengthscale)


def test_repeated_starts_are_evaluated_once_and_pick_what_evaluating_each_would(monkeypatch):
    """Equal candidates (a pulled-back start equal to its warm one, the same fresh start for every
    output) are evaluated once per output; the picks are those of every candidate's own value."""
    import adaptive_mpc.tuning.mll as mll

    x, y = _data()
    y_std = _new_gp(x, y).train_targets
    rng = np.random.default_rng(3)
    for _ in range(10):
        pool = [Hyper(0.1 + 2 * rng.random(5), 0.2 + rng.random(), 1e-3 + 0.05 * rng.random(), 0.3 * rng.normal())
                for _ in range(3)]
        candidates = [[pool[rng.integers(3)] for _ in range(3)] for _ in range(3)]  # many repeats
        own = np.array([[neg_mll(torch.as_tensor(h.vector()[None]), x, y_std[m : m + 1]).item()
                         for m, h in enumerate(c)] for c in candidates])
        rows = []
        monkeypatch.setattr(mll, "neg_mll", lambda theta, *a: rows.append(len(theta)) or neg_mll(theta, *a))
        picked = mll.best_start(x, y_std, *candidates)
        monkeypatch.undo()
        distinct = {(m, tuple(h.vector())) for c in candidates for m, h in enumerate(c)}
        assert rows == [len(distinct)]
        assert all(picked[m] is candidates[int(np.argmin(own[:, m]))][m] for m in range(3))


def test_the_value_alone_is_the_value_with_the_gradient_and_inf_where_it_cannot_be_computed():
    x, y = _data()
    y_std = _new_gp(x, y).train_targets
    theta = torch.as_tensor(np.stack([h.vector() for h in HYPER]))
    np.testing.assert_allclose(neg_mll(theta, x, y_std).numpy(), neg_mll_and_grad(theta, x, y_std)[0].numpy(),
                               rtol=1e-12)
    theta[1, 0] = float("nan")
    value = neg_mll(theta, x, y_std)
    assert np.isinf(value[1].item()) and np.all(np.isfinite(value[[0, 2]].numpy()))


def test_a_lengthscale_that_ran_off_for_an_irrelevant_variable_is_not_pulled_back():
    """Pulled back to WARM_LENGTHSCALE_MAX at every iteration, a variable that does not matter costs
    the likelihood dearly and its fit many iterations to run off again: the start keeps the fitted
    value where its likelihood is higher."""
    from adaptive_mpc.tuning.surrogate import WARM_LENGTHSCALE_MAX

    rng = np.random.default_rng(0)
    x = rng.random((60, 5))  # x5 matters to none of the outputs, x3-x4 not to the first, x1-x2 not to the second
    y = np.c_[np.sin(3 * x[:, 0]) + x[:, 1] ** 2, np.cos(2 * x[:, 2]) * x[:, 3],
              x[:, 0] * x[:, 1] + 0.02 * rng.standard_normal(60)]
    x, y = torch.as_tensor(x), torch.as_tensor(y)
    y_std = _new_gp(x, y).train_targets
    fitted = fit_ml2(x, y_std, [Hyper.default(5)] * 3)
    assert all(h.lengthscale[4] > 10 * WARM_LENGTHSCALE_MAX for h in fitted)  # they ran off
    pulled = [Hyper(np.minimum(h.lengthscale, WARM_LENGTHSCALE_MAX), h.outputscale, h.noise, h.constant)
              for h in fitted]
    picked = best_start(x, y_std, pulled, fitted, [Hyper.default(5)] * 3)
    assert all(p is f for p, f in zip(picked, fitted))
