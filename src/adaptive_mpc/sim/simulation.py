"""A scenario's closed-loop simulation: its world and MPFC, theta -> EvaluationResult (the black box
the optimizers see) over its episodes, with situation-resolved objectives."""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from adaptive_mpc.control.mpfc import MPFC, SOLVERS, MPFCSettings
from adaptive_mpc.control.weights import theta_to_weights, validate_theta
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import DEFAULT_SCENARIO, load_scenario
from adaptive_mpc.sim.loop import RunOutcome, run_closed_loop
from adaptive_mpc.sim.objectives import (
    NO_OBJECTIVES,
    EvaluationResult,
    Reason,
    finite_or_none,
    lateral_margin,
    objective_signals,
    situation_objectives,
)
from adaptive_mpc.sim.perturbation import NOMINAL, Perturbation, load_perturbation
from adaptive_mpc.sim.registry import check_perturbation, has_world, scenario_episodes, scenario_seed, world_kind
from adaptive_mpc.sim.situations import SituationLabeller, WorldSituations, load_situations
from adaptive_mpc.sim.world import Hook, World


class ClosedLoopSimulation:
    """A scenario's experiment: its world (``sim.registry``) and one MPFC, built once and reused for
    every theta.

    ``run`` drives one episode through the one closed loop (``sim.loop``) with ``hooks`` called in
    order before every MPC step, after the situation labeller (``outcome.situations`` holds its
    label per MPC step); ``seed`` picks the episode of a world with randomness. ``evaluate`` drives
    every episode of ``episodes`` and combines them into one result. ``render`` keeps RGB frames
    possible (``world.on_frame``) where the world renders; ``situations`` label the steps (default:
    the shipped policy's for the scenario's kind).
    """

    def __init__(self, scenario, solver: str | None = None, render: bool = False,
                 situations: WorldSituations | None = None, perturbation: Perturbation | None = None):
        entry = world_kind(scenario.kind)
        self.scenario = scenario
        self.situations = situations if situations is not None else load_situations()[scenario.kind]
        self._labeller = SituationLabeller(self.situations)
        self.world: World = entry.world(scenario, render)
        self.perturbation = perturbation or NOMINAL
        check_perturbation(scenario, self.perturbation)  # refuses what the world cannot model
        self.world.perturbation = self.perturbation
        c = scenario.controller
        self.mpfc = MPFC(self.world.vehicle, self.world.initial_path, self.world.speed, theta_to_weights(c.default_theta),
                         MPFCSettings(c.sample_time_s, c.horizon_steps, solver or c.solver))
        self.seed = scenario_seed(scenario) or 0

    @property
    def default_theta(self) -> np.ndarray:
        return np.array(self.scenario.controller.default_theta)

    @property
    def duration_s(self) -> float:
        """Nominal simulated time of one run (for progress bars)."""
        return self.world.nominal_duration_s

    @property
    def steps_per_record(self) -> int:
        """Simulator steps behind one trajectory row."""
        return self.world.steps_per_record

    @property
    def episodic(self) -> bool:
        """Whether the world has randomness: episodes picked by ``seed``."""
        return scenario_seed(self.scenario) is not None

    @property
    def episodes(self) -> tuple[int, ...]:
        """The episode seeds of one evaluation (``scenario_episodes``)."""
        return scenario_episodes(self.scenario) or (self.seed,)

    def run(self, theta, hooks: Sequence[Hook] = ()) -> RunOutcome:
        """One closed-loop run (the episode ``self.seed``) with the weights of ``theta`` in force
        from step 0, unless a hook changes them.

        Args:
            theta: (5,) weight exponents in [-3, 4].
            hooks: callables of one ``StepContext``, called in order before every MPC step (after
                the situation labeller), e.g. a ``Scheduler``.

        Returns:
            The run: its trajectory, why it ended (``reason``, ``detail``), its duration [s] and
            the situation label of every MPC step.

        Raises:
            ThetaError: theta is not a point of [-3, 4]^5.
        """
        self.mpfc.set_weights(theta_to_weights(theta))
        out = run_closed_loop(self.world, self.mpfc, self.scenario.crash, self.seed, [self._labeller, *hooks],
                              self.perturbation.noise(self.seed))
        out.situations = list(self._labeller.labels[: out.trajectory.n_mpc])
        return out

    @property
    def title(self) -> str:
        """What a report calls a run: the scenario, the seed where it has episodes, the solver and
        the perturbation."""
        return (f"{self.scenario.id}" + (f" seed {self.seed}" if self.episodic else "") + f", {self.mpfc.config.solver}"
                + ("" if self.perturbation.nominal else f", perturbed: {self.perturbation.name}"))

    def run_timed(self, theta, hooks: Sequence[Hook] = ()) -> tuple[RunOutcome, EvaluationResult]:
        """``run`` and its ``result``, timed.

        Args:
            theta: (5,) weight exponents in [-3, 4].
            hooks: as for ``run``.

        Returns:
            The run and its evaluation result (objectives over this one episode, wall time [s]).
        """
        t0 = time.perf_counter()
        outcome = self.run(theta, hooks)
        return outcome, self.result(theta, [(self.seed, outcome)], time.perf_counter() - t0)

    def summary(self, result: EvaluationResult, outcome: RunOutcome) -> dict:
        """One run as a JSON-ready report (``adaptive-mpc simulate --json``).

        Args:
            result: the run's evaluation result (``run_timed``).
            outcome: the run.

        Returns:
            Scenario, theta, feasibility and reason, J1-J3 whole and per situation, steps, wall
            time, solve times, solver and compiled code, margin, perturbation; the seed and the
            simulated time where the world has episodes.
        """
        d = result.to_dict()
        summary = {
            "scenario": self.scenario.id, "theta": list(result.theta), "feasible": result.feasible,
            "reason": result.reason, "objectives": d["objectives"], "steps": result.steps,
            "wall_time_s": result.wall_time_s,
            "solve_time_ms": {"median": finite_or_none(result.solve_time_ms_median),
                              "p99": finite_or_none(result.solve_time_ms_p99)},
            "solver": self.mpfc.config.solver, "codegen": self.mpfc.codegen_status, "detail": result.detail,
            "margin": d["margin"], "situations": d["situations"], "perturbation": self.perturbation.name,
        }
        if self.episodic:
            summary["seed"] = self.seed
            summary["sim_time_s"] = outcome.duration_s
        return summary

    def result(self, theta, runs: list[tuple[int, RunOutcome]], wall_time_s: float) -> EvaluationResult:
        """``result_of`` these runs with this simulation's record stride, situations and crash limit."""
        return result_of(theta, runs, wall_time_s, self.steps_per_record, self.situations.names,
                         self.scenario.crash.e_lat_max_m)

    def evaluate(self, theta) -> EvaluationResult:
        """The objectives and crash flag of theta over all the scenario's episodes (the black box
        the optimizers see).

        Args:
            theta: (5,) weight exponents in [-3, 4].

        Returns:
            The evaluation: ``objectives`` (J1 RMS speed error [m/s], J2 RMS lateral error [m], J3
            RMS acceleration [m/s^2]; NaN where it crashed), ``feasible``, ``reason``, ``steps``,
            ``wall_time_s``, per-situation objectives. A run that raises is a crashed evaluation
            (``reason`` ``exception``), not an error.

        Raises:
            ThetaError: theta is not a point of [-3, 4]^5 (the only error it raises).
        """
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
            return EvaluationResult.failed(theta, Reason.EXCEPTION, detail, time.perf_counter() - t0)
        finally:
            self.seed = seed
        r = self.result(theta, runs, time.perf_counter() - t0)
        if not r.feasible and len(self.episodes) > 1:  # name the episode that crashed
            r = replace(r, detail=f"episode {runs[-1][0]}: {r.detail}")
        return r


