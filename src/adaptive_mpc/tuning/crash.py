"""Training targets for crashed evaluations (paper section IV-A-3 and Algorithm 2).

``virtual_data_points``: GPs fitted on the successful runs only predict each crashed point
pessimistically, mu + gamma sigma with gamma = 3, bounded by the worst successful value per
objective; while any virtual point dominates a point of the current Pareto front, gamma += 0.5.

``constant_crash_value``: the variant without VDP (the paper's "-C") gives every crashed run the
scenario's hypervolume reference point, i.e. 1 in every normalized objective. That point is the
expert knowledge the paper asks for, already written in the scenario file: the worst performance
that still counts, so a crash counts as exactly that bad.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from adaptive_mpc.tuning.indicators import pareto_mask, reference_point
from adaptive_mpc.tuning.surrogate import GPSurrogate

GAMMA_START = 3.0
GAMMA_STEP = 0.5
MAX_GAMMA_STEPS = 200


def constant_crash_value(y: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    out = np.array(y, dtype=float, copy=True)
    out[~feasible] = reference_point(out.shape[1])
    return out


def _dominating_rows(virtual: np.ndarray, front: np.ndarray) -> np.ndarray:
    le = np.all(virtual[:, None, :] <= front[None, :, :], axis=2)
    lt = np.any(virtual[:, None, :] < front[None, :, :], axis=2)
    return np.any(le & lt, axis=1)


def any_dominates(virtual: np.ndarray, front: np.ndarray) -> bool:
    """Whether some virtual point Pareto-dominates some front point."""
    return bool(_dominating_rows(virtual, front).any())


def virtual_data_points(x: np.ndarray, y: np.ndarray, feasible: np.ndarray, surrogate: GPSurrogate,
                        fitted: Sequence[int] | None = None) -> tuple[np.ndarray, float]:
    """Targets for all points (observed where feasible, virtual where crashed) and the final gamma.

    ``surrogate`` is fitted on the successful runs only (it keeps its hyperparameters between
    calls); ``fitted``: it already is, and these of its outputs are y's columns. With fewer than
    two successful runs there is nothing to predict from, and the constant value stands in.
    """
    feasible = np.asarray(feasible, dtype=bool)
    if feasible.all():
        return np.array(y, dtype=float, copy=True), GAMMA_START
    if feasible.sum() < 2:
        return constant_crash_value(y, feasible), GAMMA_START
    ok = y[feasible]
    if fitted is None:
        surrogate.fit(x[feasible], ok)
    mu, sd = surrogate.predict(x[~feasible], output=fitted)
    worst = ok.max(axis=0)
    front = ok[pareto_mask(ok)]
    gamma = GAMMA_START
    for _ in range(MAX_GAMMA_STEPS):
        virtual = np.minimum(mu + gamma * sd, worst)
        if not any_dominates(virtual, front):
            break
        gamma += GAMMA_STEP
    else:  # sigma ~ 0 far from any crash: such points take the bound itself, which dominates nothing
        virtual = np.where(_dominating_rows(virtual, front)[:, None], worst, virtual)
    out = np.array(y, dtype=float, copy=True)
    out[~feasible] = virtual
    return out, gamma
