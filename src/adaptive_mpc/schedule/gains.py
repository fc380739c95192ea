"""The statistics of a validation (``schedule.validate``): the median gain's bootstrap interval, the
best fixed rows chosen in hindsight, and the gain a table predicts for scheduling."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from adaptive_mpc.schedule.mission.score import mission_score
from adaptive_mpc.schedule.policy import WorldPolicy
from adaptive_mpc.schedule.preference import normalize_by_front, situation_score
from adaptive_mpc.schedule.selection import candidate_front
from adaptive_mpc.schedule.table import ParetoTable

CONFIDENCE = 0.95
RESAMPLES = 10_000
#: the best fixed rows are searched exhaustively over all combinations up to this many (mission
#: score per seed), else by coordinate descent from each leg's own best row
EXHAUSTIVE_LIMIT = 20_000_000


def bootstrap_median(values: Sequence[float], resamples: int = RESAMPLES, confidence: float = CONFIDENCE,
                     seed: int = 0) -> tuple[float, float, float]:
    """The median of ``values`` and a percentile-bootstrap interval of it (resampling the values)."""
    v = np.asarray(values, dtype=float)
    med = float(np.median(v))
    if len(v) < 2 or np.all(v == v[0]):
        return med, med, med
    rng = np.random.default_rng(seed)
    meds = np.median(v[rng.integers(0, len(v), size=(resamples, len(v)))], axis=1)
    lo, hi = np.quantile(meds, [(1 - confidence) / 2, (1 + confidence) / 2])
    return med, float(lo), float(hi)


def row_scores(table: ParetoTable, world: WorldPolicy) -> tuple[np.ndarray, np.ndarray]:
    """Each row's leg score by the table's own per-situation objectives (time share x achievement,
    each situation normalized by its front as the mission score does; inf where a situation it
    met has no objectives or front), and its achievement per situation (rows x the situations with
    a preference, in table order; inf where it did not occur)."""
    names = [n for n in table.situations if n in world.preferences]
    fronts = {n: candidate_front(table, n, world.preferences[n])[1] for n in names}
    score = np.full(len(table.rows), np.inf)
    per = np.full((len(table.rows), len(names)), np.inf)
    for i, row in enumerate(table.rows):
        total = 0.0
        for j, n in enumerate(names):
            sit = row.situations.get(n)
            if sit is None or sit.time_share <= 0:
                continue
            if sit.objectives is None or not len(fronts[n]):
                total = math.inf
                break
            y = np.array([[sit.objectives[k] for k in table.objective_names]])
            pref = world.preferences[n]
            per[i, j] = float(situation_score(normalize_by_front(y, fronts[n]), pref.importance, pref.aspiration)[0])
            total += sit.time_share * per[i, j]
        score[i] = total
    return score, per


def predicted_gain(table: ParetoTable, world: WorldPolicy) -> dict:
    """What the table promises for one leg: the leg score (time share x achievement, each
    situation normalized by its front as the mission score does) of its best single row at the
    calibration's own per-situation objectives, and of each situation's best row in that row's time
    split, without transition cost; their gain."""
    names = [n for n in table.situations if n in world.preferences]
    score, per = row_scores(table, world)
    if not np.isfinite(score).any():
        return {"best_row": None, "best_row_score": None, "oracle_score": None, "gain": None}
    best = int(np.argmin(score))
    oracle = 0.0
    for j, n in enumerate(names):
        sit = table.rows[best].situations.get(n)
        if sit is not None and sit.time_share > 0:
            oracle += sit.time_share * float(np.min(per[:, j]))
    return {"best_row": best, "best_row_score": float(score[best]), "oracle_score": oracle,
            "gain": float(1.0 - oracle / score[best]) if score[best] > 0 else 0.0}


def best_fixed_rows(arrays: list[tuple[np.ndarray, np.ndarray]]) -> tuple[list[int], np.ndarray]:
    """One row per leg with the lowest mean mission score over the seeds, among rows that finish
    every seed; and that combination's mission score per seed."""
    feasible = [np.flatnonzero(np.all(np.isfinite(s), axis=1)) for s, _ in arrays]
    if not all(len(f) for f in feasible):
        return [], np.full(arrays[0][0].shape[1], np.inf)
    sizes = [len(f) for f in feasible]
    if math.prod(sizes) * arrays[0][0].shape[1] <= EXHAUSTIVE_LIMIT:
        num, den = 0.0, 0.0
        for j, ((s, d), f) in enumerate(zip(arrays, feasible, strict=True)):
            shape = [1] * len(arrays) + [s.shape[1]]
            shape[j] = len(f)
            num = num + (s[f] * d[f]).reshape(shape)
            den = den + d[f].reshape(shape)
        mean = (num / den).mean(axis=-1)
        pick = np.unravel_index(int(np.argmin(mean)), mean.shape)
        combo = [int(f[i]) for f, i in zip(feasible, pick, strict=True)]
    else:  # coordinate descent from each leg's own best row
        combo = [int(f[np.argmin(s[f].mean(axis=1))]) for (s, _), f in zip(arrays, feasible, strict=True)]
        improved = True
        while improved:
            improved = False
            for j, f in enumerate(feasible):
                scores = [np.mean(_combo_scores(arrays, combo[:j] + [int(r)] + combo[j + 1:])) for r in f]
                r = int(f[int(np.argmin(scores))])
                if r != combo[j]:
                    combo[j], improved = r, True
    return combo, _combo_scores(arrays, combo)


def _combo_scores(arrays, combo: list[int]) -> np.ndarray:
    s = np.array([a[0][r] for a, r in zip(arrays, combo, strict=True)])
    d = np.array([a[1][r] for a, r in zip(arrays, combo, strict=True)])
    return np.array([mission_score(s[:, k], d[:, k]) for k in range(s.shape[1])])
