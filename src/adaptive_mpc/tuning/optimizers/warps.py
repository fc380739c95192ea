"""The objectives as a MOBO's GPs model them: as they are, or, beyond the paper (the ``-warp``
variants), each as y or log(y + ``WARP_OFFSET``), whichever explains the finished runs better.

The urban loop's speed and lateral errors span two decades across the box (normalized 0.01 near the
front to 2.5 for a sluggish weighting), so a GP of y spends its variance on the far points and
resolves the front poorly; a GP of log(y + ``WARP_OFFSET``) does the opposite, and hurts an
objective without such a tail (DTLZ2's, the urban loop's acceleration). So per objective a GP of
the finished runs is fitted on both (2m outputs in one batch) and the one of higher marginal
likelihood in y's units (the log's with its Jacobian) models that objective, for VDP and the
objectives' GPs alike; chosen at every ask up to ``WARP_EVERY_ASK`` finished runs, and beyond
whenever these have grown by ``WARP_RECHOOSE_GROWTH``. A warp is monotone per objective, so
Pareto dominance is kept and NSGA-II on a Thompson sample finds the same Pareto set; TSEMO's
greedy selection reads the sample back in y's units (``inverse``).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from adaptive_mpc.tuning.surrogate import NUMERICAL_ERRORS, GPSurrogate, SurrogateError

#: log(y + WARP_OFFSET) of a normalized objective (y = 0 at the scenario's ideal, 1 at its reference)
WARP_OFFSET = 0.01
MIN_WARP_DATA = 5  # finished runs before the choice between y and its log
#: chosen again at every ask up to this many finished runs, and beyond it whenever these have grown
#: by WARP_RECHOOSE_GROWTH since the last choice
WARP_EVERY_ASK = 100
WARP_RECHOOSE_GROWTH = 0.25


class FinishedRunsGP(NamedTuple):
    """A GP fitted on the finished runs on the way to a choice of warps, and which of its outputs
    model the objectives as warped (virtual data points predict from it instead of fitting again)."""

    surrogate: GPSurrogate
    outputs: list[int]


class Warp(Protocol):
    """z = w(y), per objective and monotone: what the objectives' GPs model."""

    def forward(self, y: np.ndarray) -> np.ndarray:
        """z (n, m) of objectives y (n, m)."""
        ...

    def inverse(self, z: np.ndarray) -> np.ndarray:
        """y (n, m) of z (n, m)."""
        ...

    def choose(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, notes: list[str]) -> FinishedRunsGP | None:
        """Choose w again from the told runs (x (n, d), y (n, m), feasible (n,)) where due; what it
        fitted on the finished runs, where it chose; a fallback it took goes into ``notes``."""
        ...


class NoWarp:
    """z = y."""

    def forward(self, y: np.ndarray) -> np.ndarray:
        return y

    def inverse(self, z: np.ndarray) -> np.ndarray:
        return z

    def choose(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, notes: list[str]) -> None:
        return None


class LogWarpByLikelihood:
    """z_j = log(y_j + WARP_OFFSET) for the objectives j in ``logged`` (y below the ideal taken as
    the ideal), z_j = y_j for the others."""

    def __init__(self):
        #: (m,) per objective whether it is modelled as log(y + WARP_OFFSET); empty before a choice
        self.logged = np.zeros(0, dtype=bool)
        self.model = GPSurrogate()  # of the finished runs' y and log(y + WARP_OFFSET), 2m outputs
        self._chosen_at = 0  # finished runs at the last choice

    def forward(self, y: np.ndarray) -> np.ndarray:
        out = np.array(y, dtype=float, copy=True)
        logged = np.flatnonzero(self.logged)
        out[:, logged] = log_warp(out[:, logged])
        return out

    def inverse(self, z: np.ndarray) -> np.ndarray:
        out = np.array(z, dtype=float, copy=True)
        logged = np.flatnonzero(self.logged)
        out[:, logged] = np.exp(out[:, logged]) - WARP_OFFSET
        return out

    def choose(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, notes: list[str]) -> FinishedRunsGP | None:
        """Per objective y or log(y + WARP_OFFSET), of the higher marginal likelihood of a GP fitted
        on each, in y's units: log p(y) = log p(z) - Σ log(y + WARP_OFFSET), all 2m in one batch.
        Due at every ask from ``MIN_WARP_DATA`` finished runs to ``WARP_EVERY_ASK``, and beyond
        whenever their number has grown by ``WARP_RECHOOSE_GROWTH`` since the last choice; in between
        the choice stands (it settles as the data grow, and the 2m-output fit costs up to four
        times VDP's own at 1000 points). Where the fit fails the last choice stands."""
        n_ok = int(feasible.sum())
        due = MIN_WARP_DATA if n_ok < WARP_EVERY_ASK else (1 + WARP_RECHOOSE_GROWTH) * self._chosen_at
        if n_ok < due:
            return None
        finished = y[feasible]
        m, logged = finished.shape[1], log_warp(finished)
        try:
            self.model.fit(x[feasible], np.column_stack([finished, logged]))
            ll = self.model.log_likelihood()
        except (SurrogateError, *NUMERICAL_ERRORS) as exc:
            notes.append(f"the choice of warps failed ({exc}); the last one kept")
            return None
        self._chosen_at = n_ok
        self.logged = ll[m:] - logged.sum(axis=0) > ll[:m]
        return FinishedRunsGP(self.model, [j + m * bool(self.logged[j]) for j in range(m)])


def log_warp(y: np.ndarray) -> np.ndarray:
    return np.log(np.maximum(y, 0.0) + WARP_OFFSET)


#: the warps by the name a MOBO variant gives them ("auto": ``-warp`` in its name)
WARPS: dict[str, type[Warp]] = {"none": NoWarp, "auto": LogWarpByLikelihood}