def make_simulation(scenario, solver: str | None = None, render: bool = False,
                    situations: WorldSituations | None = None,
                    perturbation: Perturbation | None = None) -> ClosedLoopSimulation:
    """The closed-loop experiment of a driving scenario: its world (from the registry) and one
    MPFC, built once and reused for every theta.

    Args:
        scenario: a driving scenario (``load_scenario``'s first value; not a synthetic problem).
        solver: the MPFC's solver (``control.mpfc.SOLVERS``; default: the scenario's
            ``controller.solver``).
        render: keep RGB frames possible where the world renders (highway-env).
        situations: the rules that label the steps (default: the shipped policy's for the
            scenario's kind).
        perturbation: how the plant differs from the MPFC's model (``sim.perturbation``;
            default: the nominal car).

    Returns:
        The simulation (``ClosedLoopSimulation``): ``evaluate(theta)`` -> objectives and crash
        flag over the scenario's episodes, ``run(theta, hooks)`` -> one closed-loop run, its
        ``mpfc`` and ``world``.

    Raises:
        KindError: a test problem (no closed loop) or a perturbation the world cannot model.
        PolicyError: the shipped policy does not load (where ``situations`` is not given).
    """
    return ClosedLoopSimulation(scenario, solver, render, situations, perturbation)


