"""The parts of a fast ask give what the library paths they replace give: the surrogate's own
predictions against gpytorch's posterior, the Thompson sample's fast form against botorch's
paths, the lazy greedy batch against recomputing every gain, and the optimizer's math on one
BLAS thread."""

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info

from adaptive_mpc.tuning.indicators import HV_REFERENCE, hypervolume, pareto_mask
from adaptive_mpc.tuning.optimizers import acquisitions, thompson, warps
from adaptive_mpc.tuning.optimizers.acquisitions import greedy_hypervolume_batch
from adaptive_mpc.tuning.optimizers.mobo import MOBO
from adaptive_mpc.tuning.optimizers.thompson import thompson_sample
from adaptive_mpc.tuning.surrogate import GPSurrogate, single_threaded


def _fitted(n=60, outputs=3, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.random((n, 5))
    y = np.c_[np.sin(3 * x[:, 0]) + x[:, 1], x[:, 2] * x[:, 3], np.cos(4 * x[:, 4]) + 0.05 * rng.standard_normal(n),
              x.sum(axis=1) - 2.5][:, :outputs]
    gp = GPSurrogate()
    gp.fit(x, 10 * y + 3)  # not standardized: the outcome transform is part of what must agree
    return gp, rng


@pytest.mark.parametrize("outputs", [3, 4])
def test_the_surrogates_predictions_are_gpytorchs_posterior(outputs):
    gp, rng = _fitted(outputs=outputs)
    xq = np.vstack([rng.random((30, 5)), gp.factor.x[:5].numpy()])  # away from and at the data
    mu, sd = gp.predict(xq)
    with torch.no_grad():
        post = gp.model.posterior(torch.as_tensor(xq))
        want_mu, want_sd = post.mean.numpy(), post.variance.clamp_min(0).sqrt().numpy()
    np.testing.assert_allclose(mu, want_mu, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(sd, want_sd, rtol=1e-6, atol=1e-7)
    one, some = gp.predict(xq, output=1), gp.predict(xq, output=[outputs - 1, 0])
    np.testing.assert_allclose(one[0], mu[:, 1], rtol=1e-9), np.testing.assert_allclose(one[1], sd[:, 1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(some[0], mu[:, [outputs - 1, 0]], rtol=1e-9)
    np.testing.assert_allclose(some[1], sd[:, [outputs - 1, 0]], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("n", [20, 300])
def test_the_fast_thompson_sample_is_botorchs_path(n):
    from botorch.sampling.pathwise import draw_matheron_paths

    gp, rng = _fitted(n=n, outputs=4)
    fn, fast = thompson_sample(gp.model, 7, gp.factor.chol)
    assert fast
    xq = rng.random((100, 5))
    got = fn(xq)
    # the same draw through botorch's own path evaluation (the same seed, the same weights)
    torch.manual_seed(7)
    with torch.no_grad():
        import functools

        from botorch.sampling.pathwise import draw_kernel_feature_paths

        paths = draw_matheron_paths(gp.model, torch.Size([1]),
                                    prior_sampler=functools.partial(draw_kernel_feature_paths,
                                                                    weight_generator=torch.randn))
        want = paths(torch.as_tensor(xq))[0].T.numpy()
    assert got.shape == (100, 4)
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-7 * np.abs(want).max())
    # a sample, not the mean: it differs from the posterior mean by about the posterior's spread
    mu, sd = gp.predict(xq)
    z = (got - mu) / sd
    assert 0.3 < np.std(z) < 3


def test_a_fast_form_that_disagrees_gives_botorchs_path_and_a_note(monkeypatch):
    real = thompson._fast_form

    def off(model, paths):
        f = real(model, paths)
        return lambda x: f(x) + 1e-3

    monkeypatch.setattr(thompson, "_fast_form", off)
    gp, rng = _fitted()
    fn, fast = thompson_sample(gp.model, 3, gp.factor.chol)
    assert not fast
    assert np.all(np.isfinite(fn(rng.random((10, 5)))))
    opt = MOBO(5, 0, acquisition="TSEMO", crash="VDP", batch="A")
    x = rng.random((12, 5))
    opt.tell(x, np.c_[x[:, 0], 1 - x[:, 0] ** 2, x[:, 1]], np.ones(12, dtype=bool))
    assert opt.ask(3).shape == (3, 5)
    assert any("botorch's paths" in note for note in opt.ask_notes), opt.ask_notes


def _greedy_by_recomputing(cand_x, cand_y, front, n, rng):
    """Every gain recomputed at every pick (the definition)."""
    inside = len(front) and np.any(np.all(front < HV_REFERENCE, axis=1))
    ref = HV_REFERENCE if inside or not len(front) else np.maximum(HV_REFERENCE, front.max(axis=0) + 0.1)
    current, left, chosen = front.reshape(-1, 3), list(range(len(cand_x))), []
    for _ in range(min(n, len(cand_x))):
        base = hypervolume(current, ref)
        gains = np.array([hypervolume(np.vstack([current, cand_y[i]]), ref) - base for i in left])
        pick = left[int(rng.integers(len(left)))] if gains.max() <= 0 else left[int(np.argmax(gains))]
        if gains.max() > 0:
            current = np.vstack([current, cand_y[pick]])
        chosen.append(pick)
        left.remove(pick)
    return cand_x[chosen]


@pytest.mark.parametrize("seed", range(40))
def test_the_lazy_greedy_batch_picks_what_recomputing_every_gain_picks(seed):
    rng = np.random.default_rng(seed)
    front = rng.random((int(rng.integers(0, 12)), 3)) * rng.choice([1.0, 1.5])
    cand_y = rng.random((int(rng.integers(1, 80)), 3)) * rng.choice([1.0, 1.3])
    cand_y = np.vstack([cand_y, cand_y[:3]])  # duplicates: the second copy gains nothing
    cand_x = np.arange(2.0 * len(cand_y)).reshape(-1, 2)
    n = int(rng.integers(1, 15))
    got = greedy_hypervolume_batch(cand_x, cand_y, front, n, np.random.default_rng(seed))
    want = _greedy_by_recomputing(cand_x, cand_y, front, n, np.random.default_rng(seed))
    np.testing.assert_array_equal(got, want)


def test_the_optimizers_math_runs_on_one_blas_thread():
    def blas_threads():
        return {lib["filepath"]: lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}

    before = blas_threads()
    with single_threaded():
        inside = blas_threads()
        assert torch.get_num_threads() == 1
    assert inside and all(v == 1 for v in inside.values()), inside
    assert blas_threads() == before



def test_the_log_likelihood_is_the_targets_gaussian_density_in_their_own_units():
    from scipy.stats import multivariate_normal

    gp, _ = _fitted(n=30, outputs=2)
    y = 10 * np.c_[np.sin(3 * gp.factor.x[:, 0].numpy()) + gp.factor.x[:, 1].numpy(),
                   (gp.factor.x[:, 2] * gp.factor.x[:, 3]).numpy()] + 3
    model, got = gp.model, gp.log_likelihood()
    with torch.no_grad():
        k = model.covar_module(gp.factor.x).to_dense() + model.likelihood.noise.reshape(2, 1, 1) * torch.eye(30)
        mean, std = model.outcome_transform.means.reshape(-1), model.outcome_transform.stdvs.reshape(-1)
        c = model.mean_module.constant.reshape(-1)
    for m in range(2):
        want = multivariate_normal(mean=np.full(30, float(mean[m] + std[m] * c[m].detach())),
                                   cov=float(std[m]) ** 2 * k[m].numpy()).logpdf(y[:, m])
        assert got[m] == pytest.approx(want, rel=1e-9)


def _warping(warp: str, n: int = 40, seed: int = 0) -> MOBO:
    """A TSEMO-VDPF told n runs, a fifth crashed, whose first objective spans two decades
    (multiplicative in x) and whose other two are smooth and additive, the third far out (around
    5: its logarithm's spread is a fifth of its own, which only the Jacobian accounts for)."""
    rng = np.random.default_rng(seed)
    x = rng.random((n, 5))
    y = np.c_[0.01 * np.exp(5 * x[:, 0] + x[:, 1]), 0.3 + 0.2 * x[:, 1] + 0.1 * np.sin(3 * x[:, 2]),
              5.0 + 1.0 * x[:, 3] - 0.5 * x[:, 4]]
    ok = rng.random(n) > 0.2
    y[~ok] = np.nan
    opt = MOBO(5, seed, crash="VDPF", warp=warp)
    opt.tell(x, y, ok, np.where(ok, 8400, 3000), np.where(ok, 0.5, np.nan))
    return opt


def test_the_warp_of_each_objective_is_the_one_of_higher_marginal_likelihood():
    opt = _warping("auto")
    assert opt.name == "TSEMO-A-VDPF-warp" and not opt.warp.logged.any()
    opt.warp.choose(opt._x, opt._y, opt._ok, [])
    assert opt.warp.logged.tolist() == [True, False, False]


def test_the_greedy_batch_of_a_warped_tsemo_reads_the_objectives_in_their_own_units(monkeypatch):
    seen = []
    real = acquisitions.greedy_hypervolume_batch

    def spy(cand_x, cand_y, front, n, rng):
        seen.append((cand_y, front))
        return real(cand_x, cand_y, front, n, rng)

    monkeypatch.setattr(acquisitions, "greedy_hypervolume_batch", spy)
    opt = _warping("auto")
    x = opt.ask(3)
    assert x.shape == (3, 5) and opt.ask_notes == [] and opt.warp.logged[0]
    (cand_y, front), = seen
    # the candidates' first objective down at its smallest values (0.01 to 0.05 in the data), not
    # at their logarithms (-4.6 to -3)
    assert -warps.WARP_OFFSET < cand_y[:, 0].min() < 0.1
    np.testing.assert_allclose(front, opt._y[opt._ok][pareto_mask(opt._y[opt._ok])])
    np.testing.assert_allclose(opt.warp.inverse(opt.warp.forward(opt._y[opt._ok])), opt._y[opt._ok])


@pytest.mark.parametrize("acquisition", ["EIM", "qLogNEHVI"])
def test_the_warps_are_offered_for_tsemo_alone(acquisition):
    from adaptive_mpc.errors import ConfigError

    with pytest.raises(ConfigError, match="offered for TSEMO"):
        MOBO(5, 0, acquisition=acquisition, batch="1", crash="VDP", warp="auto")


def test_the_warp_is_chosen_at_every_ask_up_to_100_finished_runs_then_as_they_grow_by_a_quarter():
    opt = _warping("auto", n=240)  # about 190 finished
    ok = np.flatnonzero(opt._ok)
    fits = []
    real = opt.warp.model.fit
    opt.warp.model.fit = lambda x, y: (fits.append(len(x)), real(x, y))[1]
    for finished in (4, 5, 60, 99, 100, 110, 124, 125, 130, 157):
        opt._ok[:] = False
        opt._ok[ok[:finished]] = True
        opt.warp.choose(opt._x, opt._y, opt._ok, [])
    # 4: too few; 5 to 99 at every ask; then 100 and 110 below 1.25 x 99, 124 above it, 125 and
    # 130 below 1.25 x 124 = 155, 157 above it
    assert fits == [5, 60, 99, 124, 157], fits
    assert warps.WARP_EVERY_ASK == 100 and warps.WARP_RECHOOSE_GROWTH == 0.25
