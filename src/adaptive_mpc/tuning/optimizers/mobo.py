"""Multi-objective Bayesian optimization with crash constraints (paper Algorithm 1).

Each ask: targets for crashed points (virtual data points or a constant), one GP per objective
fitted on all points, then an acquisition picks the batch:

- TSEMO (Bradford et al. 2018): one pathwise Thompson sample per objective (botorch Matheron
  paths, evaluated in ``thompson``'s fast form), NSGA-II on the sampled functions
  (``sample_nsga2``: pymoo's operators and sorting on arrays, ~5x faster than pymoo's
  object-based loop there), then greedy selection from the final
  population of the point with the largest hypervolume improvement over the current front (lazily:
  the hypervolume is submodular);
- EIM: the Euclidean expected-improvement matrix of Zhan et al. (2017), one point per ask;
- qLogNEHVI (botorch): batch noisy expected hypervolume improvement, sequential greedy; its
  posterior, pruning and box decompositions in ``nehvi``'s faster exact forms.

Crash handling: ``C`` (a constant for crashed runs), ``VDP`` (the paper's virtual data points) and,
beyond the paper, ``VDPF``: VDP for the objectives plus a **feasibility model**, a GP on what each
run tells about crashing (``feasibility_targets``, a signed distance to the crash boundary: for a
finished run how far it stayed from crashing, its margin; for a crashed run how far it got, its
steps over a full run's, minus 1). TSEMO draws a Thompson sample of it with the objectives, runs
NSGA-II under the constraint that the sampled feasibility is >= 0, and keeps the candidates whose
posterior probability of feasibility is at least ``FEASIBLE_PROBABILITY``, so that its candidates
avoid where crashes are (not only what they cost). Where no candidate is that likely feasible
(the sample's front runs along its own crash boundary; on a crash-ball problem this was about half
the asks) it takes the batch's number of the sample-feasible candidates most likely feasible;
it took all sample-feasible ones before, and their crashes came in pairs. qLogNEHVI takes it as
an outcome constraint (botorch's constrained acquisition). VDP makes a crashed point look bad in objective space; the
feasibility model says where crashes are and where the crash boundary runs.

Objective warping, beyond the paper (``-warp``, TSEMO only): the urban loop's speed and lateral
errors span two decades across the box (normalized 0.01 near the front to 2.5 for a sluggish
weighting), so a GP of y spends its variance on the far points and resolves the front poorly; a GP
of log(y + ``WARP_OFFSET``) does the opposite, and hurts an objective without such a tail (DTLZ2's,
the urban loop's acceleration). So per objective a GP of the finished runs is fitted on both (six
outputs in one batch) and the one of higher marginal likelihood in y's units (the log's with its
Jacobian) models that objective, for VDP and the objectives' GPs alike; chosen at every ask up to
100 finished runs, and beyond whenever these have grown by a quarter. The warp is
monotone, so NSGA-II on the Thompson sample finds the same Pareto set; the greedy selection reads
the sample back in y's units.

The ask never dies of a numerical failure: a VDP model that cannot be built gives crashed points
the constant value for that ask, and an objective model or acquisition that fails (after the
surrogate's own fallbacks) gives space-filling random points (``maximin_points``) for that ask.
``ask_notes`` says what was done, and the calibration archives it with the iteration.
"""

from __future__ import annotations

import warnings
from typing import Literal

import numpy as np
import torch
from gpytorch.utils.warnings import NumericalWarning
from pymoo.algorithms.soo.nonconvex.ga import GA
from pymoo.core.problem import Problem
from pymoo.optimize import minimize
from scipy.stats import norm

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.crash import constant_crash_value, virtual_data_points
from adaptive_mpc.tuning.indicators import HV_REFERENCE, hypervolume, pareto_mask
from adaptive_mpc.tuning.optimizers.sample_nsga2 import nsga2
from adaptive_mpc.tuning.optimizers.sampling import maximin_points
from adaptive_mpc.tuning.optimizers.thompson import thompson_sample
from adaptive_mpc.tuning.surrogate import DTYPE, NUMERICAL_ERRORS, GPSurrogate, SurrogateError, single_threaded

