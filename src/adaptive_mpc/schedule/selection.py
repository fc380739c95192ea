"""Selection, pure: which rows a preference chooses among in a situation, and the row it picks.

The scheduler's live selection (``Scheduler``), the table's explanation (``schedule.explain``),
the refinement's candidates and the mission score all rank rows through these functions.
"""

from __future__ import annotations

import numpy as np

from adaptive_mpc.schedule.policy import Preference, WorldPolicy
from adaptive_mpc.schedule.preference import acceptable, select_row
from adaptive_mpc.schedule.table import ParetoTable, worst_margin

#: rows whose achievement is within this of the best count as equal, and the one closest in theta to
#: the weights in force is taken: a smaller jump of the weights at nearly no cost in the preference.
#: Small, because fronts can be flat in a preference's achievement: the largest value that ties at
#: most a tenth of every shipped situation front's candidates, on a grid of 1, 2, 3, 5, 8 x 10^k
#: (on the re-evaluated highway table 0.005 tied 23 of the 54 rows of the "follow" front, 0.02 27,
#: and with 0.02 an earlier tour lost to its best fixed rows, CHANGELOG.md, Scheduling; with the
#: margin reservation that front has 52 candidates and 0.001 ties 12, 0.0005 7, 0.0003 at most 5).
#: Live selection only: a refined schedule's rows are not chosen by it
NEAR_TIE = 0.0003


def candidate_front(table: ParetoTable, situation: str, preference: Preference) -> tuple[list[int], np.ndarray]:
    """The rows a preference chooses among in ``situation`` and their objectives there: the rows of
    the situation's front within the preference's reservation levels (all of them when none is),
    and of those the rows that keep its ``min_margin`` under every perturbation the table measured
    (all of them when none does, or the table measured none: ``waived_margins`` names those)."""
    rows, y, ok, robust = _reserved_and_robust(table, situation, preference)
    if robust is not None and robust.any():
        ok = robust
    return [r for r, keep in zip(rows, ok, strict=True) if keep], y[ok]


def _reserved_and_robust(table: ParetoTable, situation: str, preference: Preference):
    """The situation's front (rows, objectives), the mask of its rows within the reservation
    levels, and of those the rows that keep ``min_margin`` (None: the preference asks no margin)."""
    rows, y = table.situation_front(situation)
    ok = acceptable(y, preference.reservation_vector(table.objective_names))
    if preference.min_margin is None:
        return rows, y, ok, None
    margins = [worst_margin(table.rows[r].robustness) for r in rows]
    return rows, y, ok, ok & np.array([m is not None and m >= preference.min_margin for m in margins], dtype=bool)


def pessimistic_front(table: ParetoTable, situation: str, preference: Preference,
                      caution: float) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The candidate front (``candidate_front``): its rows, their mean objectives and those taken
    pessimistically, mean + ``caution`` x standard error (what live selection ranks; normalize
    by the means' front)."""
    rows, y = candidate_front(table, situation, preference)
    return rows, y, (y + caution * table.situation_se(situation, rows) if caution > 0 and rows else y)


def select_live(table: ParetoTable, situation: str, preference: Preference, caution: float = 0.0,
                current_theta: np.ndarray | None = None, tolerance: float = NEAR_TIE) -> int | None:
    """The row a preference picks in ``situation`` (``Scheduler``'s live selection): on the
    candidate front, objectives as mean + ``caution`` x standard error, normalized by the front of
    the means; near ties broken towards ``current_theta``. None: no candidate."""
    rows, y, pessimistic = pessimistic_front(table, situation, preference, caution)
    if not rows:
        return None
    thetas = np.array([table.rows[i].theta for i in rows])
    return rows[select_row(pessimistic, preference.importance, preference.aspiration, thetas, current_theta,
                           tolerance, front=y)]


def refined_for(table: ParetoTable, world: WorldPolicy) -> bool:
    """Whether ``table``'s refined schedule was made for ``world``'s preferences."""
    return table.schedule is not None and table.schedule.preferences == world.preferences_digest()


def waived_margins(table: ParetoTable, world: WorldPolicy) -> dict[str, float | None]:
    """The situations whose preference asks a ``min_margin`` that no candidate keeps, so that
    ``candidate_front`` waives it there.

    Args:
        table: a Pareto table of ``world``'s kind.
        world: the world's policy (its preferences).

    Returns:
        Situation -> the best worst-case margin among its reservation's rows (None where the table
        measured no robustness), for every situation where the margin is waived.
    """
    out = {}
    for name, pref in world.preferences.items():
        if pref.min_margin is None or name not in table.situations:
            continue
        rows, _, ok, robust = _reserved_and_robust(table, name, pref)
        if not robust.any():
            known = [m for r, keep in zip(rows, ok, strict=True) if keep
                     and (m := worst_margin(table.rows[r].robustness)) is not None]
            out[name] = max(known) if known else None
    return out
