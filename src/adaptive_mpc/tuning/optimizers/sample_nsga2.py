"""NSGA-II for a cheap, vectorized function on the unit box (TSEMO's Thompson samples).

pymoo's ``NSGA2`` keeps every individual as an object; on a function that costs ~3 ms per
population that bookkeeping is most of the time (~4 ms per generation). This loop does the same
algorithm on arrays with pymoo's own pieces: its compiled non-dominated sorting and crowding
distance, SBX crossover (eta 15, applied with probability 0.9, per variable 0.5) and polynomial
mutation (eta 20, per variable 1/d), binary tournaments on (constraint violation, rank, crowding),
and survival of the feasible by rank and crowding, then the infeasible by least violation — pymoo's
defaults for NSGA-II, without its elimination of duplicates.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from pymoo.operators.crossover.sbx import cross_sbx
from pymoo.operators.mutation.pm import mut_pm
from pymoo.operators.survival.rank_and_crowding.metrics import calc_crowding_distance
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting

SBX_ETA, SBX_PROB, SBX_PROB_VAR = 15.0, 0.9, 0.5
PM_ETA = 20.0


def _rank_and_crowding(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rank, crowd = np.empty(len(f), dtype=int), np.empty(len(f))
    for r, front in enumerate(NonDominatedSorting().do(f)):
        rank[front] = r
        crowd[front] = calc_crowding_distance(f[front]) if len(front) > 2 else np.inf
    return rank, crowd


def _order(f: np.ndarray, cv: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Survival order (best first): the feasible by rank, then crowding (larger first, random ties),
    then the infeasible by violation; and each individual's rank and crowding."""
    ok = cv <= 0
    rank, crowd = np.full(len(f), np.iinfo(int).max), np.zeros(len(f))
    if ok.any():
        rank[ok], crowd[ok] = _rank_and_crowding(f[ok])
    order = np.lexsort((rng.random(len(f)), -crowd, rank, np.where(ok, 0.0, cv)))
    return order, rank, crowd


def _tournament(n: int, cv: np.ndarray, rank: np.ndarray, crowd: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    a, b = rng.integers(len(cv), size=(2, n))
    a_wins = np.where(cv[a] != cv[b], cv[a] < cv[b],
                      np.where(rank[a] != rank[b], rank[a] < rank[b],
                               np.where(crowd[a] != crowd[b], crowd[a] > crowd[b], rng.random(n) < 0.5)))
    return np.where(a_wins, a, b)


def nsga2(fn: Callable[[np.ndarray], np.ndarray], dim: int, n_obj: int, pop: int, generations: int,
          rng: np.random.Generator, constrained: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The final population's x, objectives and feasibility. ``fn(x)`` returns (n, n_obj) objectives
    (minimized) or, with ``constrained``, (n, n_obj + 1) whose last column must be >= 0."""
    xl, xu = np.zeros(dim), np.ones(dim)

    def evaluate(x):
        out = fn(x)
        cv = np.maximum(-out[:, n_obj], 0.0) if constrained else np.zeros(len(x))
        return out[:, :n_obj], cv

    x = rng.random((pop, dim))
    f, cv = evaluate(x)
    _, rank, crowd = _order(f, cv, rng)
    n_mat = (pop + 1) // 2
    for _ in range(generations):
        parents = _tournament(2 * n_mat, cv, rank, crowd, rng).reshape(2, n_mat)
        xp = x[parents]  # (2, matings, dim)
        cross = rng.random(n_mat) < SBX_PROB
        children = xp.copy()
        if cross.any():
            m = int(cross.sum())
            children[:, cross] = cross_sbx(xp[:, cross], xl, xu, eta=np.full((m, 1), SBX_ETA),
                                           prob_var=np.full((m, 1), SBX_PROB_VAR), prob_bin=np.full((m, 1), 0.5),
                                           random_state=rng)
        children = children.reshape(-1, dim)[:pop]
        children = mut_pm(children, xl, xu, eta=np.full(len(children), PM_ETA),
                          prob=np.full(len(children), 1.0 / dim), at_least_once=False, random_state=rng)
        fc, cvc = evaluate(children)
        x, f, cv = np.vstack([x, children]), np.vstack([f, fc]), np.concatenate([cv, cvc])
        order, rank, crowd = _order(f, cv, rng)  # as pymoo: the survivors keep their merged rank and crowding
        keep = order[:pop]
        x, f, cv, rank, crowd = x[keep], f[keep], cv[keep], rank[keep], crowd[keep]
    return x, f, cv <= 0
