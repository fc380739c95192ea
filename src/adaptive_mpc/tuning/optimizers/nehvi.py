"""qLogNEHVI's costs at many points, taken off without changing what it computes.

botorch's qLogNEHVI (``qLogNoisyExpectedHypervolumeImprovement``; 3 objectives, a batch of 10 by
sequential greedy, 32 QMC samples) spent ~540 s of an ask at 1000 points in three places:

- **The joint posterior over (baseline, X) at every evaluation.** Its forward asks the model for
  the posterior of the pruned baseline and the candidates together, so gpytorch solves the
  kernel matrix against all of them (~170 rows at 1000 points) although only the candidates'
  rows are new: the baseline's rows are the same at every evaluation of an ask (botorch's code
  marks this as a TODO). ``BaselineCachedGP`` is the fitted model with that posterior computed
  from the model's own kernel, mean, outcome transform and factorization (``surrogate.Factor``),
  keeping the baseline's part from the call that computed it: a forward costs the candidates'
  rows alone.
- **The box decompositions.** One per QMC sample, redone at every point of the sequential greedy,
  each a Python loop of small tensor operations per Pareto point and per cell (botorch's
  ``FastNondominatedPartitioning``, Lacour et al. 2017, applied twice). ``Partitioning`` runs
  the same algorithm on numpy arrays, in the same order (so the same cells in the same order),
  for all samples of an update in one pass, with the cells' bounds taken in one vectorized step.
- **The baseline's pruning**: a dominance check of every pair of points in each of 2048 samples.
  ``prune_baseline`` keeps botorch's samples and result and compares only the pairs that can
  dominate each other in some sample (``non_dominated``).

``FastqLogNEHVI`` is botorch's acquisition with that partitioning, and with one candidate per
batch (the sequential greedy's) its log-HVI without the inclusion-exclusion steps that are the
identity there. ``BaselineCachedGP`` computes the surrogate's ScaleKernel(RBF) itself, without
gpytorch's kernel layers. All of it is exact: the tests compare posteriors, cells, pruned
baselines, acquisition values and gradients with botorch's own.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from botorch.acquisition.multi_objective import logei
from botorch.acquisition.multi_objective.logei import qLogNoisyExpectedHypervolumeImprovement
from botorch.models.gpytorch import GPyTorchModel
from botorch.sampling.get_sampler import get_sampler
from botorch.utils.objective import compute_feasibility_indicator, compute_smoothed_feasibility_indicator
from botorch.posteriors.gpytorch import GPyTorchPosterior
from botorch.utils.multi_objective.box_decompositions.non_dominated import FastNondominatedPartitioning
from botorch.utils.safe_math import logmeanexp, logsumexp
from gpytorch.distributions import MultitaskMultivariateNormal
from gpytorch.kernels import RBFKernel, ScaleKernel
from linear_operator.operators import BlockDiagLinearOperator, CatLinearOperator, DenseLinearOperator, to_linear_operator

from adaptive_mpc.tuning.surrogate import Factor

__all__ = ["BaselineCachedGP", "FastqLogNEHVI", "Partitioning", "local_upper_bounds", "non_dominated", "prune_baseline"]


# -- box decompositions ----------------------------------------------------------------------------
def local_upper_bounds(U0: np.ndarray, Z0: np.ndarray, point_sets: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Lacour et al. (2017), Algorithm 1 (minimization): for each set of points, the local upper
    bounds U (k, m) and their defining points Z (k, m, m) after adding its points in turn to the
    bounds U0, Z0. botorch's ``update_local_upper_bounds_incremental`` step for step, on numpy
    arrays and for all sets at once (step t adds the t-th point of every set): the same bounds
    in the same order. The sets' bounds share one array, each row tagged with its set. A
    replaced bound is marked dead in place (-inf: no point lies below it) and the new ones are
    appended, which keeps botorch's order (the bounds kept, then the new ones by component and
    by the bound they replace)."""
    S, (k0, m) = len(point_sets), U0.shape
    steps = max((len(p) for p in point_sets), default=0)
    points = np.full((steps, S, m), np.inf)  # a set out of points adds +inf: below no bound
    for i, p in enumerate(point_sets):
        points[: len(p), i] = p
    k = S * k0
    cap = 4 * k + 64
    UU, ZZ, owner = np.empty((cap, m)), np.empty((cap, m, m)), np.empty(cap, dtype=np.intp)
    UU[:k], ZZ[:k], owner[:k] = np.tile(U0, (S, 1)), np.tile(Z0, (S, 1, 1)), np.repeat(np.arange(S), k0)
    diagonal = np.eye(m, dtype=bool)
    for t in range(steps):
        z_of = points[t][owner[:k]]  # each bound's set's point
        inside = np.flatnonzero((UU[:k] > z_of).all(axis=-1))  # the search zones that contain it
        if not len(inside):
            continue
        A, A_Z, z = UU[inside], ZZ[inside], z_of[inside]
        # for each component j, the largest j-th component of the bound's other defining points
        others_max = np.where(diagonal, -np.inf, A_Z).max(axis=-2)  # (a, m)
        j, a = np.nonzero((z >= others_max).T)  # botorch's order: by component, then by bound
        r = len(a)
        if k + r > cap:  # drop the dead rows, and grow
            keep = np.flatnonzero(~np.isneginf(UU[:k]).all(axis=-1))
            UU, ZZ, owner = UU[keep], ZZ[keep], owner[keep]
            inside = np.searchsorted(keep, inside)
            k = len(keep)
            cap = 2 * (k + r) + 64
            UU, ZZ, owner = (np.resize(UU, (cap, m)), np.resize(ZZ, (cap, m, m)), np.resize(owner, cap))
        rows = np.arange(k, k + r)
        UU[rows] = A[a]
        UU[rows, j] = z[a, j]
        # the defining points: the bound's own for the other components (their j-th
        # components are <= z[j] by the test above), the point for component j
        ZZ[rows] = A_Z[a]
        ZZ[rows, j] = z[a]
        owner[rows] = owner[inside[a]]
        UU[inside] = -np.inf
        k += r
    alive = np.flatnonzero(~np.isneginf(UU[:k]).all(axis=-1))
    by_set = alive[np.argsort(owner[alive], kind="stable")]
    ends = np.cumsum(np.bincount(owner[alive], minlength=S))
    return [(UU[rows], ZZ[rows]) for rows in np.split(by_set, ends[:-1])]


