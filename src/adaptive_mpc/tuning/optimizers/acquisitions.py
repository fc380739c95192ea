"""The acquisitions a MOBO picks its batch with, from GPs of the m objectives (and of feasibility):

- TSEMO (Bradford et al. 2018): one pathwise Thompson sample per output (botorch Matheron paths,
  evaluated in ``thompson``'s fast form), NSGA-II on the sampled functions (``sample_nsga2``:
  pymoo's operators and sorting on arrays, ~5x faster than pymoo's object-based loop there), then
  greedy selection from the final population of the point with the largest hypervolume
  improvement over the current front (lazily: the hypervolume is submodular);
- EIM: the Euclidean expected-improvement matrix of Zhan et al. (2017), one point per ask;
- qLogNEHVI (botorch): batch noisy expected hypervolume improvement, sequential greedy; its
  posterior, pruning and box decompositions in ``nehvi``'s faster exact forms.

With a feasibility model (output m, feasible where >= 0), TSEMO draws its Thompson sample with the
objectives', runs NSGA-II under the constraint that the sampled feasibility is >= 0, and keeps the
candidates whose posterior probability of feasibility is at least ``FEASIBLE_PROBABILITY``, so
that its candidates avoid where crashes are (not only what they cost). Where no candidate is that
likely feasible (the sample's front runs along its own crash boundary; on a crash-ball problem this
was about half the asks) it takes the batch's number of the sample-feasible candidates most likely
feasible; it took all sample-feasible ones before, and their crashes came in pairs. qLogNEHVI takes
it as an outcome constraint (botorch's constrained acquisition).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import torch
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.problem import Problem
from pymoo.optimize import minimize
from scipy.stats import norm

from adaptive_mpc.tuning.indicators import hypervolume, reference_point
from adaptive_mpc.tuning.optimizers.sample_nsga2 import nsga2
from adaptive_mpc.tuning.optimizers.thompson import thompson_sample
from adaptive_mpc.tuning.optimizers.warps import Warp
from adaptive_mpc.tuning.surrogate import DTYPE, GPSurrogate

#: TSEMO with a feasibility model keeps candidates with P(feasibility >= 0) at least this (posterior
#: mean >= 1.64 sd)
FEASIBLE_PROBABILITY = 0.95
QMC_SAMPLES = 32  # qLogNEHVI: one box decomposition per sample and batch point dominates its cost


@dataclass(frozen=True)
class Fitted:
    """What an acquisition proposes from.

    Attributes:
        surrogate: GPs fitted on all told points: outputs 0..m-1 the objectives in ``warp``'s units,
            and where ``constrained`` output m the feasibility (a run finishes where it is >= 0).
        n_objectives: m.
        constrained: whether output m is there.
        warp: how the objectives' GPs see them.
        front: (k, m) the current Pareto front, in the objectives' own units.
        x: (n, d) the told points, in the unit box.
    """

    surrogate: GPSurrogate
    n_objectives: int
    constrained: bool
    warp: Warp
    front: np.ndarray
    x: np.ndarray

    @property
    def dim(self) -> int:
        return self.x.shape[1]


class Acquisition(Protocol):
    name: ClassVar[str]
    one_point: ClassVar[bool]  # proposes one point per iteration, whatever batch it is offered
    reads_feasibility: ClassVar[bool]  # can propose under a feasibility model
    reads_warp: ClassVar[bool]  # reads the objectives back in their own units through a warp

    def propose(self, n: int, fitted: Fitted, rng: np.random.Generator, notes: list[str]) -> np.ndarray:
        """The next batch (q, d) of the unit box, q <= n; a fallback it took goes into ``notes``."""
        ...


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**31 - 1))


@dataclass(frozen=True)
class TSEMO:
    """argmax of the hypervolume gain over the NSGA-II front of a Thompson sample f ~ GP."""

    name: ClassVar[str] = "TSEMO"
    one_point: ClassVar[bool] = False
    reads_feasibility: ClassVar[bool] = True
    reads_warp: ClassVar[bool] = True
    population: int = 100
    generations: int = 50

    def propose(self, n: int, fitted: Fitted, rng: np.random.Generator, notes: list[str]) -> np.ndarray:
        m, surrogate = fitted.n_objectives, fitted.surrogate
        sample, fast = thompson_sample(surrogate.model, _seed(rng), surrogate.factor.chol)
        if not fast:
            notes.append("the Thompson sample is evaluated by botorch's paths (its fast form disagreed)")
        cand_x, cand_y, ok = nsga2(sample, fitted.dim, m, self.population, self.generations,
                                   np.random.default_rng(_seed(rng)), constrained=fitted.constrained)
        if fitted.constrained:
            mu, sd = surrogate.predict(cand_x, output=m)
            keep = likely_feasible(ok, norm.cdf(mu / np.maximum(sd, 1e-12)), n)
            cand_x, cand_y = cand_x[keep], cand_y[keep]
        return greedy_hypervolume_batch(cand_x, fitted.warp.inverse(cand_y), fitted.front, n, rng)


def likely_feasible(sample_feasible: np.ndarray, p: np.ndarray, n: int) -> np.ndarray:
    """Indices of the candidates that are feasible in the sample and of P(feasible) = ``p`` at least
    ``FEASIBLE_PROBABILITY``; failing those, of the n most likely feasible of the sample-feasible
    ones (of all, failing those)."""
    likely = sample_feasible & (p >= FEASIBLE_PROBABILITY)
    if likely.any():
        return np.flatnonzero(likely)
    pool = np.flatnonzero(sample_feasible if sample_feasible.any() else np.ones(len(p), dtype=bool))
    return pool[np.argsort(-p[pool], kind="stable")][:n]


def greedy_hypervolume_batch(cand_x: np.ndarray, cand_y: np.ndarray, front: np.ndarray, n: int,
                             rng: np.random.Generator) -> np.ndarray:
    """Pick n candidates one by one, each maximizing the hypervolume gained over front + picks so far.

    The reference point is the scenario's (1, ...), the point the calibration's hypervolume is
    measured against; only while no front point lies inside that box is it moved out to the front's
    maximum plus 0.1, so that improvement is measurable at all. Once no candidate improves the
    hypervolume the rest are drawn at random from those left.

    The hypervolume is submodular (a candidate's gain can only shrink as the set grows), so the
    greedy choice is found lazily (Minoux's accelerated greedy): each candidate keeps its last
    computed gain as an upper bound, and only the best bound is recomputed until it stays on top —
    the same picks as recomputing every gain at every step, with a fraction of the hypervolumes.
    """
    n = min(n, len(cand_x))
    reference = reference_point(cand_y.shape[1])
    inside = len(front) and np.any(np.all(front < reference, axis=1))
    ref = reference if inside or not len(front) else np.maximum(reference, front.max(axis=0) + 0.1)
    current = front.reshape(-1, cand_y.shape[1])
    base = hypervolume(current, ref)

    def gain(i: int) -> float:
        return hypervolume(np.vstack([current, cand_y[i : i + 1]]), ref) - base

    bound = np.array([gain(i) for i in range(len(cand_x))])  # exact for the first pick
    fresh = np.ones(len(cand_x), dtype=bool)
    left = np.ones(len(cand_x), dtype=bool)
    chosen: list[int] = []
    for _ in range(n):
        while True:
            i = int(np.argmax(np.where(left, bound, -np.inf)))  # the first of equal bounds
            if fresh[i] or bound[i] <= 0:
                break
            bound[i], fresh[i] = gain(i), True
        if bound[i] <= 0:  # no candidate improves any more (every gain is below its bound)
            rest = np.flatnonzero(left)
            i = int(rest[rng.integers(len(rest))])
        else:
            base += bound[i]
            current = np.vstack([current, cand_y[i : i + 1]])
            fresh[:] = False
        chosen.append(i)
        left[i] = False
    return cand_x[chosen]


@dataclass(frozen=True)
class EIM:
    """argmax_x EIM_e(x) over the box by a genetic algorithm, one point per ask."""

    name: ClassVar[str] = "EIM"
    one_point: ClassVar[bool] = True
    reads_feasibility: ClassVar[bool] = False
    reads_warp: ClassVar[bool] = False

    def propose(self, n: int, fitted: Fitted, rng: np.random.Generator, notes: list[str]) -> np.ndarray:
        def neg_eim(x: np.ndarray) -> np.ndarray:
            mu, sd = fitted.surrogate.predict(x)
            return -euclidean_eim(mu, sd, fitted.front)[:, None]

        res = minimize(_VectorProblem(fitted.dim, 1, neg_eim), GA(pop_size=100), ("n_gen", 30), seed=_seed(rng),
                       verbose=False)
        return np.atleast_2d(res.X)


def euclidean_eim(mu: np.ndarray, sd: np.ndarray, front: np.ndarray) -> np.ndarray:
    """EIM_e(x) = min_j sqrt(sum_i EI_i(x; f_i^j)^2), EI_i(x; f) = (f - mu_i) Phi(z) + sd_i phi(z), z = (f - mu_i)/sd_i."""
    sd = np.maximum(sd, 1e-12)
    diff = front[None, :, :] - mu[:, None, :]  # (n, k, m)
    z = diff / sd[:, None, :]
    ei = diff * norm.cdf(z) + sd[:, None, :] * norm.pdf(z)
    return np.min(np.sqrt(np.sum(ei**2, axis=2)), axis=1)


class _VectorProblem(Problem):
    """fn(x) -> (n, n_obj) objectives on the unit box."""

    def __init__(self, dim: int, n_obj: int, fn):
        super().__init__(n_var=dim, n_obj=n_obj, xl=0.0, xu=1.0)
        self._fn = fn

    def _evaluate(self, x, out, *args, **kwargs):
        out["F"] = self._fn(x)


@dataclass(frozen=True)
class QLogNEHVI:
    """argmax_X E[log HVI(f(X))] over the noisy front of the told points, f ~ GP (botorch's
    qLogNEHVI), the batch X by sequential greedy."""

    name: ClassVar[str] = "qLogNEHVI"
    one_point: ClassVar[bool] = False
    reads_feasibility: ClassVar[bool] = True
    reads_warp: ClassVar[bool] = False

    def propose(self, n: int, fitted: Fitted, rng: np.random.Generator, notes: list[str]) -> np.ndarray:
        from botorch.acquisition.multi_objective.objective import WeightedMCMultiOutputObjective
        from botorch.optim import optimize_acqf
        from botorch.sampling import SobolQMCNormalSampler

        from adaptive_mpc.tuning.optimizers.nehvi import BaselineCachedGP, FastqLogNEHVI, prune_baseline

        m, surrogate = fitted.n_objectives, fitted.surrogate
        torch.manual_seed(_seed(rng))
        model = BaselineCachedGP(surrogate.model, surrogate.factor)
        ref_point = torch.as_tensor(-reference_point(m), dtype=DTYPE)  # botorch maximizes: objectives are negated
        objective = WeightedMCMultiOutputObjective(weights=-torch.ones(m, dtype=DTYPE), outcomes=list(range(m)),
                                                   num_outcomes=m + fitted.constrained)
        # the feasibility output (index m) >= 0; botorch's constraints are feasible where <= 0
        constraints = [lambda z: -z[..., m]] if fitted.constrained else None
        baseline = prune_baseline(model, torch.as_tensor(fitted.x, dtype=DTYPE), ref_point, objective, constraints)
        acq = FastqLogNEHVI(model=model, ref_point=ref_point.tolist(), X_baseline=baseline, objective=objective,
                            constraints=constraints, prune_baseline=False,
                            sampler=SobolQMCNormalSampler(torch.Size([QMC_SAMPLES]), seed=_seed(rng)))
        bounds = torch.stack([torch.zeros(fitted.dim, dtype=DTYPE), torch.ones(fitted.dim, dtype=DTYPE)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            # no retry on an OptimizationWarning (mostly L-BFGS-B's ABNORMAL line search near the
            # optimum): botorch would redo the point from new starts and keep the redo even where
            # it is worse (README, Benchmarks)
            cand, _ = optimize_acqf(acq, bounds=bounds, q=n, num_restarts=4, raw_samples=128, sequential=True,
                                    options={"maxiter": 100}, retry_on_optimization_warning=False)
        return cand.detach().numpy()


#: the acquisitions by a MOBO variant's name for them
ACQUISITIONS: dict[str, type[Acquisition]] = {"TSEMO": TSEMO, "EIM": EIM, "qLogNEHVI": QLogNEHVI}
