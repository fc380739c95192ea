"""The paper's adaptive batch size (section IV-A-1)."""

from __future__ import annotations

import math

P_OVERHEAD_DESIRED = 0.2


def adaptive_batch_size(overhead_s: float | None, sim_time_s: float | None,
                        p_desired: float = P_OVERHEAD_DESIRED) -> int:
    """S_k = ceil(t_o,k-1 / (p_o,des * t_sim,k-1)); 1 before any iteration has been timed."""
    if overhead_s is None or sim_time_s is None or sim_time_s <= 0:
        return 1
    return max(1, math.ceil(overhead_s / (p_desired * sim_time_s)))