N_INIT = 5
MAX_CRASH_PROGRESS = 0.95  # a crashed run's feasibility target stays <= -0.05, however late it crashed
MIN_MARGIN = 0.05  # and a finished run's >= 0.05, however close it came
#: TSEMO-VDPF keeps candidates with P(feasibility >= 0) at least this (posterior mean >= 1.64 sd)
FEASIBLE_PROBABILITY = 0.95
#: the ``-warp`` variants' log warp, log(y + WARP_OFFSET) of a normalized objective (y = 0 at the
#: scenario's ideal, 1 at its reference)
WARP_OFFSET = 0.01
MIN_WARP_DATA = 5  # finished runs before the "-warp" variants choose between y and its log
#: they choose again at every ask up to this many finished runs, and beyond it whenever these have
#: grown by WARP_RECHOOSE_GROWTH since the last choice
WARP_EVERY_ASK = 100
WARP_RECHOOSE_GROWTH = 0.25
QMC_SAMPLES = 32  # qLogNEHVI: one box decomposition per sample and batch point dominates its cost
Acquisition = Literal["TSEMO", "EIM", "qLogNEHVI"]


class MOBO:
    replay = "data"

    def __init__(self, dim: int, seed: int, acquisition: Acquisition = "TSEMO",
                 crash: Literal["VDP", "C", "VDPF"] = "VDP", batch: Literal["1", "A"] = "A", n_init: int = N_INIT,
                 nsga_pop: int = 100, nsga_gen: int = 50, start: np.ndarray | None = None, graded: bool = True,
                 warp: Literal["none", "auto"] = "none"):
        if acquisition == "EIM" and batch != "1":
            raise ConfigError("EIM proposes one point per iteration (batch size 1)")
        if acquisition == "EIM" and crash == "VDPF":
            raise ConfigError("the feasibility model (VDPF) is offered for TSEMO and qLogNEHVI")
        if warp != "none" and acquisition != "TSEMO":
            raise ConfigError("the warped objectives (-warp) are offered for TSEMO")
        #: VDPF: whether the feasibility model reads how far a crashed run got and how far a finished
        #: run stayed from crashing (False: only whether it crashed, -1 or +1)
        self.graded = graded
        #: "auto": the objectives' GPs model, per objective, whichever of y and log(y + WARP_OFFSET)
        #: has the higher marginal likelihood on the finished runs (``_choose_warp``)
        self.warp = warp
        self.name = f"{acquisition}-{batch}-{crash}" + ("-warp" if warp == "auto" else "")
        self._logged = np.zeros(3, dtype=bool)  # per objective: modelled as log(y + WARP_OFFSET)
        # of the finished runs' y and log(y + WARP_OFFSET), six outputs ("auto" only)
        self._warp_model = GPSurrogate() if warp == "auto" else None
        self._warp_chosen_at = 0  # finished runs at the last choice
        self.batching = "adaptive" if batch == "A" else "fixed"
        self.dim, self.acquisition, self.crash, self.n_init = dim, acquisition, crash, n_init
        self.nsga_pop, self.nsga_gen = nsga_pop, nsga_gen
        self._rng = np.random.default_rng(seed)
        self._x = np.empty((0, dim))
        self._y = np.empty((0, 3))
        self._ok = np.empty(0, dtype=bool)
        self._steps = np.empty(0)
        self._margin = np.empty(0)
        self._constrained = False  # whether the last model carries the feasibility output
        self._model = GPSurrogate()
        self._feasible_model = GPSurrogate()
        self.last_gamma: float | None = None
        self.ask_notes: list[str] = []
        # points of the unit box that open the initial design (e.g. a known working weighting)
        self._start = np.empty((0, dim)) if start is None else np.atleast_2d(np.asarray(start, dtype=float))

    @property
    def n_observed(self) -> int:
        return len(self._x)

    def ask(self, n: int) -> np.ndarray:
        self.ask_notes = []
        if self.n_observed < self.n_init:
            design = np.vstack([self._start, self._rng.random((self.n_init - len(self._start), self.dim))])
            return design[self.n_observed :]
        n = 1 if self.batching == "fixed" else n
        with single_threaded(), warnings.catch_warnings():
            # negative posterior variances rounded up to 1e-10, added jitter: gpytorch copes, and says so
            warnings.simplefilter("ignore", NumericalWarning)
            try:
                x = self._acquire(n)
                if not np.all(np.isfinite(x)):
                    raise SurrogateError("the acquisition returned points that are not finite")
            except (SurrogateError, *NUMERICAL_ERRORS) as exc:
                self.ask_notes.append(f"{self.acquisition} failed ({exc}); {n} space-filling random point(s) instead")
                return maximin_points(self._x, n, self.dim, self._rng)
        return np.clip(x, 0.0, 1.0)

    def _acquire(self, n: int) -> np.ndarray:
        targets = self.training_targets()
        front = self._current_front(self._unwarp(targets))
        self._constrained = self.crash == "VDPF" and not self._ok.all()
        if self._constrained:
            targets = np.column_stack([targets, self.feasibility_targets()])
        self._model.fit(self._x, targets)
        self.ask_notes += self._model.notes
        if self.acquisition == "TSEMO":
            return self._tsemo(n, front)
        if self.acquisition == "EIM":
            return self._eim(front)
        return self._qlognehvi(n)

    def tell(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, steps: np.ndarray | None = None,
             margin: np.ndarray | None = None) -> None:
        self._x = np.vstack([self._x, x])
        self._y = np.vstack([self._y, y])
        self._ok = np.concatenate([self._ok, np.asarray(feasible, dtype=bool)])
        unknown = np.full(len(x), np.nan)
        self._steps = np.concatenate([self._steps, unknown if steps is None else np.asarray(steps, dtype=float)])
        self._margin = np.concatenate([self._margin, unknown if margin is None else np.asarray(margin, dtype=float)])

    # -- crash handling ----------------------------------------------------------------------------
    def training_targets(self) -> np.ndarray:
        """Observed objectives where feasible; virtual data points or the constant where crashed."""
        fitted = self._choose_warp() if self.warp == "auto" else None
        if self.crash == "C":
            return self._warp(constant_crash_value(self._y, self._ok))  # VDP and VDPF: virtual data points
        vdp_model = self._feasible_model if fitted is None else self._warp_model
        try:
            targets, self.last_gamma = virtual_data_points(self._x, self._warp(self._y), self._ok, vdp_model, fitted)
        except (SurrogateError, *NUMERICAL_ERRORS) as exc:
            self.ask_notes.append(f"virtual data points failed ({exc}); crashed runs take the constant value")
            return self._warp(constant_crash_value(self._y, self._ok))
        finally:
            self.ask_notes += vdp_model.notes
        return targets

    def _warp(self, y: np.ndarray) -> np.ndarray:
        """The objectives as their GPs model them: log(y + WARP_OFFSET) for those chosen (y below
        the ideal taken as the ideal), y for the others. Monotone per objective, so Pareto dominance
        is kept."""
        out = np.array(y, dtype=float, copy=True)
        out[:, self._logged] = _log_warp(out[:, self._logged])
        return out

    def _unwarp(self, z: np.ndarray) -> np.ndarray:
        out = np.array(z, dtype=float, copy=True)
        out[:, self._logged] = np.exp(out[:, self._logged]) - WARP_OFFSET
        return out

    def _choose_warp(self) -> list[int] | None:
        """Per objective, y or log(y + WARP_OFFSET), whichever explains the finished runs' values
        better: the higher marginal likelihood of a GP fitted on each, in y's units (the log's with
        its Jacobian, -Σ log(y + WARP_OFFSET)), all six in one batch. Chosen at every ask from
        ``MIN_WARP_DATA`` finished runs to ``WARP_EVERY_ASK``, and beyond whenever their number has
        grown by ``WARP_RECHOOSE_GROWTH`` since the last choice; in between the choice stands (it
        settles as the data grow, and the six-output fit costs up to four times VDP's own at 1000
        points). Returns the outputs of the chosen ones when it chose, for VDP to predict from (a
        GP of the finished runs, fitted on the same data), else None. Where the fit fails the last
        choice stands."""
        n_ok = int(self._ok.sum())
        due = MIN_WARP_DATA if n_ok < WARP_EVERY_ASK else (1 + WARP_RECHOOSE_GROWTH) * self._warp_chosen_at
        if n_ok < due:
            return None
        y = self._y[self._ok]
        m, logged = y.shape[1], _log_warp(y)
        try:
            self._warp_model.fit(self._x[self._ok], np.column_stack([y, logged]))
            ll = self._warp_model.log_likelihood()
        except (SurrogateError, *NUMERICAL_ERRORS) as exc:
            self.ask_notes.append(f"the choice of warps failed ({exc}); the last one kept")
            return None
        self._warp_chosen_at = n_ok
        self._logged = ll[m:] - logged.sum(axis=0) > ll[:m]  # log p(y) = log p(z) + Σ log dz/dy
        return [j + m * bool(self._logged[j]) for j in range(m)]

    def feasibility_targets(self) -> np.ndarray:
        """The feasibility model's targets, a signed distance to the crash boundary in [-1, 1]: for a
        finished run its margin (``EvaluationResult.margin``) in [0.05, 1]; for a crashed run its
        progress minus 1 in [-1, -0.05], the progress being its steps over a full run's (the median
        steps of the finished runs). Where that is not known (no margin, no steps, no finished run
        yet, or ``graded`` off) a finished run is +1 and a crashed run -1."""
        g = np.where(self._ok, 1.0, -1.0)
        if not self.graded:
            return g
        margin = np.clip(self._margin, MIN_MARGIN, 1.0)
        g = np.where(self._ok & np.isfinite(margin), margin, g)
        crashed = ~self._ok
        finished = self._steps[self._ok]
        finished = finished[np.isfinite(finished)]
        full = float(np.median(finished)) if len(finished) else np.nan
        if np.isfinite(full) and full > 0:
            progress = np.clip(self._steps[crashed] / full, 0.0, MAX_CRASH_PROGRESS)
            g[crashed] = np.where(np.isfinite(progress), progress - 1.0, -1.0)
        return g

    def _current_front(self, targets: np.ndarray) -> np.ndarray:
        """The feasible runs' front; while there are none, that of the objectives' targets."""
        base = self._y[self._ok] if self._ok.any() else targets
        return base[pareto_mask(base)]

    # -- acquisitions ------------------------------------------------------------------------------
    def _seed(self) -> int:
        return int(self._rng.integers(2**31 - 1))

    def _tsemo(self, n: int, front: np.ndarray) -> np.ndarray:
        sample, fast = thompson_sample(self._model.model, self._seed(), self._model.factor.chol)
        if not fast:
            self.ask_notes.append("the Thompson sample is evaluated by botorch's paths (its fast form disagreed)")
        cand_x, cand_y, ok = nsga2(sample, self.dim, 3, self.nsga_pop, self.nsga_gen,
                                   np.random.default_rng(self._seed()), constrained=self._constrained)
        if self._constrained:
            # the sample's feasible candidates that the model also deems likely feasible; failing
            # those, the n most likely feasible of the sample's feasible ones (of all, failing those)
            mu, sd = self._model.predict(cand_x, output=3)
            p = norm.cdf(mu / np.maximum(sd, 1e-12))
            likely = ok & (p >= FEASIBLE_PROBABILITY)
            if likely.any():
                keep = np.flatnonzero(likely)
            else:
                pool = np.flatnonzero(ok if ok.any() else np.ones(len(ok), dtype=bool))
                keep = pool[np.argsort(-p[pool], kind="stable")][:n]
            cand_x, cand_y = cand_x[keep], cand_y[keep]
        return greedy_hypervolume_batch(cand_x, self._unwarp(cand_y), front, n, self._rng)

    def _eim(self, front: np.ndarray) -> np.ndarray:
        def neg_eim(x: np.ndarray) -> np.ndarray:
            mu, sd = self._model.predict(x)
            return -euclidean_eim(mu, sd, front)[:, None]

        res = minimize(_VectorProblem(self.dim, 1, neg_eim), GA(pop_size=100), ("n_gen", 30), seed=self._seed(),
                       verbose=False)
        return np.atleast_2d(res.X)

    def _qlognehvi(self, n: int) -> np.ndarray:
        from botorch.acquisition.multi_objective.objective import WeightedMCMultiOutputObjective
        from botorch.optim import optimize_acqf
        from botorch.sampling import SobolQMCNormalSampler

        from adaptive_mpc.tuning.optimizers.nehvi import BaselineCachedGP, FastqLogNEHVI, prune_baseline

        torch.manual_seed(self._seed())
        model = BaselineCachedGP(self._model.model, self._model.factor)
        ref_point = torch.as_tensor(-HV_REFERENCE, dtype=DTYPE)  # botorch maximizes: objectives are negated
        objective = WeightedMCMultiOutputObjective(weights=-torch.ones(3, dtype=DTYPE), outcomes=[0, 1, 2],
                                                   num_outcomes=4 if self._constrained else 3)
        # the feasibility output (index 3) >= 0; botorch's constraints are feasible where <= 0
        constraints = [lambda z: -z[..., 3]] if self._constrained else None
        baseline = prune_baseline(model, torch.as_tensor(self._x, dtype=DTYPE), ref_point, objective, constraints)
        acq = FastqLogNEHVI(model=model, ref_point=ref_point.tolist(), X_baseline=baseline, objective=objective,
                            constraints=constraints, prune_baseline=False,
                            sampler=SobolQMCNormalSampler(torch.Size([QMC_SAMPLES]), seed=self._seed()))
        bounds = torch.stack([torch.zeros(self.dim, dtype=DTYPE), torch.ones(self.dim, dtype=DTYPE)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            # no retry on an OptimizationWarning (mostly L-BFGS-B's ABNORMAL line search near the
            # optimum): botorch would redo the point from new starts and keep the redo even where
            # it is worse (README, Benchmarks)
            cand, _ = optimize_acqf(acq, bounds=bounds, q=n, num_restarts=4, raw_samples=128, sequential=True,
                                    options={"maxiter": 100}, retry_on_optimization_warning=False)
        return cand.detach().numpy()


def _log_warp(y: np.ndarray) -> np.ndarray:
    return np.log(np.maximum(y, 0.0) + WARP_OFFSET)


class _VectorProblem(Problem):
    """fn(x) -> (n, n_obj) objectives on the unit box."""

    def __init__(self, dim: int, n_obj: int, fn):
        super().__init__(n_var=dim, n_obj=n_obj, xl=0.0, xu=1.0)
        self._fn = fn

    def _evaluate(self, x, out, *args, **kwargs):
        out["F"] = self._fn(x)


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
    inside = len(front) and np.any(np.all(front < HV_REFERENCE, axis=1))
    ref = HV_REFERENCE if inside or not len(front) else np.maximum(HV_REFERENCE, front.max(axis=0) + 0.1)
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


def euclidean_eim(mu: np.ndarray, sd: np.ndarray, front: np.ndarray) -> np.ndarray:
    """EIM_e(x) = min_j sqrt(sum_i EI_i(x; f_i^j)^2), EI_i(x; f) = (f - mu_i) Phi(z) + sd_i phi(z), z = (f - mu_i)/sd_i."""
    sd = np.maximum(sd, 1e-12)
    diff = front[None, :, :] - mu[:, None, :]  # (n, k, m)
    z = diff / sd[:, None, :]
    ei = diff * norm.cdf(z) + sd[:, None, :] * norm.pdf(z)
    return np.min(np.sqrt(np.sum(ei**2, axis=2)), axis=1)
