"""theta -> EvaluationResult for a scenario: the black box the optimizers see."""

from __future__ import annotations

import time
import traceback
from collections.abc import Sequence

import numpy as np

from adaptive_mpc.control.mpfc import MPFC, MPFCConfig
from adaptive_mpc.control.weights import theta_to_weights, validate_theta
from adaptive_mpc.path import ReferencePath, Segment
from adaptive_mpc.scenario import HighwayScenario, ParkingScenario, UrbanScenario
from adaptive_mpc.sim.loop import RunOutcome, run_closed_loop
from adaptive_mpc.sim.objectives import EvaluationResult, Reason, objectives
from adaptive_mpc.sim.urban import UrbanWorld
from adaptive_mpc.sim.world import Hook, World
from adaptive_mpc.vehicle.params import BMW_320I, VehicleParams


class ClosedLoopSimulation:
    """A scenario's experiment: its world and one MPFC, built once and reused for every theta.

    ``run`` drives one episode through the one closed loop (``sim.loop``) with ``hooks`` called in
    order before every MPC step; ``seed`` picks the episode of the highway-env worlds.
    """

    scenario: UrbanScenario | HighwayScenario | ParkingScenario
    world: World
    mpfc: MPFC
    seed: int = 0
    steps_per_record = 1  # simulator steps behind one trajectory row

    def _config(self, solver: str | None) -> MPFCConfig:
        c = self.scenario.controller
        return MPFCConfig(c.sample_time_s, c.horizon_steps, solver or c.solver)

    @property
    def default_theta(self) -> np.ndarray:
        return np.array(self.scenario.controller.default_theta)

    @property
    def duration_s(self) -> float:
        """Nominal simulated time of one run (for progress bars)."""
        raise NotImplementedError

    def run(self, theta, hooks: Sequence[Hook] = ()) -> RunOutcome:
        """One closed-loop run with the weights of ``theta`` (validated first) in force from step 0,
        unless a hook changes them."""
        self.mpfc.set_weights(theta_to_weights(theta))
        return run_closed_loop(self.world, self.mpfc, self.scenario.crash, self.seed, hooks)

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
        return result_of(theta, out, time.perf_counter() - t0, self.steps_per_record)


class UrbanSimulation(ClosedLoopSimulation):
    """The urban loop on the native plant."""

    def __init__(self, scenario: UrbanScenario, solver: str | None = None, vehicle: VehicleParams = BMW_320I):
        self.scenario = scenario
        self.world = UrbanWorld(scenario, vehicle)
        self.mpfc = MPFC(vehicle, self.world.lane, self.world.speed,
                         theta_to_weights(scenario.controller.default_theta), self._config(solver))

    @property
    def duration_s(self) -> float:
        return self.world.speed.lap_time_s()


class HighwaySimulation(ClosedLoopSimulation):
    """highway-v0 with the scenario's seeded traffic; ``render`` keeps RGB frames possible
    (``world.on_frame``)."""

    def __init__(self, scenario: HighwayScenario, solver: str | None = None, render: bool = False):
        from adaptive_mpc.sim.highway import HighwayWorld

        self.scenario = scenario
        self.world = HighwayWorld(scenario, render=render)
        self.world.reset_episode(scenario.highway.seed)  # the first reference, for building the MPFC
        self.mpfc = MPFC(self.world.vehicle, self.world.path, self.world.speed,
                         theta_to_weights(scenario.controller.default_theta), self._config(solver))
        h = scenario.highway
        self.steps_per_record = h.simulation_frequency_hz // h.policy_frequency_hz
        self.seed = h.seed

    @property
    def duration_s(self) -> float:
        return self.scenario.highway.episode_s


class ParkingSimulation(ClosedLoopSimulation):
    """parking-v0 with walls and parked cars; Reeds-Shepp plan per seed (``world.on_frame`` for frames)."""

    def __init__(self, scenario: ParkingScenario, solver: str | None = None, render: bool = False):
        from adaptive_mpc.sim.parking import ParkingWorld

        self.scenario = scenario
        self.world = ParkingWorld(scenario, render=render)
        p = scenario.parking
        # the reference is each leg's path, set when the leg starts
        self.mpfc = MPFC(self.world.vehicle, ReferencePath([Segment(1.0)], closed=False), self.world.speed,
                         theta_to_weights(scenario.controller.default_theta), self._config(solver))
        self.steps_per_record = p.simulation_frequency_hz // p.policy_frequency_hz
        self.seed = p.seed

    @property
    def duration_s(self) -> float:
        return self.scenario.parking.episode_s


def make_simulation(scenario, solver: str | None = None, render: bool = False) -> ClosedLoopSimulation:
    """The closed-loop experiment of a vehicle scenario (urban, highway or parking)."""
    if isinstance(scenario, HighwayScenario):
        return HighwaySimulation(scenario, solver, render)
    if isinstance(scenario, ParkingScenario):
        return ParkingSimulation(scenario, solver, render)
    if isinstance(scenario, UrbanScenario):
        return UrbanSimulation(scenario, solver)
    raise TypeError(f"scenario kind {getattr(scenario, 'kind', '?')!r} has no closed loop")


def result_of(theta: np.ndarray, out: RunOutcome, wall_time_s: float, steps_per_record: int = 1) -> EvaluationResult:
    traj = out.trajectory
    feasible = out.reason == Reason.OK
    obj = tuple(float(j) for j in objectives(traj)) if feasible else (np.nan,) * 3
    solve_ms = traj.mpc_signal("solve_time_s") * 1e3
    return EvaluationResult(
        theta=tuple(float(t) for t in theta),
        objectives=obj,
        feasible=feasible,
        reason=out.reason.value,
        steps=traj.n * steps_per_record,
        wall_time_s=wall_time_s,
        solve_time_ms_median=float(np.median(solve_ms)) if solve_ms.size else float("nan"),
        solve_time_ms_p99=float(np.percentile(solve_ms, 99)) if solve_ms.size else float("nan"),
        detail=out.detail,
    )
