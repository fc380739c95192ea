"""A scenario's closed-loop simulation: its world and MPFC, theta -> EvaluationResult (the black box
the optimizers see) over its episodes, with situation-resolved objectives."""

from __future__ import annotations

import time
import traceback
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from adaptive_mpc.control.mpfc import MPFC, MPFCConfig
from adaptive_mpc.control.weights import theta_to_weights, validate_theta
from adaptive_mpc.reference import ReferencePath, Segment
from adaptive_mpc.scenario import HighwayScenario, ParkingScenario, UrbanScenario
from adaptive_mpc.schedule.situation import SituationLabeller, WorldSituations, load_policy
from adaptive_mpc.sim.loop import RunOutcome, run_closed_loop
from adaptive_mpc.sim.objectives import EvaluationResult, Reason, lateral_margin, objective_signals, situation_objectives
from adaptive_mpc.sim.urban import UrbanWorld
from adaptive_mpc.sim.world import Hook, World
from adaptive_mpc.vehicle.params import BMW_320I, VehicleParams


class ClosedLoopSimulation:
    """A scenario's experiment: its world and one MPFC, built once and reused for every theta.

    ``run`` drives one episode through the one closed loop (``sim.loop``) with ``hooks`` called in
    order before every MPC step, after the situation labeller (``outcome.situations`` holds its
    label per MPC step); ``seed`` picks the episode of the highway-env worlds. ``evaluate`` drives
    every episode of ``episodes`` and combines them into one result.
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

    def _setup(self, situations: WorldSituations | None) -> None:
        self.situations = situations if situations is not None else load_policy()[0].for_world(self.scenario.kind)
        self._labeller = SituationLabeller(self.situations)

    @property
    def episodes(self) -> tuple[int, ...]:
        """The episode seeds of one evaluation (``scenario_episodes``)."""
        return scenario_episodes(self.scenario) or (self.seed,)

    def run(self, theta, hooks: Sequence[Hook] = ()) -> RunOutcome:
        """One closed-loop run with the weights of ``theta`` (validated first) in force from step 0,
        unless a hook changes them."""
        self.mpfc.set_weights(theta_to_weights(theta))
        out = run_closed_loop(self.world, self.mpfc, self.scenario.crash, self.seed, [self._labeller, *hooks])
        out.situations = list(self._labeller.labels[: out.trajectory.n_mpc])
        return out

    def result(self, theta, runs: list[tuple[int, RunOutcome]], wall_time_s: float) -> EvaluationResult:
        """``result_of`` these runs with this simulation's record stride, situations and crash limit."""
        return result_of(theta, runs, wall_time_s, self.steps_per_record, self.situations.names,
                         self.scenario.crash.e_lat_max_m)

    def evaluate(self, theta) -> EvaluationResult:
        """Objectives and crash flag of theta over all episodes; never raises for a valid theta."""
        theta = validate_theta(theta)
        t0 = time.perf_counter()
        runs = []
        seed = self.seed
        try:
            for episode in self.episodes:
                self.seed = episode
                runs.append((episode, self.run(theta)))
                if runs[-1][1].reason != Reason.OK:
                    break
        except Exception as exc:  # a broken run is a crashed evaluation, not a crashed calibration
            detail = "".join(traceback.format_exception_only(exc)).strip()
            if len(self.episodes) > 1:
                detail = f"episode {self.seed}: {detail}"
            return EvaluationResult(tuple(float(x) for x in theta), (np.nan,) * 3, False, Reason.EXCEPTION.value, 0,
                                    time.perf_counter() - t0, np.nan, np.nan, detail)
        finally:
            self.seed = seed
        r = self.result(theta, runs, time.perf_counter() - t0)
        if not r.feasible and len(self.episodes) > 1:  # name the episode that crashed
            r = replace(r, detail=f"episode {runs[-1][0]}: {r.detail}")
        return r


class UrbanSimulation(ClosedLoopSimulation):
    """The urban loop on the native plant."""

    def __init__(self, scenario: UrbanScenario, solver: str | None = None, vehicle: VehicleParams = BMW_320I,
                 situations: WorldSituations | None = None):
        self.scenario = scenario
        self._setup(situations)
        self.world = UrbanWorld(scenario, vehicle)
        self.mpfc = MPFC(vehicle, self.world.lane, self.world.speed,
                         theta_to_weights(scenario.controller.default_theta), self._config(solver))

    @property
    def duration_s(self) -> float:
        return self.world.speed.lap_time_s()


