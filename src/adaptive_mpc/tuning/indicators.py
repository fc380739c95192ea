"""Pareto dominance and the hypervolume indicator (moocore), on normalized objectives (minimized)."""

from __future__ import annotations

import moocore
import numpy as np


def reference_point(n_objectives: int) -> np.ndarray:
    """The hypervolume reference of normalized objectives: the scenario's reference point maps to 1 in each."""
    return np.ones(n_objectives)


HV_REFERENCE = reference_point(3)  # of the paper's objectives J1..J3


def normalize_objectives(y, ideal, reference) -> np.ndarray:
    """y_n = (y - ideal) / (reference - ideal): the scenario's fixed normalization, reference -> 1."""
    ideal = np.asarray(ideal, dtype=float)
    return (np.asarray(y, dtype=float) - ideal) / (np.asarray(reference, dtype=float) - ideal)


def pareto_mask(y: np.ndarray) -> np.ndarray:
    """Non-dominated rows of y (n, m); rows with NaN (crashed runs) are never Pareto-optimal."""
    y = np.asarray(y, dtype=float)
    ok = np.all(np.isfinite(y), axis=1)
    mask = np.zeros(len(y), dtype=bool)
    if ok.any():
        mask[np.flatnonzero(ok)] = moocore.is_nondominated(y[ok])
    return mask


def hypervolume(y: np.ndarray, ref: np.ndarray = HV_REFERENCE) -> float:
    """Hypervolume dominated by the finite rows of y and bounded by ref; 0 without such rows."""
    y = np.asarray(y, dtype=float)
    y = y[np.all(np.isfinite(y), axis=1)] if y.size else y.reshape(0, len(ref))
    y = y[np.all(y < ref, axis=1)]
    if len(y) == 0:
        return 0.0
    return float(moocore.hypervolume(y, ref=ref))


def dominates(a: np.ndarray, b: np.ndarray) -> bool:
    """a Pareto-dominates b (minimization)."""
    return bool(np.all(a <= b) and np.any(a < b))
