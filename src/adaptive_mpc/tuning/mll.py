"""Type-II maximum likelihood for a batch of independent exact GPs, with analytic gradients.

The model is botorch's ``SingleTaskGP`` as the surrogate builds it: per output a constant mean c,
a scaled squared-exponential ARD kernel s·exp(-½ Σ_d (x_d - x'_d)² / l_d²) and Gaussian noise σ²
with botorch's LogNormal prior on it, on the standardized outputs. The objective is exactly what
gpytorch's ``ExactMarginalLogLikelihood`` maximizes (the log marginal likelihood plus the noise
prior's log density, over n), summed over the outputs; its gradient is written out,

    ∂/∂θ log p(y) = ½ tr((α αᵀ - K⁻¹) ∂K/∂θ),  α = K⁻¹ (y - c),  ∂/∂c log p(y) = Σ α,

so one evaluation costs one batched Cholesky factorization and one inverse from it. Through
autograd the same gradient costs several times that (full triangular solves and their backward);
per L-BFGS-B iteration this is ~5x faster at 1000 points and ~20x at 50, where gpytorch's
per-call overhead dominates. The search runs in log space for s, l and σ² under L-BFGS-B bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from linear_operator.utils.errors import NanError, NotPSDError

DTYPE = torch.float64
NOISE_MIN = 1e-4  # botorch's lower bound on the inferred noise (of the standardized outcome)
NOISE_PRIOR = (-4.0, 1.0)  # botorch's LogNormal(loc, scale) prior on the noise
LOG_BOUNDS = {"lengthscale": (math.log(1e-2), math.log(1e3)), "outputscale": (math.log(1e-3), math.log(1e3)),
              "noise": (math.log(NOISE_MIN), math.log(10.0)), "constant": (-100.0, 100.0)}


@dataclass
class Hyper:
    """One output's hyperparameters."""

    lengthscale: np.ndarray  # (d,)
    outputscale: float
    noise: float
    constant: float

    def vector(self) -> np.ndarray:
        return np.concatenate([np.log(self.lengthscale), [math.log(self.outputscale), math.log(self.noise),
                                                          self.constant]])

    @classmethod
    def from_vector(cls, v: np.ndarray) -> "Hyper":
        return cls(np.exp(v[:-3]), float(math.exp(v[-3])), float(math.exp(v[-2])), float(v[-1]))

    @classmethod
    def default(cls, d: int) -> "Hyper":
        """gpytorch's and botorch's initial values: softplus(0) for the lengthscales and the output
        scale, the noise prior's mode exp(loc - scale²), a zero mean."""
        loc, scale = NOISE_PRIOR
        return cls(np.full(d, math.log(2.0)), math.log(2.0), math.exp(loc - scale**2), 0.0)


def _bounds(d: int) -> list[tuple[float, float]]:
    b = LOG_BOUNDS
    return [b["lengthscale"]] * d + [b["outputscale"], b["noise"], b["constant"]]


def _scaled_kernel(theta: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per row of theta: the inputs over the lengthscales (b, n, d), s R (b, n, n) and l, s, σ², c."""
    b, d = theta.shape[0], x.shape[1]
    ls, log_s, noise, c = theta[:, :d].exp(), theta[:, d], theta[:, d + 1].exp(), theta[:, d + 2]
    xs = x.unsqueeze(0) / ls.unsqueeze(1)  # (b, n, d)
    half = 0.5 * (xs**2).sum(-1) - 0.5 * log_s.view(b, 1)  # s R_ij = exp(xs_i·xs_j - half_i - half_j)
    # the n x n work in place, a few passes over (b, n, n): this is most of an evaluation's cost
    sr = xs @ xs.transpose(-1, -2)
    # log s - ½ |xs_i - xs_j|², at most log s (rounding), then s R
    sr.sub_(half.unsqueeze(-1)).sub_(half.unsqueeze(-2)).clamp_max_(log_s.view(b, 1, 1)).exp_()
    return xs, sr, noise, c


def _log_noise_prior(log_noise: torch.Tensor) -> torch.Tensor:
    loc, scale = NOISE_PRIOR
    return -log_noise - math.log(scale * math.sqrt(2 * math.pi)) - (log_noise - loc) ** 2 / (2 * scale**2)


def neg_mll(theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The value of ``neg_mll_and_grad`` alone, one Cholesky factorization per row and no inverse
    (about a third of an evaluation with the gradient); +inf for a row whose kernel matrix has no
    Cholesky factor or whose value is not finite."""
    b, n, d = y.shape[0], x.shape[0], x.shape[1]
    _, k, noise, c = _scaled_kernel(theta, x)
    k.diagonal(dim1=-2, dim2=-1).add_(noise.view(b, 1))
    chol, info = torch.linalg.cholesky_ex(k)
    r = (y - c.view(b, 1)).unsqueeze(-1)
    white = torch.linalg.solve_triangular(chol, r, upper=False)  # L^-1 r: r^T K^-1 r = |L^-1 r|^2
    log_det = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1).abs()).sum(-1)
    mll = (-0.5 * (white**2).sum((-1, -2)) - 0.5 * log_det - 0.5 * n * math.log(2 * math.pi)
           + _log_noise_prior(theta[:, d + 1]))
    value = -mll / n
    return torch.where((info == 0) & torch.isfinite(value), value, torch.full_like(value, math.inf))


