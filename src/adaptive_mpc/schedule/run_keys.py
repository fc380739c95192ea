"""What a cached run of a table depends on, beside its scenario, row or schedule and seed
(``sim.runner.run_key`` makes the key of it all): the table's content, with or without what its
refinement adds, and what a run's score is measured by. ``validate`` and ``refine`` key on these,
so their caches stay valid exactly as long as these stay the same."""

from __future__ import annotations

import hashlib

from adaptive_mpc.schedule.mission.score import SCORE_SCALE
from adaptive_mpc.schedule.policy import WorldPolicy
from adaptive_mpc.schedule.table import ParetoTable


def table_digest(table: ParetoTable) -> str:
    """The SHA-256 of the table's JSON: what a scheduled run depends on.

    Args:
        table: the Pareto table.

    Returns:
        64 hex digits.
    """
    return hashlib.sha256(table.model_dump_json().encode()).hexdigest()


def rows_digest(table: ParetoTable) -> str:
    """The digest of a table without what its refinement adds — the schedule, the rows'
    robustness, the safe row (what a run with fixed or given rows depends on).

    Args:
        table: the Pareto table.

    Returns:
        64 hex digits, the same before and after ``adaptive-mpc refine``.
    """
    rows = [r.model_copy(update={"robustness": None}) for r in table.rows]
    return table_digest(table.model_copy(update={"schedule": None, "safe_row": None, "rows": rows}))


def scored_by(world: WorldPolicy) -> str:
    """What a run's score depends on beyond the run itself: the world's policy (its situations and
    preferences) and the score's scale.

    Args:
        world: the policy of the leg's world.

    Returns:
        A string to key on (not hashed: ``run_key`` hashes it with the rest).
    """
    return world.model_dump_json() + SCORE_SCALE
