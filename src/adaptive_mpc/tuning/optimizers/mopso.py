"""MOPSO of Coello, Pulido and Lechuga (2004), with the paper's crash handling.

External repository of non-dominated feasible solutions on an adaptive hypercube grid; each
particle's leader is drawn by roulette over occupied hypercubes with fitness x / n (x = 10, fewer
residents = more likely), velocity v = W v + r1 (pbest - x) + r2 (leader - x) with W = 0.4,
positions kept in the box by reflecting the velocity, Coello's mutation with a rate that shrinks
over the generations, and a repository truncated in its most crowded hypercubes.
Crash handling (paper, section IV-C): a feasible particle beats an infeasible one and of two
infeasible particles a random one wins; crashed particles never enter the repository.
"""

from __future__ import annotations

import numpy as np

from adaptive_mpc.tuning.indicators import dominates


class AdaptiveGrid:
    """Hypercubes over the repository's objective range, inflated by ``alpha`` on each side."""

    def __init__(self, divisions: int = 30, alpha: float = 0.1):
        self.divisions = divisions
        self.alpha = alpha

    def cells(self, f: np.ndarray) -> np.ndarray:
        lo, hi = f.min(axis=0), f.max(axis=0)
        span = np.where(hi - lo > 0, hi - lo, 1.0)
        lo, hi = lo - self.alpha * span, hi + self.alpha * span
        idx = np.floor((f - lo) / (hi - lo) * self.divisions).astype(int)
        idx = np.clip(idx, 0, self.divisions - 1)
        return np.ravel_multi_index(idx.T, (self.divisions,) * f.shape[1])


def feasible_first_winner(a_feasible: bool, b_feasible: bool, a_f, b_f, rng) -> int:
    """0 if a wins, 1 if b wins: dominance among feasible, feasible beats infeasible, else random."""
    if a_feasible and b_feasible:
        if dominates(a_f, b_f):
            return 0
        if dominates(b_f, a_f):
            return 1
        return int(rng.integers(2))
    if a_feasible != b_feasible:
        return 0 if a_feasible else 1
    return int(rng.integers(2))


class MOPSO:
    name = "MOPSO"
    batching = "population"
    replay = "asks"
    ask_notes = ()

    def __init__(self, dim: int, seed: int, n_pop: int = 100, n_rep: int = 250, n_gen: int = 50,
                 inertia: float = 0.4, mutation_rate: float = 0.5, divisions: int = 30):
        self.dim, self.n_pop, self.n_rep, self.n_gen = dim, n_pop, n_rep, n_gen
        self.inertia, self.mutation_rate = inertia, mutation_rate
        self.grid = AdaptiveGrid(divisions)
        self._rng = np.random.default_rng(seed)
        self.x = self._rng.random((n_pop, dim))
        self.v = np.zeros((n_pop, dim))
        self.pbest_x: np.ndarray | None = None
        self.pbest_f: np.ndarray | None = None
        self.pbest_ok: np.ndarray | None = None
        self.rep_x = np.empty((0, dim))
        self.rep_f = np.empty((0, 0))
        self.generation = 0
        self._asked = False

    # -- ask/tell --------------------------------------------------------------------------------
    def ask(self, n: int) -> np.ndarray:
        if self.generation > 0:
            self._move()
        self._asked = True
        return self.x.copy()

    def tell(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, steps=None, margin=None) -> None:
        if not self._asked or len(x) != self.n_pop:
            raise RuntimeError("tell() must answer the last ask() with the whole swarm")
        feasible = np.asarray(feasible, dtype=bool)
        y = np.asarray(y, dtype=float)
        if self.pbest_x is None:
            self.pbest_x, self.pbest_f, self.pbest_ok = x.copy(), y.copy(), feasible.copy()
        else:
            for i in range(self.n_pop):
                win = feasible_first_winner(feasible[i], self.pbest_ok[i], y[i], self.pbest_f[i], self._rng)
                if win == 0:
                    self.pbest_x[i], self.pbest_f[i], self.pbest_ok[i] = x[i], y[i], feasible[i]
        self._update_repository(x[feasible], y[feasible])
        self.generation += 1
        self._asked = False

    # -- internals -------------------------------------------------------------------------------
    def _update_repository(self, x: np.ndarray, f: np.ndarray) -> None:
        if len(f) == 0:
            return
        all_x = np.vstack([self.rep_x, x]) if len(self.rep_x) else x
        all_f = np.vstack([self.rep_f, f]) if len(self.rep_f) else f
        keep = np.ones(len(all_f), dtype=bool)
        for i in range(len(all_f)):
            if keep[i] and np.any(np.all(all_f <= all_f[i], axis=1) & np.any(all_f < all_f[i], axis=1)):
                keep[i] = False
        all_x, all_f = all_x[keep], all_f[keep]
        # identical objective vectors: keep one
        _, first = np.unique(all_f, axis=0, return_index=True)
        all_x, all_f = all_x[np.sort(first)], all_f[np.sort(first)]
        while len(all_f) > self.n_rep:
            cells = self.grid.cells(all_f)
            ids, counts = np.unique(cells, return_counts=True)
            crowded = ids[counts == counts.max()]
            members = np.flatnonzero(np.isin(cells, crowded))
            drop = self._rng.choice(members)
            all_x, all_f = np.delete(all_x, drop, axis=0), np.delete(all_f, drop, axis=0)
        self.rep_x, self.rep_f = all_x, all_f

    def _leaders(self) -> np.ndarray:
        if len(self.rep_x) == 0:  # nothing feasible yet: follow the personal bests only
            return self.pbest_x
        cells = self.grid.cells(self.rep_f)
        ids, counts = np.unique(cells, return_counts=True)
        fitness = 10.0 / counts
        chosen = self._rng.choice(ids, size=self.n_pop, p=fitness / fitness.sum())
        out = np.empty((self.n_pop, self.dim))
        for i, cell in enumerate(chosen):
            out[i] = self.rep_x[self._rng.choice(np.flatnonzero(cells == cell))]
        return out

    def _move(self) -> None:
        leaders = self._leaders()
        r1 = self._rng.random((self.n_pop, 1))
        r2 = self._rng.random((self.n_pop, 1))
        self.v = self.inertia * self.v + r1 * (self.pbest_x - self.x) + r2 * (leaders - self.x)
        x = self.x + self.v
        out = (x < 0) | (x > 1)
        self.v[out] *= -1.0
        self.x = np.clip(x, 0.0, 1.0)
        self._mutate()

    def _mutate(self) -> None:
        """Coello's mutation: probability (1 - g / G)^(1 / rate) per particle, one dimension, a range
        that shrinks with that probability."""
        progress = min(self.generation / max(self.n_gen - 1, 1), 1.0)
        pm = (1.0 - progress) ** (1.0 / self.mutation_rate)
        for i in np.flatnonzero(self._rng.random(self.n_pop) < pm):
            d = self._rng.integers(self.dim)
            lo, hi = max(self.x[i, d] - pm, 0.0), min(self.x[i, d] + pm, 1.0)
            self.x[i, d] = self._rng.uniform(lo, hi)


