"""Rand (uniform in the box) and Grid (full factorial) from the paper's baselines, and the
space-filling points the model-based optimizers fall back on."""

from __future__ import annotations

import itertools

import numpy as np

from adaptive_mpc.errors import ConfigError

MAX_GRID_LEVELS = 12  # 12^5 = 248832 points: beyond that the grid alone fills the memory

class RandomSearch:
    name = "Rand"
    batching = "fixed"
    replay = "asks"
    ask_notes = ()

    def __init__(self, dim: int, seed: int):
        self._rng = np.random.default_rng(seed)
        self.dim = dim

    def ask(self, n: int) -> np.ndarray:
        return self._rng.random((n, self.dim))

    def tell(self, x, y, feasible, steps=None, margin=None) -> None:
        pass


class GridSearch:
    """Full factorial with ``levels`` equally spaced levels per dimension (6 in the paper).

    The grid is visited in a seeded random order so that a budget smaller than the grid still
    spreads over the whole box; with the full budget every grid point is evaluated once.
    """

    name = "Grid"
    batching = "fixed"
    replay = "asks"
    ask_notes = ()

    def __init__(self, dim: int, seed: int, levels: int = 6):
        if not 2 <= levels <= MAX_GRID_LEVELS:
            raise ConfigError(f"Grid levels must lie in [2, {MAX_GRID_LEVELS}], got {levels}")
        axis = np.linspace(0.0, 1.0, levels)
        grid = np.array(list(itertools.product(axis, repeat=dim)))
        self._points = grid[np.random.default_rng(seed).permutation(len(grid))]
        self._next = 0
        self.levels = levels

    def ask(self, n: int) -> np.ndarray:
        batch = self._points[self._next : self._next + n]
        self._next += len(batch)
        return batch

    def tell(self, x, y, feasible, steps=None, margin=None) -> None:
        pass


def maximin_points(existing: np.ndarray, n: int, dim: int, rng: np.random.Generator,
                   candidates: int = 2000) -> np.ndarray:
    """n points of the unit box [0, 1]^dim picked one by one from uniform candidates, each the
    candidate farthest from the existing points (m, dim) and the picks so far (greedy maximin)."""
    cand = rng.random((candidates, dim))
    if len(existing):
        dist = np.min(np.linalg.norm(cand[:, None, :] - existing[None, :, :], axis=2), axis=1)
    else:
        dist = np.full(candidates, np.inf)
    picks = []
    for _ in range(n):
        i = int(np.argmax(dist))
        picks.append(cand[i])
        dist = np.minimum(dist, np.linalg.norm(cand - cand[i], axis=1))
    return np.array(picks)
