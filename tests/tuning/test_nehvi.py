"""qLogNEHVI's fast parts (``optimizers.nehvi``) against botorch's own: the same posterior, cells,
pruned baseline, acquisition values and gradients."""

import numpy as np
import pytest
import torch
from botorch.acquisition.multi_objective.logei import qLogNoisyExpectedHypervolumeImprovement
from botorch.acquisition.multi_objective.objective import WeightedMCMultiOutputObjective
from botorch.acquisition.multi_objective.utils import prune_inferior_points_multi_objective
from botorch.sampling import SobolQMCNormalSampler
from botorch.utils.low_rank import extract_batch_covar
from botorch.utils.multi_objective.box_decompositions.non_dominated import FastNondominatedPartitioning
from botorch.utils.multi_objective.pareto import is_non_dominated

from adaptive_mpc.tuning.optimizers.nehvi import (BaselineCachedGP, FastqLogNEHVI, Partitioning, non_dominated,
                                                  prune_baseline)
from adaptive_mpc.tuning.surrogate import GPSurrogate

D = torch.float64


@pytest.fixture(scope="module")
def fitted():
    """A GP on 80 noisy points of a smooth 3-objective problem in 4-D, plus a feasibility output.
    The noise keeps the posterior covariance of the baseline well conditioned: with (nearly)
    noise-free data its Cholesky factor, and with it the samples, move by ~1e-6 for a difference
    of 1e-13 in the covariance, in botorch's code as in ours."""
    rng = np.random.default_rng(0)
    x = rng.random((80, 4))
    y = np.column_stack([x[:, 0] + 0.3 * x[:, 1] ** 2, 1 - x[:, 0] + 0.2 * np.sin(4 * x[:, 2]),
                         (x[:, 1] - 0.5) ** 2 + 0.5 * x[:, 3], 0.6 - np.linalg.norm(x - 0.5, axis=1)])
    y += 0.05 * rng.standard_normal(y.shape)
    s = GPSurrogate()
    s.fit(x, y)
    return x, s


def _covar(posterior):
    return extract_batch_covar(posterior.distribution).to_dense()


