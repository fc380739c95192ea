"""Synthetic scenarios: cheap test problems with the evaluation contract of a simulation."""

from __future__ import annotations

import os
import time

import numpy as np
from pymoo.problems import get_problem

from adaptive_mpc.control.weights import THETA_MAX, THETA_MIN, validate_theta
from adaptive_mpc.scenario import SyntheticScenario
from adaptive_mpc.sim.objectives import EvaluationResult, Reason


class SyntheticFault(RuntimeError):
    """Raised on purpose inside the fault-injection ball of a synthetic scenario."""


class SyntheticProblem:
    """theta -> objectives of a pymoo test problem on the unit box, crashing inside a ball."""

    def __init__(self, scenario: SyntheticScenario):
        self.scenario = scenario
        self._problem = get_problem(scenario.problem, n_var=5, n_obj=3)

    def evaluate(self, theta) -> EvaluationResult:
        theta = validate_theta(theta)
        sc = self.scenario
        t0 = time.perf_counter()
        x = (theta - THETA_MIN) / (THETA_MAX - THETA_MIN)
        reason, obj = Reason.OK, tuple(float(v) for v in self._problem.evaluate(x[None, :])[0])
        if sc.crash_region is not None:
            dist = float(np.linalg.norm(x - np.asarray(sc.crash_region.centre)))
            if dist <= sc.fail_radius and sc.fail_mode == "raise":
                raise SyntheticFault(f"injected fault at distance {dist:.3f} from the crash centre")
            if dist <= sc.fail_radius and sc.fail_mode == "exit":
                os._exit(3)
            if dist < sc.crash_region.radius:
                reason, obj = Reason.CRASH_REGION, (np.nan,) * 3
        if sc.eval_time_s > 0:
            time.sleep(sc.eval_time_s)
        feasible = reason == Reason.OK
        return EvaluationResult(tuple(float(v) for v in theta), obj, feasible, reason.value,
                                sc.steps_per_evaluation, time.perf_counter() - t0, np.nan, np.nan,
                                "" if feasible else "inside the synthetic crash region")
