"""Synthetic scenarios: cheap test problems with the evaluation contract of a simulation."""

from __future__ import annotations

import os
import time

import numpy as np
from pymoo.core.problem import Problem
from pymoo.problems import get_problem

from adaptive_mpc.control.weights import theta_to_unit, validate_theta
from adaptive_mpc.scenario import SyntheticScenario
from adaptive_mpc.sim.objectives import NO_OBJECTIVES, EvaluationResult, Reason


class SyntheticFault(RuntimeError):
    """Raised on purpose inside the fault-injection ball of a synthetic scenario."""


class Spheres(Problem):
    """Three objectives f_i(x) = |x - c_i|^2 / d on the unit box of d = 5 variables.

    The Pareto set is the triangle spanned by the centres c_i: a 2-D set inside the 5-D box, so
    every variable matters and uniform sampling almost never comes near it — like the MPC weights,
    whose objectives change smoothly and strongly in all five exponents. The centres are fixed
    (no randomness): one per objective, well inside the box.
    """

    CENTRES = np.array([[0.25, 0.30, 0.70, 0.35, 0.60],
                        [0.75, 0.25, 0.30, 0.60, 0.35],
                        [0.40, 0.75, 0.55, 0.25, 0.70]])

    def __init__(self, n_var: int = 5):
        super().__init__(n_var=n_var, n_obj=3, xl=0.0, xu=1.0)

    def _evaluate(self, x, out, *args, **kwargs):
        d = x[:, None, :] - self.CENTRES[None, :, : self.n_var]
        out["F"] = np.sum(d * d, axis=2) / self.n_var


class SyntheticProblem:
    """theta -> objectives of a pymoo test problem on the unit box, crashing inside a ball."""

    def __init__(self, scenario: SyntheticScenario):
        self.scenario = scenario
        self._problem = Spheres() if scenario.problem == "spheres" else get_problem(scenario.problem, n_var=5, n_obj=3)

    def evaluate(self, theta) -> EvaluationResult:
        theta = validate_theta(theta)
        sc = self.scenario
        t0 = time.perf_counter()
        x = theta_to_unit(theta)
        reason, obj = Reason.OK, tuple(float(v) for v in self._problem.evaluate(x[None, :])[0])
        steps, margin = sc.steps_per_evaluation, np.nan
        if sc.crash_region is not None:
            dist = float(np.linalg.norm(x - np.asarray(sc.crash_region.centre)))
            # a finished run's margin, the closed loops' 1 - max |e_lat| / e_lat_max: how far outside it lies
            margin = float(np.clip(dist / sc.crash_region.radius - 1.0, 0.0, 1.0))
            if dist <= sc.fail_radius and sc.fail_mode == "raise":
                raise SyntheticFault(f"injected fault at distance {dist:.3f} from the crash centre")
            if dist <= sc.fail_radius and sc.fail_mode == "exit":
                os._exit(3)
            if dist < sc.crash_region.radius:
                reason, obj = Reason.CRASH_REGION, NO_OBJECTIVES
                if sc.crash_region.ends_early:
                    steps = max(1, round(steps * dist / sc.crash_region.radius))
        if sc.eval_time_s > 0:
            time.sleep(sc.eval_time_s)
        feasible = reason == Reason.OK
        return EvaluationResult(tuple(float(v) for v in theta), obj, feasible, reason.value,
                                steps, time.perf_counter() - t0 + sc.modelled_eval_time_s,
                                np.nan, np.nan,
                                "" if feasible else "inside the synthetic crash region",
                                margin=margin if feasible else np.nan)