@pytest.mark.parametrize("seed", range(6))
def test_partitioning_makes_botorchs_cells(seed):
    g = torch.Generator().manual_seed(seed)
    n = [1, 4, 20, 60, 120, 35][seed]
    Y = torch.rand(n, 3, dtype=D, generator=g)
    Y = Y / Y.norm(dim=-1, keepdim=True) * (0.9 + 0.2 * torch.rand(n, 1, dtype=D, generator=g))
    Y = torch.cat([Y, Y[: n // 3]])  # duplicates; some points dominated, some outside the reference
    ref = torch.full((3,), 0.2, dtype=D)
    ours, theirs = Partitioning(ref, Y=Y), FastNondominatedPartitioning(ref, Y=Y)
    assert torch.equal(ours.get_hypercell_bounds(), theirs.get_hypercell_bounds())
    assert torch.allclose(ours.compute_hypervolume(), theirs.compute_hypervolume())


def test_partitioning_of_no_point_better_than_the_reference_is_one_cell():
    ref = torch.zeros(3, dtype=D)
    Y = -torch.rand(5, 3, dtype=D)
    assert torch.equal(Partitioning(ref, Y=Y).get_hypercell_bounds(),
                       FastNondominatedPartitioning(ref, Y=Y).get_hypercell_bounds())


def test_posterior_is_the_models_and_reuses_the_baseline(fitted):
    x, s = fitted
    gp, fast = s.model, BaselineCachedGP(s.model, s.factor)
    B = torch.as_tensor(x[:30], dtype=D)
    theirs, ours = gp.posterior(B), fast.posterior(B)
    assert torch.allclose(ours.mean, theirs.mean, rtol=0, atol=1e-8)
    assert torch.allclose(_covar(ours), _covar(theirs), rtol=0, atol=1e-10)
    new = torch.rand(5, 2, 4, dtype=D)
    joint = torch.cat([B.expand(5, 30, 4), new], dim=-2)
    solves = []
    real_cross = fast._cross
    fast._cross = lambda X: (solves.append(X.shape), real_cross(X))[1]
    ours = fast.posterior(joint)
    assert solves == [torch.Size([5, 2, 4])]  # only the new rows were solved for
    theirs = gp.posterior(joint)
    assert torch.allclose(ours.mean, theirs.mean, rtol=0, atol=1e-8)
    assert torch.allclose(_covar(ours), _covar(theirs), rtol=0, atol=1e-10)
    other = torch.rand(3, 6, 4, dtype=D)  # no baseline in front: the whole joint posterior
    assert torch.allclose(_covar(fast.posterior(other)), _covar(gp.posterior(other)), rtol=0, atol=1e-10)
    assert solves[-1] == torch.Size([3, 6, 4])


def _acquisitions(x, s, constrained, pending=None):
    """botorch's qLogNEHVI on the model and ours on its cached form, from the same random state."""
    kwargs = dict(ref_point=[-1.5, -1.5, -1.5], X_baseline=torch.as_tensor(x, dtype=D), prune_baseline=True,
                  objective=WeightedMCMultiOutputObjective(weights=-torch.ones(3, dtype=D), outcomes=[0, 1, 2],
                                                           num_outcomes=4),
                  constraints=[lambda z: -z[..., 3]] if constrained else None)
    out = []
    for cls, model in ((qLogNoisyExpectedHypervolumeImprovement, s.model),
                       (FastqLogNEHVI, BaselineCachedGP(s.model, s.factor))):
        torch.manual_seed(7)
        acq = cls(model=model, sampler=SobolQMCNormalSampler(torch.Size([16]), seed=3), **kwargs)
        if pending is not None:
            acq.set_X_pending(pending)
        out.append(acq)
    return out


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("with_pending", [False, True])
def test_acquisition_values_and_gradients_are_botorchs(fitted, constrained, with_pending):
    x, s = fitted
    pending = torch.as_tensor(np.random.default_rng(1).random((3, 4)), dtype=D) if with_pending else None
    theirs, ours = _acquisitions(x, s, constrained, pending)
    assert type(ours.partitioning.box_decompositions[0]) is Partitioning
    assert torch.equal(ours.X_baseline, theirs.X_baseline)
    assert torch.allclose(ours.cell_lower_bounds, theirs.cell_lower_bounds, rtol=0, atol=1e-6)
    X = torch.as_tensor(np.random.default_rng(2).random((12, 1, 4)), dtype=D).requires_grad_(True)
    a = theirs(X)
    (ga,) = torch.autograd.grad(a.sum(), X)
    b = ours(X)
    (gb,) = torch.autograd.grad(b.sum(), X)
    assert a.max() > -10  # not all vanishing: the comparison means something
    assert torch.allclose(b, a, rtol=0, atol=1e-5)
    assert torch.allclose(gb, ga, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("constrained", [False, True])
def test_one_candidate_skips_botorchs_inclusion_exclusion_and_more_go_through_it(fitted, constrained, monkeypatch):
    from botorch.acquisition.multi_objective import logei

    x, s = fitted
    theirs, ours = _acquisitions(x, s, constrained)
    if logei._C is None:
        pytest.skip("botorch's fused log-HVI kernel did not build here: both take botorch's general path")
    X1 = torch.as_tensor(np.random.default_rng(4).random((5, 1, 4)), dtype=D)
    X2 = torch.as_tensor(np.random.default_rng(5).random((5, 2, 4)), dtype=D)
    a1, a2 = theirs(X1), theirs(X2)
    general = []
    original = qLogNoisyExpectedHypervolumeImprovement._compute_log_qehvi
    monkeypatch.setattr(qLogNoisyExpectedHypervolumeImprovement, "_compute_log_qehvi",
                        lambda self, samples, X=None: general.append(samples.shape[-2]) or original(self, samples, X))
    b1 = ours(X1)
    assert general == []  # one candidate per batch: our reduction alone
    b2 = ours(X2)
    assert general == [2]  # two: botorch's inclusion-exclusion
    assert torch.allclose(b1, a1, rtol=0, atol=1e-5) and torch.allclose(b2, a2, rtol=0, atol=1e-5)


def test_pruned_baseline_is_botorchs(fitted):
    x, s = fitted
    X = torch.as_tensor(x, dtype=D)
    obj = WeightedMCMultiOutputObjective(weights=-torch.ones(3, dtype=D), outcomes=[0, 1, 2], num_outcomes=4)
    ref = torch.full((3,), -1.5, dtype=D)
    for constraints in (None, [lambda z: -z[..., 3]]):
        torch.manual_seed(3)
        theirs = prune_inferior_points_multi_objective(s.model, X, ref, objective=obj, constraints=constraints)
        torch.manual_seed(3)
        ours = prune_baseline(BaselineCachedGP(s.model, s.factor), X, ref, obj, constraints)
        assert 0 < len(ours) < len(X)
        assert torch.equal(ours, theirs)


def test_non_dominated_is_botorchs_and_skips_the_surely_dominated():
    g = torch.Generator().manual_seed(0)
    centers = torch.rand(1, 400, 3, dtype=D, generator=g)
    Y = centers + 0.02 * torch.randn(64, 400, 3, dtype=D, generator=g)
    Y[:, 5] = Y[:, 4]  # a duplicate pair: neither dominates the other
    assert torch.equal(non_dominated(Y), is_non_dominated(Y, deduplicate=False))
    assert non_dominated(Y).any(dim=0).sum() < 100