def neg_mll_and_grad(theta: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-(log p(y) + log prior(σ²)) / n per output, and its gradient in theta.

    theta: (b, d + 3) rows [log l_1..l_d, log s, log σ², c]; x: (n, d); y: (b, n) standardized.
    Raises ``NotPSDError`` when a kernel matrix has no Cholesky factor.
    """
    b, n, d = y.shape[0], x.shape[0], x.shape[1]
    xs, sr, noise, c = _scaled_kernel(theta, x)
    diagonal = sr.diagonal(dim1=-2, dim2=-1)
    s_diagonal = diagonal.clone()
    diagonal.add_(noise.view(b, 1))  # K = s R + σ² I, in place of s R for the factorization
    chol, info = torch.linalg.cholesky_ex(sr)
    diagonal.copy_(s_diagonal)  # s R again, exactly
    if bool((info > 0).any()):
        raise NotPSDError("the kernel matrix is not positive definite")
    r = (y - c.view(b, 1)).unsqueeze(-1)  # (b, n, 1)
    alpha = torch.cholesky_solve(r, chol)
    k_inv = torch.cholesky_inverse(chol)
    log_det = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    loc, scale = NOISE_PRIOR
    log_noise = theta[:, d + 1]
    mll = -0.5 * (r * alpha).sum((-1, -2)) - 0.5 * log_det - 0.5 * n * math.log(2 * math.pi) + _log_noise_prior(log_noise)
    trace_w = (alpha**2).sum((-1, -2)) - torch.diagonal(k_inv, dim1=-2, dim2=-1).sum(-1)  # tr(alpha alpha^T - K^-1)
    m = k_inv.neg_().addcmul_(alpha, alpha.transpose(-1, -2))  # W = alpha alpha^T - K^-1, in place
    m.mul_(sr)  # M = W o (s R)
    rows = m.sum(-1)  # (b, n)
    grad = torch.empty_like(theta)
    # Σ_ij M_ij (xs_id - xs_jd)² = 2 Σ_i xs_id² rows_i - 2 xs_d^T M xs_d  (M symmetric)
    grad[:, :d] = 0.5 * (2 * (xs**2 * rows.unsqueeze(-1)).sum(1) - 2 * (xs * (m @ xs)).sum(1))
    grad[:, d] = 0.5 * m.sum((-1, -2))
    grad[:, d + 1] = 0.5 * noise * trace_w - 1 - (log_noise - loc) / scale**2
    grad[:, d + 2] = alpha.sum((-1, -2))
    value = -mll / n
    if not (torch.isfinite(value).all() and torch.isfinite(grad).all()):
        raise NanError("the marginal likelihood is not finite")
    return value, -grad / n


def fit_ml2(x: torch.Tensor, y: torch.Tensor, start: list[Hyper], maxiter: int | None = None,
            ftol: float | None = None) -> list[Hyper]:
    """Maximize every output's marginal likelihood from ``start``; y: (b, n) standardized targets.

    botorch's batched L-BFGS-B runs one independent optimization per output (its own line search
    and curvature pairs) and evaluates all outputs still running in one batched call.
    ``maxiter`` bounds the iterations and ``ftol`` is the relative-decrease test (botorch's defaults
    where ``None``).
    """
    from botorch.optim.batched_lbfgs_b import fmin_l_bfgs_b_batched

    d = x.shape[1]
    bounds = _bounds(d)
    v0 = np.clip(np.stack([h.vector() for h in start]), [lo for lo, _ in bounds], [hi for _, hi in bounds])

    def fun(v: np.ndarray, batch_indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
        value, grad = neg_mll_and_grad(torch.as_tensor(v, dtype=DTYPE), x, y[batch_indices])
        return value.numpy().astype(float), grad.numpy().astype(float)

    options = {"maxiter": maxiter} if maxiter is not None else {}
    if ftol is not None:
        options.update(ftol=ftol, factr=None)
    v, _, _ = fmin_l_bfgs_b_batched(fun, v0, bounds=bounds, pass_batch_indices=True, **options)
    return [Hyper.from_vector(np.asarray(row)) for row in v]


def best_start(x: torch.Tensor, y: torch.Tensor, *candidates: list[Hyper]) -> list[Hyper]:
    """Per output, whichever of the candidate starting points has the highest likelihood (a warm
    start from hyperparameters fitted on a few points can lie on the far side of a plateau, and one
    with a lengthscale pulled back from where it ran off may or may not be the better one)."""
    b = len(candidates[0])
    rows = np.stack([np.append(h.vector(), m) for c in candidates for m, h in enumerate(c)])  # theta, output
    # evaluated once per output and distinct start (a pulled-back start often equals its warm one)
    unique, index = np.unique(rows, axis=0, return_inverse=True)
    output = torch.as_tensor(unique[:, -1].astype(int))
    value = neg_mll(torch.as_tensor(unique[:, :-1], dtype=DTYPE), x, y[output])
    value = value[torch.as_tensor(index.reshape(-1))].view(len(candidates), b)
    best = torch.argmin(value, dim=0).tolist()  # the first of equal values; all +inf: the first candidate
    return [candidates[k][m] for m, k in enumerate(best)]
