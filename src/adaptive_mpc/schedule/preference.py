"""Preferences -> one Pareto row: the augmented weighted Chebyshev (achievement scalarizing) function.

    s(y) = max_i w_i (y_i - z_i) + rho * sum_i w_i (y_i - z_i),   w = importance / sum(importance)

on objectives normalized by the ideal and nadir of the front the rows come from (the situation's
own front, not the hypervolume reference: a front that spans 0.07 m/s^2 of J3 against a reference
range of 2 m/s^2 would drown every preference). ``importance`` is "larger = matters more": it
multiplies the deviation (pymoo's ``ASF`` divides by its weights, the opposite convention). ``z`` is
the aspiration point (default: the ideal, 0 after normalization). The augmentation rho > 0 breaks
ties of the max term in favour of the row that is better elsewhere, so a weakly dominated row is
never chosen. Pure functions on numpy arrays; deterministic.
"""

from __future__ import annotations

import numpy as np

RHO = 1e-3
TIE_TOLERANCE = 1e-12


def front_bounds(front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ideal (per-objective minimum) of a front's rows (n, m) and its span to the nadir (1
    where all rows agree, so that such an objective normalizes to 0)."""
    front = np.asarray(front, dtype=float)
    ideal, nadir = front.min(axis=0), front.max(axis=0)
    return ideal, np.where(nadir > ideal, nadir - ideal, 1.0)


def normalize_by_front(y: np.ndarray, front: np.ndarray | None = None) -> np.ndarray:
    """(y - ideal) / (nadir - ideal) per objective, with the ideal and nadir of ``front`` (default:
    of the rows of ``y`` itself, shape (n, m))."""
    y = np.asarray(y, dtype=float)
    ideal, span = front_bounds(y if front is None else front)
    return (y - ideal) / span


def achievement(y_normalized: np.ndarray, importance, aspiration=None, rho: float = RHO) -> np.ndarray:
    """The augmented weighted Chebyshev value of each row (smaller is better)."""
    w = np.asarray(importance, dtype=float)
    if w.ndim != 1 or w.size != y_normalized.shape[1] or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"importance must be {y_normalized.shape[1]} finite non-negative numbers, not all 0; "
                         f"got {importance!r}")
    w = w / w.sum()
    z = np.zeros(y_normalized.shape[1]) if aspiration is None else np.asarray(aspiration, dtype=float)
    d = w * (y_normalized - z)
    return d.max(axis=1) + rho * d.sum(axis=1)


def situation_score(y_normalized: np.ndarray, importance, aspiration=None) -> np.ndarray:
    """The achievement of each row on the scale of its front: 0 at the front's ideal, 1 at its
    nadir (the achievement mapped affinely between its values there; the order of the rows is the
    achievement's). What mission and leg scores add up, weighted by time share."""
    m = y_normalized.shape[1]
    at_ideal, at_nadir = achievement(np.vstack([np.zeros(m), np.ones(m)]), importance, aspiration)
    return (achievement(y_normalized, importance, aspiration) - at_ideal) / (at_nadir - at_ideal)


def acceptable(front: np.ndarray, reservation: np.ndarray | None) -> np.ndarray:
    """The rows of ``front`` (n, m) within the reservation levels (physical units, inf = none); all
    rows when none is (the preference asks for more than the front offers)."""
    front = np.asarray(front, dtype=float)
    if reservation is None:
        return np.ones(len(front), dtype=bool)
    ok = np.all(front <= np.asarray(reservation, dtype=float), axis=1)
    return ok if ok.any() else np.ones(len(front), dtype=bool)


def near_ties(y: np.ndarray, importance, aspiration=None, tolerance: float = TIE_TOLERANCE,
              front: np.ndarray | None = None) -> np.ndarray:
    """The indices of the rows of ``y`` (objectives, n x m) whose achievement under the preference is
    within ``tolerance`` of the best, in row order (normalized by ``front``, default ``y``)."""
    s = achievement(normalize_by_front(y, front), importance, aspiration)
    return np.flatnonzero(s <= s.min() + max(tolerance, TIE_TOLERANCE))


def select_row(y: np.ndarray, importance, aspiration=None, thetas: np.ndarray | None = None,
               current_theta: np.ndarray | None = None, tolerance: float = TIE_TOLERANCE,
               front: np.ndarray | None = None) -> int:
    """The index of the row of ``y`` (objectives, n x m) that the preference picks; among rows whose
    achievement is within ``tolerance`` of the best (``near_ties``), the one closest in theta to
    ``current_theta``, else the best (the first of equals). Normalized by ``front``'s ideal and
    nadir (default: ``y``'s own)."""
    if thetas is None or current_theta is None:
        return int(np.argmin(achievement(normalize_by_front(y, front), importance, aspiration)))
    best = near_ties(y, importance, aspiration, tolerance, front)
    if len(best) > 1:
        dist = np.linalg.norm(np.asarray(thetas, dtype=float)[best] - np.asarray(current_theta, dtype=float), axis=1)
        return int(best[int(np.argmin(dist))])
    return int(best[0])
