"""The evaluator of a scenario: the object whose ``evaluate(theta)`` the optimizers' executors call."""

from __future__ import annotations

from typing import Protocol

from adaptive_mpc.scenario import AnyScenario, SyntheticScenario
from adaptive_mpc.sim.objectives import EvaluationResult


class Evaluator(Protocol):
    def evaluate(self, theta) -> EvaluationResult: ...


def make_evaluator(scenario: AnyScenario) -> Evaluator:
    if isinstance(scenario, SyntheticScenario):
        from adaptive_mpc.sim.synthetic import SyntheticProblem

        return SyntheticProblem(scenario)
    from adaptive_mpc.sim.simulation import make_simulation

    return make_simulation(scenario)