def _initial_bounds(upper: np.ndarray, lower: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One local upper bound at ``upper``, its dummy defining points at ``lower`` (Lacour's ẑ)."""
    m = len(upper)
    Z = np.broadcast_to(lower, (1, m, m)).copy()
    Z[0, np.arange(m), np.arange(m)] = upper
    return upper[None, :].copy(), Z


def _decompose(neg_ref: np.ndarray, ref: np.ndarray, fronts: list[np.ndarray]) -> list[tuple]:
    """botorch's two passes for each front (minimization of -Y): the local upper bounds U, Z of the
    front, then those U2, Z2 of -U as a front with the reference point at +inf."""
    m = len(ref)
    first = local_upper_bounds(*_initial_bounds(neg_ref, np.full(m, -np.inf)), fronts)
    second = local_upper_bounds(*_initial_bounds(np.full(m, np.inf), ref), [-U for U, _ in first])
    return [(U, Z, U2, Z2) for (U, Z), (U2, Z2) in zip(first, second)]


class Partitioning(FastNondominatedPartitioning):
    """botorch's ``FastNondominatedPartitioning`` (maximization; internally minimization of -Y)
    with its two passes of Lacour's algorithm and the cell bounds computed on numpy arrays: the
    same local upper bounds, defining points and cells, in the same order. Made with a ``group``
    (a list), it waits for the others made with it and computes them all in one pass of each
    when any of them is first read (qLogNEHVI makes one per QMC sample, then reads them all).
    Two objectives take botorch's own two-dimensional partitioning, which botorch prefers there."""

    _waiting = False

    def __init__(self, ref_point: torch.Tensor, Y: torch.Tensor | None = None, group: list | None = None):
        self._group = group
        super().__init__(ref_point=ref_point, Y=Y)

    def _partition_space(self) -> None:
        if len(self.batch_shape) > 0:
            raise NotImplementedError("_partition_space does not support batch dimensions.")
        if self._group is not None:
            self._waiting = True
            self._group.append(self)
        else:
            self._computed(*_decompose(*self._refs(), [self._neg_pareto_Y.detach().numpy()])[0])

    def _refs(self) -> tuple[np.ndarray, np.ndarray]:
        return self._neg_ref_point.detach().numpy(), self.ref_point.detach().numpy()

    def _computed(self, U, Z, U2, Z2) -> None:
        dtype = self.Y.dtype
        self.register_buffer("_U", torch.as_tensor(U, dtype=dtype))
        self._Z = torch.as_tensor(Z, dtype=dtype)
        self._U2, self._Z2 = torch.as_tensor(U2, dtype=dtype), torch.as_tensor(Z2, dtype=dtype)
        inf = np.full(self.num_outcomes, np.inf)
        self.hypercell_bounds = torch.as_tensor(partition_bounds(Z2, U2, inf), dtype=dtype)
        self._waiting = False

    def _settle(self) -> None:
        """Compute the group's waiting partitionings (all with one reference point) together."""
        if not self._waiting:
            return
        group = [p for p in self._group if p._waiting]
        self._group.clear()
        for refs in {tuple(p._refs()[0]) for p in group}:
            members = [p for p in group if tuple(p._refs()[0]) == refs]
            parts = _decompose(*members[0]._refs(), [p._neg_pareto_Y.detach().numpy() for p in members])
            for p, part in zip(members, parts):
                p._computed(*part)

    def get_hypercell_bounds(self) -> torch.Tensor:
        self._settle()
        return super().get_hypercell_bounds()

    def compute_hypervolume(self) -> torch.Tensor:
        self._settle()
        return super().compute_hypervolume()

    def update(self, Y: torch.Tensor) -> None:
        self._settle()
        super().update(Y)

    def _get_partitioning(self) -> None:  # botorch's update() after new Pareto points: the second pass
        m = self.num_outcomes
        (U2, Z2), = local_upper_bounds(*_initial_bounds(np.full(m, np.inf), self._refs()[1]),
                                       [-self._U.detach().numpy()])
        self._computed(self._U.detach().numpy(), self._Z.detach().numpy(), U2, Z2)


def partition_bounds(Z: np.ndarray, U: np.ndarray, ref_point: np.ndarray) -> np.ndarray:
    """Lacour et al. (2017), Eq. 2 (botorch's ``get_partition_bounds``, vectorized): the (2, cells, m)
    lower and upper vertices of the cell of each local upper bound, empty cells dropped."""
    m = U.shape[-1]
    lower = np.empty_like(U)
    lower[:, 0] = Z[:, 0, 0]
    for j in range(1, m):
        lower[:, j] = Z[:, :j, j].max(axis=-1)
    upper = U.copy()
    upper[:, 0] = ref_point[0]
    bounds = np.stack([lower, upper])
    return bounds[:, ~(bounds[1] <= bounds[0]).any(axis=-1)]


class FastqLogNEHVI(qLogNoisyExpectedHypervolumeImprovement):
    """botorch's qLogNEHVI with ``Partitioning`` for its box decompositions (no ``alpha``: the
    exact decomposition botorch would make), the QMC samples' decompositions of each update
    computed together."""

    @property
    def p_class(self):
        cls = self._p_class
        if cls is not Partitioning:
            return cls
        if "_partition_group" not in self.__dict__:
            self._partition_group = []
        return functools.partial(Partitioning, group=self._partition_group)

    @p_class.setter
    def p_class(self, cls) -> None:
        # botorch's __init__ sets its class (before the first decomposition): the exact one is ours
        self._p_class = Partitioning if cls is FastNondominatedPartitioning else cls

    def _compute_log_qehvi(self, samples: torch.Tensor, X: torch.Tensor | None = None) -> torch.Tensor:
        """botorch's log-HVI for one candidate per batch (q = 1, what the sequential greedy asks)
        on its fused C++ kernel, without the steps that are the identity there: the inclusion-
        exclusion has one subset of one point, so botorch's log-sum over subsets, its log-plus
        with the even terms (-inf) and its log-difference with them return their input. The log
        areas summed over the cells and averaged over the samples are botorch's (same functions,
        same order). Anything else (q > 1, no fused kernel, ``fat`` off) is botorch's."""
        if samples.shape[-2] != 1 or logei._C is None or not self.fat or samples.device.type != "cpu" \
                or self.cell_lower_bounds.ndim != 3:
            return super()._compute_log_qehvi(samples, X=X)
        obj = self.objective(samples, X=X)  # (mc, *batch, 1, m)
        batch = obj.shape[:-2]
        lower, upper = self.cell_lower_bounds, self.cell_upper_bounds  # (mc, cells, m)
        shape = (lower.shape[0], *[1] * (len(batch) - 1), *lower.shape[1:])
        lower = lower.view(shape).expand(*batch, *lower.shape[1:])
        upper = upper.view(shape).expand(*batch, *upper.shape[1:])
        log_areas = logei._FusedLogAreas.apply(obj.unsqueeze(-3), lower, upper, self.tau_relu, self.tau_max)
        log_areas = log_areas.squeeze(-1)  # (mc, *batch, cells)
        if self.constraints is not None:
            log_feas = compute_smoothed_feasibility_indicator(constraints=self.constraints, samples=samples,
                                                              eta=self.eta, log=True, fat=self.fat)  # (mc, *batch, 1)
            log_areas = log_areas + log_feas
        return logmeanexp(logsumexp(log_areas, dim=-1), dim=0)


# -- the baseline's pruning ------------------------------------------------------------------------
def prune_baseline(model, X: torch.Tensor, ref_point: torch.Tensor, objective, constraints=None,
                   num_samples: int = 2048) -> torch.Tensor:
    """The points of X with a nonzero probability (under ``num_samples`` joint posterior samples) of
    being Pareto optimal, feasible and better than ``ref_point``: botorch's
    ``prune_inferior_points_multi_objective`` (the same samples, the same points), with its
    dominance check (``non_dominated``) restricted to where it can change anything."""
    with torch.no_grad():
        posterior = model.posterior(X)
        samples = get_sampler(posterior, sample_shape=torch.Size([num_samples]))(posterior)
        obj = objective(samples, X=X)
        infeasible = ~compute_feasibility_indicator(constraints=constraints, samples=samples)
        if infeasible.any():
            obj[infeasible] = ref_point
        pareto = non_dominated(obj) & (obj > ref_point).all(dim=-1)
    return X[pareto.any(dim=0).nonzero().view(-1)]


def non_dominated(Y: torch.Tensor) -> torch.Tensor:
    """botorch's ``is_non_dominated(Y, deduplicate=False)`` (maximization) for Y (samples, n, m),
    with fewer comparisons. Over all samples, each point has its smallest and largest values
    ``lo`` and ``hi``. A point j can dominate a point i in some sample only if ``hi_j >= lo_i``
    in every component, so only such pairs are compared. A point whose ``hi`` lies below
    another's ``lo`` in every component is dominated in every sample (and what it dominates,
    that other point dominates too), so it is not compared at all."""
    lo, hi = Y.min(dim=0).values, Y.max(dim=0).values  # (n, m)
    n = Y.shape[-2]
    mask = torch.zeros(Y.shape[:-1], dtype=torch.bool)
    surely = torch.zeros(n, dtype=torch.bool)
    for i in range(0, n, 256):  # (256, n, m) comparisons at a time
        surely[i : i + 256] = (lo[None, :, :] > hi[i : i + 256, None, :]).all(dim=-1).any(dim=-1)
    alive = (~surely).nonzero().view(-1)
    lo, hi, Ya = lo[alive], hi[alive], Y[:, alive]
    can = (hi[None, :, :] >= lo[:, None, :]).all(dim=-1)  # can[i, j]: j may dominate i somewhere
    can.fill_diagonal_(False)
    for i in range(len(alive)):
        rivals = Ya[:, can[i]]  # (samples, k, m)
        yi = Ya[:, i : i + 1]
        dominated = ((rivals >= yi).all(dim=-1) & (rivals > yi).any(dim=-1)).any(dim=-1)
        mask[:, alive[i]] = ~dominated
    return mask


# -- the posterior with the baseline's part kept ---------------------------------------------------
class BaselineCachedGP(GPyTorchModel):
    """A fitted batched multi-output ``SingleTaskGP`` (one output per batch, ``Standardize``d
    outcomes) whose noise-free posterior keeps the part of the last non-batched query ``B``: for
    X = [B; X_new] (batched, as qLogNEHVI's forward asks) only X_new's rows are computed. The
    posterior is the model's (same kernel, mean, noise and factorization as ``Factor``), in the
    outcomes' units, as a ``MultitaskMultivariateNormal`` over independent outputs."""

    _num_outputs: int

    def __init__(self, gp, factor: Factor):
        super().__init__()
        self.gp, self.factor = gp, factor
        self._num_outputs = gp.num_outputs
        t = gp.outcome_transform  # Standardize: y = mean + std f
        self._y_mean = t.means.reshape(-1).detach()
        self._y_std = t.stdvs.reshape(-1).detach()
        self._var_scale = (self._y_std**2)[:, None, None]  # the covariances' (m, 1, 1)
        self._cache: dict | None = None
        k = gp.covar_module  # the surrogate's ScaleKernel(RBFKernel), computed here without gpytorch's layers
        if not (type(k) is ScaleKernel and type(k.base_kernel) is RBFKernel and k.active_dims is None
                and k.base_kernel.active_dims is None):
            raise TypeError(f"BaselineCachedGP computes a ScaleKernel(RBFKernel), not {type(k).__name__}")
        self._lengthscale = k.base_kernel.lengthscale.detach()  # (m, 1, d)
        self._outputscale = k.outputscale.detach().reshape(-1, 1, 1)  # (m, 1, 1)
        self._x_scaled = factor.x / self._lengthscale  # (m, n, d)

    def _scaled(self, X: torch.Tensor) -> torch.Tensor:
        """(..., q, d) -> (..., m, q, d): the points over each output's lengthscales."""
        return X.unsqueeze(-3) / self._lengthscale

    def _kernel(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """The model's kernel (..., m, q, k) between scaled points a (..., m, q, d) and b (..., m, k, d):
        gpytorch's ScaleKernel(RBFKernel), outputscale exp(-|a - b|^2 / 2), computed directly
        (gpytorch's layers cost ~2 ms a call, its lazy tensors more in the backward pass)."""
        d2 = (a.unsqueeze(-2) - b.unsqueeze(-3)).square().sum(-1)
        return self._outputscale * torch.exp(-0.5 * d2)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size([])

    def _cross(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """k(T, X) solved against the factor, and the posterior mean (..., m, q) in standardized
        units. The solves are (m, n, B q): one per output with every batch's and point's column
        (batched right-hand sides, or products with the baseline's (m, n, P), would broadcast the
        n x n factor or the baseline's part to each batch: a copy of it per batch)."""
        gp, f = self.gp, self.factor
        k = self._kernel(self._scaled(X), self._x_scaled)  # (..., m, q, n)
        mean = gp.mean_module(X.unsqueeze(-3)) + (k @ f.alpha).squeeze(-1)
        m, q, n = k.shape[-3:]
        cols = k.reshape(-1, m, q, n).permute(1, 3, 0, 2).reshape(m, n, -1)
        return torch.linalg.solve_triangular(f.chol, cols, upper=False), mean

    @staticmethod
    def _unfold(t: torch.Tensor, batch: torch.Size, q: int) -> torch.Tensor:
        """(m, B q, k) -> (*batch, m, q, k)."""
        m, _, k = t.shape
        return t.reshape(m, -1, q, k).permute(1, 0, 2, 3).reshape(*batch, m, q, k)

    def _own(self, X: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The posterior covariance of each batch of X with itself, (..., m, q, q), standardized."""
        batch, (q, _) = X.shape[:-2], X.shape[-2:]
        vb = self._unfold(v.transpose(-1, -2), batch, q)  # (..., m, q, n)
        a = self._scaled(X)
        return self._kernel(a, a) - vb @ vb.transpose(-1, -2)

    def posterior(self, X: torch.Tensor, output_indices=None, observation_noise=False,
                  posterior_transform=None, **kwargs) -> GPyTorchPosterior:
        if output_indices is not None or observation_noise is not False or posterior_transform is not None:
            return self.gp.posterior(X, output_indices=output_indices, observation_noise=observation_noise,
                                     posterior_transform=posterior_transform, **kwargs)
        c = self._cache
        P = 0 if c is None else c["x"].shape[0]
        if X.dim() > 2 and c is not None and X.shape[-2] > P and torch.equal(
                X[..., :P, :].detach(), c["x"].expand(*X.shape[:-2], P, X.shape[-1])):
            mean, cov = self._extended(X[..., P:, :], c)
        else:
            mean, cov = self._joint(X)
        mean = mean * self._y_std[:, None] + self._y_mean[:, None]  # (..., m, q)
        # independent outputs, not interleaved: what botorch's batched multi-output models give
        covar = BlockDiagLinearOperator(to_linear_operator(cov), block_dim=-3)
        return GPyTorchPosterior(MultitaskMultivariateNormal(mean.transpose(-1, -2), covar, interleaved=False))

    # both in standardized units for the mean, in the outcomes' for the covariance
    def _joint(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v, mean = self._cross(X)
        cov = self._own(X, v) * self._var_scale
        if X.dim() == 2:  # a baseline (qLogNEHVI asks for it alone first): keep its part
            self._cache = {"x": X.detach().clone(), "x_scaled": self._scaled(X.detach()), "v": v.detach(),
                           "mean": mean.detach(), "cov": cov.detach()}
        return mean, cov

    def _extended(self, Xn: torch.Tensor, c: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The joint posterior of [B; Xn] from B's kept part and Xn's rows."""
        batch, q, P = Xn.shape[:-2], Xn.shape[-2], c["x"].shape[0]
        v, mean_n = self._cross(Xn)  # v: (m, n, B q)
        k_nb = self._kernel(self._scaled(Xn), c["x_scaled"])  # (..., m, q, P)
        cov_nb = (k_nb - self._unfold(v.transpose(-1, -2) @ c["v"], batch, q)) * self._var_scale
        cov_nn = self._own(Xn, v) * self._var_scale
        # lazily joined: botorch reads the new rows (the baseline's block stays one copy)
        top = CatLinearOperator(DenseLinearOperator(c["cov"].expand(*batch, -1, P, P)),
                                DenseLinearOperator(cov_nb.transpose(-1, -2)), dim=-1)
        cov = CatLinearOperator(top, DenseLinearOperator(torch.cat([cov_nb, cov_nn], dim=-1)), dim=-2)
        mean = torch.cat([c["mean"].expand(*batch, -1, P), mean_n], dim=-1)
        return mean, cov
