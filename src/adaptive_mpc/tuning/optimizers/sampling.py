"""Rand (uniform in the box) and Grid (full factorial) from the paper's baselines."""

from __future__ import annotations

import itertools

import numpy as np


class RandomSearch:
    name = "Rand"
    batching = "fixed"
    replay = "asks"

    def __init__(self, dim: int, seed: int):
        self._rng = np.random.default_rng(seed)
        self.dim = dim

    def ask(self, n: int) -> np.ndarray:
        return self._rng.random((n, self.dim))

    def tell(self, x, y, feasible) -> None:
        pass


class GridSearch:
    """Full factorial with ``levels`` equally spaced levels per dimension (6 in the paper).

    The grid is visited in a seeded random order so that a budget smaller than the grid still
    spreads over the whole box; with the full budget every grid point is evaluated once.
    """

    name = "Grid"
    batching = "fixed"
    replay = "asks"

    def __init__(self, dim: int, seed: int, levels: int = 6):
        if levels < 2:
            raise ValueError("Grid needs at least 2 levels")
        axis = np.linspace(0.0, 1.0, levels)
        grid = np.array(list(itertools.product(axis, repeat=dim)))
        self._points = grid[np.random.default_rng(seed).permutation(len(grid))]
        self._next = 0
        self.levels = levels

    def ask(self, n: int) -> np.ndarray:
        batch = self._points[self._next : self._next + n]
        self._next += len(batch)
        return batch

    def tell(self, x, y, feasible) -> None:
        pass
