"""One Thompson sample of the surrogate's GPs as a function on numpy arrays (TSEMO's inner problem).

The sample is botorch's pathwise one (Wilson et al. 2020, ``draw_matheron_paths``): a prior drawn
from 1024 random Fourier features per output plus its Matheron update through the training data,

    f(x) = c + sqrt(2 s / D) Σ_j (w_j sin(ω_j·x/ℓ) + w_{j+D/2} cos(ω_j·x/ℓ)) + s Σ_i v_i k(x, x_i),

then un-standardized. The weights w are drawn i.i.d. normal (botorch's default draws them as one
scrambled Sobol point of dimension 1024 per output, which costs ~45 ms per draw and buys nothing
for a single sample). NSGA-II evaluates the sample ~50 times per ask; botorch's path modules
recompute the kernels' constrained parameters and build linear operators on every call, ~2.8 ms
for a population of 100 at n = 50, most of an ask. ``thompson_sample`` therefore reads the drawn
sample's arrays once and evaluates it with one sine per frequency (a sin θ + b cos θ = r sin(θ + φ))
in a few batched torch operations (~0.8 ms). The fast form is checked against botorch's own path on
probe points at every draw; where it disagrees (a model or botorch that it does not describe) the
botorch path is used as it is.
"""

from __future__ import annotations

import functools
from typing import Callable

import numpy as np
import torch
from botorch.models import SingleTaskGP
from botorch.sampling.pathwise import draw_kernel_feature_paths, draw_matheron_paths, gaussian_update

from adaptive_mpc.tuning.mll import DTYPE

PROBES = 16  # random points of the unit box on which the fast form must reproduce botorch's path
#: agreement required there, relative to the largest value: rounding differs (~1e-13 at n = 50, a
#: few 1e-10 at n = 1000, where the update's weights are large), a wrong reading of the sample by O(1)
TOLERANCE = 1e-7

SampleFn = Callable[[np.ndarray], np.ndarray]


def thompson_sample(model: SingleTaskGP, seed: int, chol: torch.Tensor | None = None) -> tuple[SampleFn, bool]:
    """One posterior sample of every output of ``model`` (a batched SingleTaskGP with a
    ScaleKernel(RBF) and a Standardize outcome transform, as the surrogate builds it):
    ``fn(x (n, d)) -> (n, outputs)``, and whether the fast form evaluates it. ``chol``: the
    Cholesky factor of the model's K + σ² I where it is at hand (the surrogate's ``Factor``),
    which the pathwise update would otherwise compute again."""
    torch.manual_seed(seed)
    with torch.no_grad():
        paths = draw_matheron_paths(
            model, sample_shape=torch.Size([1]),
            prior_sampler=functools.partial(draw_kernel_feature_paths, weight_generator=torch.randn),
            update_strategy=gaussian_update if chol is None else functools.partial(gaussian_update, scale_tril=chol))

        def botorch_fn(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return paths(torch.as_tensor(x, dtype=DTYPE))[0].T.numpy()  # (1, outputs, n) -> (n, outputs)

        try:
            fast = _fast_form(model, paths)
        except (AttributeError, IndexError, TypeError, RuntimeError):  # not the structure it reads
            return botorch_fn, False
        d = model.train_inputs[0].shape[-1]
        probe = torch.rand(PROBES, d, dtype=DTYPE, generator=torch.Generator().manual_seed(seed))
        want, got = paths(probe)[0].T, fast(probe)
        if got.shape != want.shape or not bool(((got - want).abs() <= TOLERANCE * (1 + want.abs().max())).all()):
            return botorch_fn, False

    def fast_fn(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return fast(torch.as_tensor(x, dtype=DTYPE)).numpy()

    return fast_fn, True


def _fast_form(model: SingleTaskGP, paths) -> Callable[[torch.Tensor], torch.Tensor]:
    prior, update = paths.paths["prior_paths"], paths.paths["update_paths"]
    features = prior.feature_map
    ls = model.covar_module.base_kernel.lengthscale.detach()  # (m, 1, d)
    s = model.covar_module.outputscale.detach().reshape(-1)  # (m,)
    omega = features.weight / ls  # (m, D/2, d): the frequencies on the unit box
    half = omega.shape[-2]
    w = prior.weight.reshape(len(s), 2 * half)
    amp = (s.sqrt() * (1.0 / half) ** 0.5).unsqueeze(-1)  # sqrt(s) sqrt(2 / D)
    a, b = amp * w[:, :half], amp * w[:, half:]
    r, phi = torch.sqrt(a**2 + b**2).unsqueeze(-1), torch.atan2(b, a).unsqueeze(1)  # (m, D/2, 1), (m, 1, D/2)
    c = model.mean_module.constant.detach().reshape(-1, 1)
    points = update.feature_map.points
    points = points.expand(len(s), *points.shape[-2:])  # (m, n, d)
    z = (points / ls).transpose(-1, -2).contiguous()  # (m, d, n)
    zz = (z**2).sum(-2).unsqueeze(1)  # (m, 1, n)
    v = (update.weight.reshape(len(s), -1) * s.unsqueeze(-1)).unsqueeze(-1)  # (m, n, 1)
    mean = model.outcome_transform.means.reshape(-1, 1)
    std = model.outcome_transform.stdvs.reshape(-1, 1)
    omega_t, inv_ls = omega.transpose(-1, -2).contiguous(), 1.0 / ls

    def fast(x: torch.Tensor) -> torch.Tensor:
        xb = x.expand(len(s), *x.shape)  # (m, q, d)
        out = (torch.baddbmm(phi, xb, omega_t).sin_() @ r).squeeze(-1)  # the prior, (m, q)
        xs = xb * inv_ls
        d2 = torch.baddbmm(zz, xs, z, alpha=-2.0).add_((xs**2).sum(-1, keepdim=True)).clamp_min_(0.0)
        out += (d2.mul_(-0.5).exp_() @ v).squeeze(-1)  # the update
        return ((out + c) * std + mean).T

    return fast
