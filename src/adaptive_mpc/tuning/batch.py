"""The adaptive batch size: the paper's rule (section IV-A-1) and the robust rule, the default.

The paper sizes batch k from the previous iteration alone, S_k = ceil(t_o,k-1 / (p_o,des * t_sim,k-1)),
with t_sim,k-1 the mean simulation time of batch k-1. A batch that crashes early is cheap, so the
rule reads it as cheap simulation and asks for a huge next batch, chosen from a model of a handful
of points (on the urban loop: one 0.235 s crash after a 2.6 s ask gave a batch of 56 from a GP of six
points). The robust rule keeps the paper's target ratio but

- estimates t_sim as what a full evaluation costs: the median time of the feasible evaluations so
  far (of all of them while none is feasible), not the mean of the last batch;
- lets a batch at most double from one iteration to the next;
- keeps a batch to at most a quarter of the observations it is chosen from (at least one point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

P_OVERHEAD_DESIRED = 0.2
BATCH_RULES = ("robust", "paper")
MAX_GROWTH = 2.0  # robust: S_k <= 2 S_k-1
MAX_SHARE_OF_DATA = 0.25  # robust: S_k <= n / 4


def adaptive_batch_size(overhead_s: float | None, sim_time_s: float | None,
                        p_desired: float = P_OVERHEAD_DESIRED) -> int:
    """The paper's S_k = ceil(t_o,k-1 / (p_o,des * t_sim,k-1)); 1 before any iteration has been timed."""
    if overhead_s is None or sim_time_s is None or sim_time_s <= 0:
        return 1
    return max(1, math.ceil(overhead_s / (p_desired * sim_time_s)))


def full_evaluation_time_s(times_s: Sequence[float], feasible: Sequence[bool]) -> float | None:
    """What one full evaluation costs: the median time of the feasible evaluations (of all, while
    none is feasible); None without any."""
    pool = [t for t, ok in zip(times_s, feasible, strict=True) if ok] or list(times_s)
    if not pool:
        return None
    pool = sorted(pool)
    mid = len(pool) // 2
    return pool[mid] if len(pool) % 2 else 0.5 * (pool[mid - 1] + pool[mid])


def robust_batch_size(overhead_s: float | None, full_eval_s: float | None, previous_batch: int, observations: int,
                      p_desired: float = P_OVERHEAD_DESIRED) -> int:
    """The robust S_k: the paper's ratio against a full evaluation's time, at most ``MAX_GROWTH``
    times the previous batch and at most ``MAX_SHARE_OF_DATA`` of the observations (at least 1)."""
    s = adaptive_batch_size(overhead_s, full_eval_s, p_desired)
    s = min(s, max(1, math.floor(MAX_GROWTH * previous_batch)))
    return max(1, min(s, math.floor(MAX_SHARE_OF_DATA * observations)))