class MOPSOMartinezCagigal(MOPSO):
    """MOPSO with the settings of the public MATLAB implementation the paper ran (V. Martinez-Cagigal,
    MATLAB File Exchange "Multi-Objective Particle Swarm Optimization (MOPSO)"), which differ from
    Coello's: c1 = c2 = 2 with random factors per dimension, one leader for the whole swarm per
    generation, the velocity clamped to 5 % of the range, 20 grid divisions spanning the
    repository's objective range (no inflation), the swarm's second third mutated uniformly (half of
    it replaced by random points) and its last third non-uniformly ((1 - g / G)^(5 d) of it), and a
    full repository thinned by crowding distance. The paper's crash handling as in ``MOPSO``."""

    name = "MOPSO-MC"

    def __init__(self, dim: int, seed: int, n_pop: int = 100, n_rep: int = 250, n_gen: int = 50,
                 inertia: float = 0.4, c1: float = 2.0, c2: float = 2.0, max_velocity: float = 0.05,
                 uniform_mutation: float = 0.5, divisions: int = 20):
        super().__init__(dim, seed, n_pop, n_rep, n_gen, inertia, uniform_mutation, divisions)
        self.grid.alpha = 0.0
        self.c1, self.c2, self.max_velocity = c1, c2, max_velocity

    def _leaders(self) -> np.ndarray:
        if len(self.rep_x) == 0:
            return self.pbest_x
        cells = self.grid.cells(self.rep_f)
        ids, counts = np.unique(cells, return_counts=True)
        fitness = 10.0 / counts
        cell = self._rng.choice(ids, p=fitness / fitness.sum())
        leader = self.rep_x[self._rng.choice(np.flatnonzero(cells == cell))]
        return np.broadcast_to(leader, (self.n_pop, self.dim))

    def _move(self) -> None:
        leaders = self._leaders()
        r1 = self._rng.random((self.n_pop, self.dim))
        r2 = self._rng.random((self.n_pop, self.dim))
        self.v = self.inertia * self.v + self.c1 * r1 * (self.pbest_x - self.x) + self.c2 * r2 * (leaders - self.x)
        x = self._mutated(self.x + self.v)
        self.v = np.clip(self.v, -self.max_velocity, self.max_velocity)
        out = (x < 0) | (x > 1)
        self.v[out] *= -1.0
        self.x = np.clip(x, 0.0, 1.0)

    def _mutated(self, x: np.ndarray) -> np.ndarray:
        """The swarm in thirds: the first moves as it is, ``mutation_rate`` of the second and
        (1 - g / G)^(5 d) of the third are replaced by uniform random points."""
        x = x.copy()
        third = self.n_pop // 3
        second = np.arange(third, 2 * third)
        last = np.arange(2 * third, self.n_pop)
        progress = min(self.generation / max(self.n_gen, 1), 1.0)
        for members, share in ((second, self.mutation_rate), (last, (1.0 - progress) ** (5 * self.dim))):
            n = round(share * len(members))
            if n:
                x[self._rng.choice(members, n, replace=False)] = self._rng.random((n, self.dim))
        return x

    def _update_repository(self, x: np.ndarray, f: np.ndarray) -> None:
        n_rep, self.n_rep = self.n_rep, np.iinfo(np.int64).max  # keep every non-dominated point first
        try:
            super()._update_repository(x, f)
        finally:
            self.n_rep = n_rep
        excess = len(self.rep_f) - self.n_rep
        if excess > 0:  # thin the most crowded points, as the MATLAB code does
            keep = np.argsort(-crowding_distance(self.rep_f), kind="stable")[: self.n_rep]
            keep.sort()
            self.rep_x, self.rep_f = self.rep_x[keep], self.rep_f[keep]

    def _mutate(self) -> None:  # mutation happens in _move, before the velocity clamp, as in the MATLAB code
        pass


def crowding_distance(f: np.ndarray) -> np.ndarray:
    """The crowding distance of each point of a front (the extremes of every objective infinite)."""
    n, m = f.shape
    out = np.zeros(n)
    for j in range(m):
        order = np.argsort(f[:, j], kind="stable")
        span = f[order[-1], j] - f[order[0], j]
        d = np.full(n, np.inf)
        if n > 2:
            d[1:-1] = (f[order[2:], j] - f[order[:-2], j]) / (span if span > 0 else 1.0)
        out[order] += d
    return out
