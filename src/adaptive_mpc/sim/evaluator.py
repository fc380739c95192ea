"""The evaluator of a scenario: the object whose ``evaluate(theta)`` the optimizers' executors call."""

from __future__ import annotations

from typing import Protocol

from adaptive_mpc.sim.objectives import EvaluationResult
from adaptive_mpc.sim.registry import scenario_kind


class Evaluator(Protocol):
    def evaluate(self, theta) -> EvaluationResult: ...


def make_evaluator(scenario) -> Evaluator:
    """A test problem's own evaluator, or the closed-loop simulation of a driving scenario."""
    entry = scenario_kind(scenario.kind)
    if entry.evaluator is not None:
        return entry.evaluator(scenario)
    from adaptive_mpc.sim.simulation import make_simulation

    return make_simulation(scenario)