@dataclass(frozen=True)
class SimulationSettings:
    """One closed-loop run as asked for (``adaptive-mpc simulate``): a scenario by name or path, theta
    (default: the scenario's ``controller.default_theta``), the MPC solver (default: the scenario's)
    and the episode seed of a world with randomness (default: the scenario's)."""

    scenario: str = DEFAULT_SCENARIO
    theta: Sequence[float] | None = None
    solver: str | None = None
    seed: int | None = None
    perturb: str | None = None  # ``--perturb``: standard names or .toml files, comma-separated

    def build(self) -> tuple[ClosedLoopSimulation, np.ndarray]:
        """The simulation and the validated theta; refuses, before any work, a test problem (no
        closed loop), an unknown solver and a seed for a world without randomness."""
        scenario, _ = load_scenario(self.scenario)
        if not has_world(scenario):
            raise ConfigError(f"scenario {scenario.id!r} is a synthetic test problem: it has no closed loop to "
                              "simulate")
        theta = validate_theta(self.theta if self.theta is not None else scenario.controller.default_theta)
        if self.solver is not None and self.solver not in SOLVERS:
            raise ConfigError(f"--solver {self.solver!r} is not one of {', '.join(SOLVERS)}")
        if self.seed is not None and scenario_seed(scenario) is None:
            raise ConfigError(f"--seed applies to the scenarios with episodes; the {scenario.kind} loop has no "
                              "randomness")
        sim = make_simulation(scenario, solver=self.solver, perturbation=load_perturbation(self.perturb))
        if self.seed is not None:
            refuse_unstartable(sim, self.seed)
            sim.seed = self.seed
        return sim, theta


def result_of(theta: np.ndarray, runs: list[tuple[int, RunOutcome]], wall_time_s: float, steps_per_record: int = 1,
              situation_names: tuple[str, ...] = (), e_lat_max_m: float | None = None) -> EvaluationResult:
    """One evaluation from its episodes' runs ((seed, outcome), in order; the last may have crashed):
    J1..J3 over all their plant steps, and per situation over the steps labelled so; a finished
    evaluation's margin against ``e_lat_max_m`` (the crash rule's limit) over all of them."""
    last = runs[-1][1]
    feasible = last.reason == Reason.OK
    trajs = [out.trajectory for _, out in runs]
    signals = np.vstack([objective_signals(t) for t in trajs])
    obj = tuple(float(j) for j in np.sqrt(np.mean(np.square(signals), axis=0))) if feasible else NO_OBJECTIVES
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
        situations=situation_objectives(signals, labels, situation_names, feasible, [t.n for t in trajs])
        if situation_names else {},
        margin=lateral_margin(signals, e_lat_max_m) if feasible and e_lat_max_m else float("nan"),
    )


def start_failure(sim: ClosedLoopSimulation, seed: int) -> str | None:
    """Why episode ``seed`` of ``sim``'s world cannot start (a parking lot can leave no
    collision-free plan, whatever the weights), or None when it can."""
    from adaptive_mpc.errors import AdaptiveMPCError

    try:
        sim.world.reset(seed, sim.mpfc)
    except AdaptiveMPCError as exc:
        return str(exc)
    return None


def refuse_unstartable(sim: ClosedLoopSimulation, seed: int, flag: str = "--seed") -> None:
    """Refuse an episode seed on which ``sim``'s world cannot start.

    Args:
        sim: the simulation whose world is tried.
        seed: the episode seed asked for.
        flag: the option the seed came from, for the message.

    Raises:
        ConfigError: the episode cannot start; the message names ``flag``, the seed, why, and the
            next seeds that can.
    """
    why = start_failure(sim, seed)
    if why is not None:
        others = ", ".join(map(str, startable_seeds(sim, 3, seed + 1)))
        raise ConfigError(f"{flag} {seed}: scenario {sim.scenario.id!r} cannot start on this episode ({why}); "
                          f"episodes that can: {others}")


def seeds_that_start(why_not: Callable[[int], str | None], count: int, first: int = 0) -> list[int]:
    """The first ``count`` seeds from ``first`` on for which ``why_not(seed)`` is None (no reason
    the episode cannot start); fewer where the next ``10 * count + 100`` seeds hold fewer."""
    seeds, seed = [], first
    while len(seeds) < count and seed < first + 10 * count + 100:
        if why_not(seed) is None:
            seeds.append(seed)
        seed += 1
    return seeds


def startable_seeds(sim: ClosedLoopSimulation, count: int, first: int = 0) -> tuple[int, ...]:
    """The first ``count`` episode seeds from ``first`` on which ``sim``'s world can start."""
    seeds = seeds_that_start(lambda seed: start_failure(sim, seed), count, first)
    if len(seeds) < count:
        raise ConfigError(f"scenario {sim.scenario.id!r}: fewer than {count} of the episodes "
                          f"{first}..{first + 10 * count + 99} can start")
    return tuple(seeds)
