"""theta -> EvaluationResult for a scenario: the black box the optimizers see."""

from __future__ import annotations

import time
import traceback

import numpy as np

from adaptive_mpc.control.mpfc import MPFC, MPFCConfig
from adaptive_mpc.control.weights import theta_to_weights, validate_theta
from adaptive_mpc.scenario import UrbanScenario
from adaptive_mpc.sim.objectives import EvaluationResult, Reason, objectives
from adaptive_mpc.sim.runner import MpcHook, RunOutcome, run_lap
from adaptive_mpc.sim.urban import UrbanWorld
from adaptive_mpc.vehicle.params import BMW_320I, VehicleParams


class UrbanSimulation:
    """The urban-loop experiment; the MPFC is built once and reused for every theta."""

    def __init__(self, scenario: UrbanScenario, solver: str | None = None, vehicle: VehicleParams = BMW_320I):
        self.scenario = scenario
        self.world = UrbanWorld.from_scenario(scenario)
        c = scenario.controller
        self.config = MPFCConfig(c.sample_time_s, c.horizon_steps, solver or c.solver)
        self.mpfc = MPFC(vehicle, self.world.lane, self.world.speed,
                         theta_to_weights(c.default_theta), self.config)

    @property
    def default_theta(self) -> np.ndarray:
        return np.array(self.scenario.controller.default_theta)

    def run(self, theta, on_mpc_step: MpcHook | None = None) -> RunOutcome:
        """One closed-loop lap with the weights of ``theta`` (validated first)."""
        self.mpfc.set_weights(theta_to_weights(theta))
        return run_lap(self.world, self.mpfc, self.scenario.simulation, on_mpc_step)

    def evaluate(self, theta) -> EvaluationResult:
        """Objectives and crash flag of theta; never raises for a valid theta."""
        theta = validate_theta(theta)
        t0 = time.perf_counter()
        try:
            out = self.run(theta)
        except Exception as exc:  # a broken run is a crashed evaluation, not a crashed calibration
            detail = "".join(traceback.format_exception_only(exc)).strip()
            return EvaluationResult(tuple(float(x) for x in theta), (np.nan,) * 3, False, Reason.EXCEPTION.value, 0,
                                    time.perf_counter() - t0, np.nan, np.nan, detail)
        return result_of(theta, out, time.perf_counter() - t0)


def result_of(theta: np.ndarray, out: RunOutcome, wall_time_s: float) -> EvaluationResult:
    traj = out.trajectory
    feasible = out.reason == Reason.OK
    obj = tuple(float(j) for j in objectives(traj)) if feasible else (np.nan,) * 3
    solve_ms = traj.mpc_signal("solve_time_s") * 1e3
    return EvaluationResult(
        theta=tuple(float(t) for t in theta),
        objectives=obj,
        feasible=feasible,
        reason=out.reason.value,
        steps=traj.n,
        wall_time_s=wall_time_s,
        solve_time_ms_median=float(np.median(solve_ms)),
        solve_time_ms_p99=float(np.percentile(solve_ms, 99)),
        detail=out.detail,
    )