class HighwaySimulation(ClosedLoopSimulation):
    """highway-v0 with the scenario's seeded traffic; ``render`` keeps RGB frames possible
    (``world.on_frame``)."""

    def __init__(self, scenario: HighwayScenario, solver: str | None = None, render: bool = False,
                 situations: WorldSituations | None = None):
        from adaptive_mpc.sim.highway import HighwayWorld

        self.scenario = scenario
        self._setup(situations)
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

    def __init__(self, scenario: ParkingScenario, solver: str | None = None, render: bool = False,
                 situations: WorldSituations | None = None):
        from adaptive_mpc.sim.parking import ParkingWorld

        self.scenario = scenario
        self._setup(situations)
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


def scenario_episodes(scenario) -> tuple[int, ...]:
    """The episode seeds one evaluation drives: ``calibration.episodes``, else the world's seed;
    none for the urban loop, which has no randomness."""
    if isinstance(scenario, HighwayScenario):
        return tuple(scenario.calibration.episodes or (scenario.highway.seed,))
    if isinstance(scenario, ParkingScenario):
        return tuple(scenario.calibration.episodes or (scenario.parking.seed,))
    return ()


def scenario_vehicle(scenario) -> VehicleParams:
    """The vehicle a scenario's world drives (the MPFC's prediction model is made for it)."""
    if isinstance(scenario, HighwayScenario | ParkingScenario):
        from adaptive_mpc.sim.hwenv import HIGHWAY_ENV_CAR

        return HIGHWAY_ENV_CAR
    return BMW_320I


def make_simulation(scenario, solver: str | None = None, render: bool = False,
                    situations: WorldSituations | None = None) -> ClosedLoopSimulation:
    """The closed-loop experiment of a vehicle scenario (urban, highway or parking), labelling its
    steps by ``situations`` (default: the shipped policy's for its kind)."""
    if isinstance(scenario, HighwayScenario):
        return HighwaySimulation(scenario, solver, render, situations)
    if isinstance(scenario, ParkingScenario):
        return ParkingSimulation(scenario, solver, render, situations)
    if isinstance(scenario, UrbanScenario):
        return UrbanSimulation(scenario, solver, situations=situations)
    raise TypeError(f"scenario kind {getattr(scenario, 'kind', '?')!r} has no closed loop")


def result_of(theta: np.ndarray, runs: list[tuple[int, RunOutcome]], wall_time_s: float, steps_per_record: int = 1,
              situation_names: tuple[str, ...] = (), e_lat_max_m: float | None = None) -> EvaluationResult:
    """One evaluation from its episodes' runs ((seed, outcome), in order; the last may have crashed):
    J1..J3 over all their plant steps, and per situation over the steps labelled so; a finished
    evaluation's margin against ``e_lat_max_m`` (the crash rule's limit) over all of them."""
    last = runs[-1][1]
    feasible = last.reason == Reason.OK
    trajs = [out.trajectory for _, out in runs]
    signals = np.vstack([objective_signals(t) for t in trajs])
    obj = tuple(float(j) for j in np.sqrt(np.mean(np.square(signals), axis=0))) if feasible else (np.nan,) * 3
    labels = np.concatenate([np.asarray(out.situations, dtype=object)[out.trajectory["mpc_step"].astype(int)]
                             if out.situations else np.full(out.trajectory.n, "", dtype=object) for _, out in runs])
    solve_ms = np.concatenate([t.mpc_signal("solve_time_s") for t in trajs]) * 1e3
    return EvaluationResult(
        theta=tuple(float(t) for t in theta),
        objectives=obj,
        feasible=feasible,
        reason=last.reason.value,
        steps=sum(t.n for t in trajs) * steps_per_record,
        wall_time_s=wall_time_s,
        solve_time_ms_median=float(np.median(solve_ms)) if solve_ms.size else float("nan"),
        solve_time_ms_p99=float(np.percentile(solve_ms, 99)) if solve_ms.size else float("nan"),
        detail=last.detail,
        situations=situation_objectives(signals, labels, situation_names, feasible) if situation_names else {},
        margin=lateral_margin(signals, e_lat_max_m) if feasible and e_lat_max_m else float("nan"),
    )
