"""The mission score and the leg and situation scores it is made of (lower is better).

**Mission score**: the sum over every leg's situations of the situation's share of the mission's
time times the situation score (``preference.situation_score``: the achievement under the
situation's preference on the scale of the situation's front, 0 at its ideal and 1 at its nadir) of
the objectives measured over that situation's steps, normalized by the ideal and nadir of the
situation's front in the leg's table (within the preference's reservation levels), as the selection
normalizes them. So a score of 0 is every situation's ideal and 1 its nadir (above 1: worse than the
worst row of the front). A crashed leg makes it infinite.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from adaptive_mpc.schedule.preference import normalize_by_front, situation_score
from adaptive_mpc.schedule.selection import candidate_front
from adaptive_mpc.schedule.table import ParetoTable
from adaptive_mpc.sim.objectives import N_OBJECTIVES, EvaluationResult


def mission_score(leg_scores: Sequence[float], durations_s: Sequence[float]) -> float:
    """Sum over legs of (leg time / mission time) x leg score; inf if a leg crashed (inf/NaN score)."""
    scores, d = np.asarray(leg_scores, dtype=float), np.asarray(durations_s, dtype=float)
    if not np.all(np.isfinite(scores)) or d.sum() <= 0:
        return math.inf
    return float(np.dot(scores, d) / d.sum())


#: the scale of leg and mission scores; the caches of scored runs (``validate``, ``refine``) key on it
SCORE_SCALE = "situation score: front ideal 0, nadir 1"


def situation_scores(result: EvaluationResult, table: ParetoTable, situations) -> tuple[dict[str, float], float]:
    """Per situation that occurred in ``result``: the situation score of its measured objectives
    (``preference.situation_score``: under the situation's preference, normalized by the situation's
    front in ``table``); and the leg score (the time-share-weighted sum; inf for a crashed run or a
    situation the table has no front for)."""
    if not result.feasible:
        return {}, math.inf
    return score_situations(table, situations, {name: (sit.time_share, sit.objectives)
                                                for name, sit in result.situations.items()})


def score_situations(table: ParetoTable, world, measured: Mapping[str, tuple[float, Sequence[float]]]
                     ) -> tuple[dict[str, float], float]:
    """Per situation of ``measured`` ({name: (time share, objectives J1..J3)}, as any loop can
    measure them) its situation score and the leg score, the time-share-weighted sum (inf where a
    situation that took time has no preference or front in ``table``, or non-finite objectives)."""
    out, total = {}, 0.0
    for name, (share, objectives) in measured.items():
        if share <= 0:
            continue
        pref = world.preferences.get(name)
        front = candidate_front(table, name, pref)[1] if pref is not None else np.empty((0, N_OBJECTIVES))
        if not len(front) or objectives is None or not all(np.isfinite(objectives)):
            return out, math.inf
        y = normalize_by_front(np.array([objectives], dtype=float), front)
        out[name] = float(situation_score(y, pref.importance, pref.aspiration)[0])
        total += share * out[name]
    return out, total


def leg_score(table: ParetoTable, world, measured: Mapping[str, tuple[float, Sequence[float]]]) -> float:
    """The leg score of objectives measured per situation, as ``adaptive-mpc run`` scores a leg:
    sum over situations of time share x situation score, each normalized by the situation's front.

    Args:
        table: the leg's Pareto table, whose per-situation fronts set each situation's scale.
        world: the ``WorldPolicy`` of the table's world: each situation's preference.
        measured: {situation name: (time share in [0, 1], objectives (J1 m/s, J2 m, J3 m/s^2))},
            as any loop can measure them; situations with no time share are left out.

    Returns:
        The leg score: 0 = every situation's ideal, 1 = its nadir (lower is better); inf where a
        situation that took time has no preference or front in ``table``, or non-finite objectives.
    """
    return score_situations(table, world, measured)[1]
