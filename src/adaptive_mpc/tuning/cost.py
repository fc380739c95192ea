"""The paper's cost measure (section V-B): simulation steps plus the optimizer's overhead, converted to
steps by the mean time of one simulation step so far.

One accounting for both sides of it: the calibration loop keeps a running ``Cost`` to size its
batches and spend its budget, and the benchmark harness reads the same totals back from an archive,
one value per evaluation in archive order (``cumulative_steps``), to draw hypervolume over steps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.sim.objectives import EvaluationResult
from adaptive_mpc.tuning.archive import Row

TIME_MODELS = ("measured", "paper")
PAPER_SECONDS_PER_STEP = 20.0 / 8.4e3  # the paper's lap: ~20 s of Simulink RSim for 8.4e3 steps


def evaluation_time_s(r: EvaluationResult, time_model: str | float) -> float:
    """What an evaluation costs in time under ``time_model``: its wall time ("measured"), the paper's
    RSim time for its steps ("paper"), or a declared number of seconds."""
    if time_model == "measured":
        return r.wall_time_s
    if time_model == "paper":
        return r.steps * PAPER_SECONDS_PER_STEP
    return float(time_model)


@dataclass
class Cost:
    """Running totals of the paper's cost measure."""

    sim_steps: int = 0
    sim_time_s: float = 0.0
    overhead_s: float = 0.0
    overhead_steps: float = 0.0
    evaluations: int = 0
    crashes: int = 0

    def add(self, r: EvaluationResult, time_s: float | None = None) -> None:
        """One finished evaluation, costing ``time_s`` (default: its wall time)."""
        self.sim_steps += r.steps
        self.sim_time_s += r.wall_time_s if time_s is None else time_s
        self.evaluations += 1
        self.crashes += not r.feasible

    def add_overhead(self, overhead_s: float, overhead_steps: float | None = None) -> float:
        """An iteration's optimizer overhead; converted to steps at the mean time per step so far
        unless the steps are given (an archived iteration). Returns the steps added."""
        if overhead_steps is None:
            overhead_steps = overhead_s / self.time_per_step_s if self.sim_steps else 0.0
        self.overhead_s += overhead_s
        self.overhead_steps += overhead_steps
        return overhead_steps

    @property
    def time_per_step_s(self) -> float:
        return self.sim_time_s / self.sim_steps if self.sim_steps else math.nan

    @property
    def steps_used(self) -> float:
        return self.sim_steps + self.overhead_steps

    @property
    def overhead_share(self) -> float:
        return self.overhead_steps / self.steps_used if self.steps_used else 0.0

    def evaluations_left(self, budget_evals: int | None, budget_steps: int | None) -> int:
        """How many more evaluations the budget allows (a step budget: at the mean steps per
        evaluation so far; unbounded before the first one, so that the first batch goes whole)."""
        if budget_evals is not None:
            return budget_evals - self.evaluations
        left = budget_steps - self.steps_used
        if left <= 0:
            return 0
        if not self.evaluations:
            return 2**31
        return max(1, math.ceil(left / (self.sim_steps / self.evaluations)))


def cumulative_steps(rows: Iterable[Row], iterations: Mapping[int, Mapping]) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative simulation steps and cumulative overhead steps after each finished evaluation of an
    archive, in archive order. An iteration's ask overhead counts before its first evaluation and its
    tell overhead after its last one (they are split in the ratio of the archived ask and tell times).

    Args:
        rows: the archive's rows (``Archive.rows()``); unfinished ones are skipped.
        iterations: the archive's iteration records by iteration number.
    Returns:
        (sim_steps, overhead_steps), one value per finished evaluation each.
    """
    sim, over = [], []
    total_sim, total_over = 0.0, 0.0
    current, tell_left = None, 0.0
    for row in rows:
        if not row.done:
            continue
        if row.iteration != current:
            total_over += tell_left  # the previous iteration's tell came before this ask
            it = iterations.get(row.iteration, {})
            ask_s, tell_s = it.get("ask_overhead_s") or 0.0, it.get("tell_overhead_s") or 0.0
            steps = it.get("overhead_steps") or 0.0
            ask_share = ask_s / (ask_s + tell_s) if ask_s + tell_s > 0 else 1.0
            total_over += ask_share * steps
            current, tell_left = row.iteration, (1.0 - ask_share) * steps
        total_sim += row.result.steps
        sim.append(total_sim)
        over.append(total_over)
    return np.array(sim), np.array(over)
