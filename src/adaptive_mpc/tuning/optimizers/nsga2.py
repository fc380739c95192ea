"""NSGA-II as in the paper's Algorithm 3, on pymoo's ask/tell with the paper's operators.

Crossover: the child is a uniformly random point on the line between two parents. Mutation:
Gaussian. A crashed evaluation gets +inf in every objective, so non-dominated sorting puts it last
and truncation drops it first; when more crashed individuals survive truncation than it removed,
they are replaced by random points, so that mating never starts from a known crash.
"""

from __future__ import annotations

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.crossover import Crossover
from pymoo.core.population import Population
from pymoo.core.problem import Problem
from pymoo.core.mutation import Mutation
from pymoo.operators.sampling.rnd import FloatRandomSampling

from adaptive_mpc.tuning.optimizers.base import N_OBJECTIVES

CRASH_F = np.inf


class LineCrossover(Crossover):
    """x_child = x_a + u (x_b - x_a), u ~ U(0, 1): a random point on the segment between the parents."""

    def __init__(self, **kwargs):
        super().__init__(n_parents=2, n_offsprings=1, **kwargs)

    def _do(self, problem, X, random_state=None, **kwargs):
        u = random_state.random((X.shape[1], 1))
        return (X[0] + u * (X[1] - X[0]))[None, :, :]


class GaussianMutation(Mutation):
    """x + N(0, sigma^2) per variable with probability 1/d; a value that leaves the box is drawn
    uniformly between its parent value and the bound it crossed.

    pymoo's own Gaussian mutation repairs bounds with an unseeded generator, which would make a
    run impossible to replay from its archive; this one draws everything from the algorithm's.
    """

    def __init__(self, sigma: float = 0.1, **kwargs):
        super().__init__(**kwargs)
        self.sigma = sigma

    def _do(self, problem, X, random_state=None, **kwargs):
        X = X.astype(float)
        n, d = X.shape
        mutate = random_state.random((n, d)) < 1.0 / d
        Xp = np.where(mutate, X + self.sigma * random_state.standard_normal((n, d)), X)
        lo, hi = problem.xl, problem.xu
        u = random_state.random((n, d))
        Xp = np.where(Xp < lo, lo + u * (X - lo), Xp)
        Xp = np.where(Xp > hi, X + u * (hi - X), Xp)
        return Xp


class NSGAII:
    name = "NSGA-II"
    batching = "population"
    replay = "asks"
    ask_notes = ()

    def __init__(self, dim: int, seed: int, pop_size: int = 100, sigma: float = 0.1,
                 n_objectives: int = N_OBJECTIVES):
        self._problem = Problem(n_var=dim, n_obj=n_objectives, xl=0.0, xu=1.0)
        self._algo = NSGA2(pop_size=pop_size, sampling=FloatRandomSampling(), crossover=LineCrossover(),
                           mutation=GaussianMutation(sigma=sigma), eliminate_duplicates=True)
        self._algo.setup(self._problem, termination=("n_gen", 10**9), seed=seed)
        self._rng = np.random.default_rng(seed + 1)
        self._asked: Population | None = None

    def ask(self, n: int) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            self._asked = self._algo.ask()
        return self._asked.get("X").astype(float)

    def tell(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, steps=None, margin=None) -> None:
        pop = self._asked
        if pop is None or len(pop) != len(x):
            raise RuntimeError("tell() must answer the last ask()")
        pop.set("F", crash_objectives(y, feasible))
        with np.errstate(invalid="ignore"):  # crowding distance of an all-inf front is NaN: harmless
            self._algo.tell(infills=pop)
        self._asked = None
        self._replace_surviving_crashes()

    def _replace_surviving_crashes(self) -> None:
        pop = self._algo.pop
        bad = ~np.all(np.isfinite(pop.get("F")), axis=1)
        if bad.any():
            x = pop.get("X")
            x[bad] = self._rng.random((int(bad.sum()), x.shape[1]))
            pop.set("X", x)

    @property
    def population(self) -> tuple[np.ndarray, np.ndarray]:
        return self._algo.pop.get("X"), self._algo.pop.get("F")


def crash_objectives(y: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    """Objectives with +inf in every entry of a crashed evaluation."""
    f = np.array(y, dtype=float, copy=True)
    f[~np.asarray(feasible, dtype=bool)] = CRASH_F
    return f
