"""Driving a mission: its legs back to back, each scheduled by situation or held at one row or theta.

At each leg boundary the scheduler switches to the table of the leg's scenario kind
(``Scheduler.use``); inside a leg it switches by situation. A leg can instead hold one row of its
table, or one theta, fixed for the whole leg: the comparison the mission score
(``mission.score``) is made for. Here the runner (``MissionRunner``), its results (``LegResult``,
``MissionResult``, ``Switch``) and a run as a command asks for it (``MissionSettings``, which
``prepare`` checks into a ``PreparedMission``).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from adaptive_mpc.control.weights import validate_theta
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.schedule.decision import Decision
from adaptive_mpc.schedule.mission.score import mission_score, situation_scores
from adaptive_mpc.schedule.mission.spec import (
    DEFAULT_MISSION,
    Leg,
    Mission,
    MissionError,
    load_mission,
    parse_fixed,
    scenario_mission,
)
from adaptive_mpc.schedule.policy import SituationPolicy
from adaptive_mpc.schedule.scheduler import DWELL_S, RAMP_S, Scheduler
from adaptive_mpc.schedule.selection import NEAR_TIE
from adaptive_mpc.schedule.table import ParetoTable
from adaptive_mpc.sim.loop import RunOutcome
from adaptive_mpc.sim.objectives import EvaluationResult, Reason, finite_or_none
from adaptive_mpc.sim.perturbation import NOMINAL, Perturbation, PerturbationError, load_perturbation
from adaptive_mpc.sim.simulation import seeds_that_start
from adaptive_mpc.sim.world import Hook


# -- results ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Switch:
    """One change of situation by the scheduler (``from_situation`` None: the leg's start)."""

    t_s: float  # on the mission's time line
    leg: str
    k: int  # the leg's MPC step
    from_situation: str | None
    to_situation: str
    from_row: int
    to_row: int
    why: str


@dataclass
class LegResult:
    leg: Leg
    t0_s: float  # where the leg starts on the mission's time line
    outcome: RunOutcome
    result: EvaluationResult  # the leg's objectives, whole and per situation
    wall_time_s: float
    mode: str  # "scheduled", "row R" or "theta"
    fixed_row: int | None = None  # the table row held for the whole leg, if one is
    decisions: list[Decision] = field(default_factory=list)  # per MPC step, when scheduled
    switches: list[Switch] = field(default_factory=list)  # the start included
    situation_scores: dict[str, float] = field(default_factory=dict)  # achievement per situation that occurred
    score: float = math.nan  # sum of time share (in the leg) x achievement

    @property
    def crashed(self) -> bool:
        return self.outcome.reason != Reason.OK

    def to_dict(self) -> dict:
        """The leg as plain JSON data: objectives, score and switches, whole and per situation."""
        into: dict[str, int] = {}
        for sw in self.switches:
            if sw.from_situation is not None:
                into[sw.to_situation] = into.get(sw.to_situation, 0) + 1
        res = self.result.to_dict()
        situations = {name: {**sit, "score": self.situation_scores.get(name), "switches_into": into.get(name, 0)}
                      for name, sit in res["situations"].items()}
        return {
            "name": self.leg.name, "scenario": self.leg.scenario.id, "kind": self.leg.kind, "seed": self.leg.seed,
            "mode": self.mode, "t0_s": self.t0_s, "duration_s": self.outcome.duration_s,
            "wall_time_s": self.wall_time_s, "reason": self.outcome.reason.value, "detail": self.outcome.detail,
            "objectives": res["objectives"], "score": finite_or_none(self.score), "switches": sum(into.values()),
            "situations": situations, "rows": sorted({sw.to_row for sw in self.switches}),
            "supervisor": {"interventions": sum(d.intervention for d in self.decisions),
                           "reasons": [d.supervisor for d in self.decisions if d.intervention]},
        }


@dataclass
class MissionResult:
    mission: Mission
    legs: list[LegResult]
    wall_time_s: float

    @property
    def duration_s(self) -> float:
        return sum(g.outcome.duration_s for g in self.legs)

    @property
    def score(self) -> float:
        """The mission score: legs weighted by their share of the mission's time (inf on a crash)."""
        return mission_score([g.score for g in self.legs], [g.outcome.duration_s for g in self.legs])

    @property
    def crashes(self) -> int:
        return sum(g.crashed for g in self.legs)

    @property
    def switches(self) -> int:
        """Changes of situation inside the legs (the legs' starts not counted)."""
        return sum(1 for g in self.legs for s in g.switches if s.from_situation is not None)

    def to_dict(self) -> dict:
        """The mission as plain JSON data: its score, crashes, switches and times, and every leg's."""
        legs = [g.to_dict() for g in self.legs]
        return {"mission": self.mission.name, "score": finite_or_none(self.score), "crashes": self.crashes,
                "switches": self.switches, "duration_s": self.duration_s, "wall_time_s": self.wall_time_s,
                "supervisor": {"interventions": sum(g["supervisor"]["interventions"] for g in legs)}, "legs": legs}


# -- running ------------------------------------------------------------------------------------------
class MissionRunner:
    """Drives a mission's legs back to back; builds each leg's simulation (world and MPFC) once and
    reuses it for every run, so that a comparison of many fixed rows pays the builds once."""

    def __init__(self, mission: Mission, tables: Mapping[str, ParetoTable], policy: SituationPolicy,
                 perturbation: Perturbation | None = None):
        from adaptive_mpc.sim.simulation import make_simulation

        self.mission, self.tables, self.policy = mission, dict(tables), policy
        self.perturbation = perturbation or NOMINAL
        missing = sorted({g.kind for g in mission.legs} - set(self.tables))
        if missing:
            raise MissionError(f"mission {mission.name!r} has {', '.join(missing)} legs but no table for that kind "
                               f"(tables: {', '.join(self.tables) or 'none'})")
        self._sims: dict[str, object] = {}
        for leg in mission.legs:
            key = leg.scenario_hash
            if key not in self._sims:
                try:
                    self._sims[key] = make_simulation(leg.scenario, situations=policy.for_world(leg.kind),
                                                      perturbation=self.perturbation)
                except PerturbationError as exc:
                    raise MissionError(f"leg {leg.name!r}: {exc}") from None

    def simulation(self, leg: Leg):
        return self._sims[leg.scenario_hash]

    def cannot_start(self, seed: int) -> str | None:
        """Why the mission cannot start on episode ``seed`` (naming the leg), or None when every
        leg with episodes can."""
        from adaptive_mpc.sim.simulation import start_failure

        for leg in self.mission.with_seed(seed).legs:
            if leg.seed is not None:
                why = start_failure(self.simulation(leg), leg.seed)
                if why is not None:
                    return f"leg {leg.name!r}: {why}"
        return None

    def startable_seeds(self, count: int, first: int = 0) -> list[int]:
        """The first ``count`` episode seeds from ``first`` on which every leg can start
        (``cannot_start``); fewer where the next ``10 * count + 100`` hold fewer."""
        return seeds_that_start(self.cannot_start, count, first)

    def fixed_theta(self, leg_name: str, row: int) -> np.ndarray:
        """The theta of row ``row`` of leg ``leg_name``'s table."""
        leg = self.mission.leg(leg_name)
        rows = self.tables[leg.kind].rows
        if not 0 <= row < len(rows):
            raise MissionError(f"leg {leg_name!r}: row {row} is not in its table (rows 0..{len(rows) - 1})")
        return np.array(rows[row].theta)

    def check(self, scheduler: Scheduler | None, fixed: Mapping[str, np.ndarray | int]) -> None:
        """Refuse, before any leg is driven, what ``run`` could not do: a fixed row or theta for a
        leg the mission does not have, a row its table does not have, a scheduled leg whose table
        does not fit it (``Scheduler.check_scenario``), or no scheduler for a leg without a fixed one."""
        for name, value in fixed.items():
            self.mission.leg(name)  # raises, naming the legs
            if isinstance(value, int | np.integer):
                self.fixed_theta(name, int(value))
        if scheduler is None and len(fixed) < len(self.mission.legs):
            raise MissionError("without a scheduler every leg needs a fixed row or theta")
        for leg in self.mission.legs:
            if leg.name not in fixed:
                scheduler.check_scenario(leg.scenario, leg.scenario_hash, leg.allow_stale, leg.path)

    def run(self, scheduler: Scheduler | None = None, fixed: Mapping[str, np.ndarray | int] | None = None,
            hooks: Callable[[Leg, object], Sequence[Hook]] | None = None,
            on_leg: Callable[[int, Leg], None] | None = None, seed: int | None = None,
            on_leg_done: Callable[[int, LegResult], None] | None = None) -> MissionResult:
        """Drive every leg: scheduled by ``scheduler``, or with ``fixed[leg]`` (a table row index, or a
        theta) held for the whole leg; ``seed`` puts every highway-env leg on that episode.
        ``hooks(leg, simulation)`` gives extra hooks per leg (a recorder, a progress bar), called
        after the scheduler's; ``on_leg(i, leg)`` before leg ``i``, ``on_leg_done(i, result)`` after it."""
        mission = self.mission if seed is None else self.mission.with_seed(seed)
        fixed = dict(fixed or {})
        self.check(scheduler, fixed)
        t_start, t0, legs = time.perf_counter(), 0.0, []
        for i, leg in enumerate(mission.legs):
            if on_leg is not None:
                on_leg(i, leg)
            legs.append(self.run_leg(leg, scheduler, fixed.get(leg.name), hooks, t0))
            t0 += legs[-1].outcome.duration_s
            if on_leg_done is not None:
                on_leg_done(i, legs[-1])
        return MissionResult(mission, legs, time.perf_counter() - t_start)

    def run_leg(self, leg: Leg, scheduler: Scheduler | None = None, fixed: np.ndarray | int | None = None,
                hooks: Callable[[Leg, object], Sequence[Hook]] | None = None, t0: float = 0.0) -> LegResult:
        """One leg, scheduled (``fixed`` None) or with a fixed table row or theta, starting at ``t0``
        on the mission's time line."""
        if fixed is None and scheduler is None:
            raise MissionError(f"leg {leg.name!r} needs a scheduler or a fixed row or theta")

        sim = self.simulation(leg)
        table = self.tables[leg.kind]
        if leg.seed is not None:
            sim.seed = leg.seed
        decisions: list[Decision] = []
        leg_hooks: list[Hook] = []
        if fixed is None:
            mode = "scheduled"
            scheduler.use(leg.kind)
            leg_hooks.append(lambda ctx: decisions.append(scheduler.update(ctx)))
            theta = sim.default_theta
        elif isinstance(fixed, int | np.integer):
            mode, theta = f"row {int(fixed)}", self.fixed_theta(leg.name, int(fixed))
        else:
            mode, theta = "theta", validate_theta(fixed)
        leg_hooks.extend(hooks(leg, sim) if hooks is not None else ())
        w0 = time.perf_counter()
        outcome = sim.run(theta, hooks=leg_hooks)
        wall = time.perf_counter() - w0
        result = sim.result(theta, [(sim.seed, outcome)], wall)
        scores, score = situation_scores(result, table, self.policy.for_world(leg.kind))
        row = int(fixed) if isinstance(fixed, int | np.integer) else None
        lr = LegResult(leg, t0, outcome, result, wall, mode, row, decisions, [], scores, score)
        lr.switches = _switches(lr)
        return lr


def _switches(lr: LegResult) -> list[Switch]:
    t_mpc = lr.outcome.trajectory.mpc_signal("t_s")
    out, prev = [], None
    for k, d in enumerate(lr.decisions[: len(t_mpc)]):
        if d.switched:
            out.append(Switch(lr.t0_s + float(t_mpc[k]), lr.leg.name, k, None if prev is None else prev.situation,
                              d.situation, -1 if prev is None else prev.row, d.row, d.why))
        prev = d if d.row >= 0 else prev
    return out


# -- a run as asked for -----------------------------------------------------------------------------
@dataclass(frozen=True)
class MissionSettings:
    """A mission run as asked for (``adaptive-mpc run``): the mission, the tables and policy to
    schedule from (default: the shipped ones), the scheduler's ramp (default ``RAMP_S``; or
    ``instant``), dwell and tie tolerance, legs held at a row or theta, the episode seed of every
    leg with randomness, whether tables of another scenario of a leg's kind may be used, and
    whether a table's refined schedule is used (``refined``; else every situation selects live)."""

    mission: str = DEFAULT_MISSION
    tables: str | None = None
    policy: str | None = None
    ramp_s: float | None = None
    instant: bool = False
    dwell_s: float = DWELL_S
    tolerance: float = NEAR_TIE
    fixed_rows: tuple[str, ...] = ()
    fixed_thetas: tuple[str, ...] = ()
    seed: int | None = None
    allow_stale: bool = False
    refined: bool = True
    perturb: str | None = None  # ``--perturb``: standard names or .toml files, comma-separated
    supervise: bool = True  # the runtime supervisor (``schedule.supervisor``) watches every step
    #: ``--scenario``: a mission of this one scenario instead of ``mission``
    scenario: str | None = None

    def __post_init__(self):
        if self.instant and self.ramp_s is not None:
            raise ConfigError("give either --ramp-s or --instant, not both")

    @property
    def ramp(self) -> float:
        return RAMP_S if self.ramp_s is None else self.ramp_s

    def describe(self) -> dict:
        """How the weights were switched, for a report."""
        return {"mode": "instant" if self.instant else "ramped", "ramp_s": None if self.instant else self.ramp,
                "dwell_s": self.dwell_s, "tolerance": self.tolerance,
                "selection": "refined" if self.refined else "live", "supervised": self.supervise,
                "perturbation": load_perturbation(self.perturb).name}

    def title(self, name: str) -> str:
        mode = "instant" if self.instant else f"ramp {self.ramp:g} s"
        return f"mission {name}" + (f", seed {self.seed}" if self.seed is not None else "") + \
            f", {mode}, dwell {self.dwell_s:g} s" + (f", perturbed: {self.perturb}" if self.perturb else "")

    def load(self) -> tuple[Mission, dict]:
        """The mission (with ``allow_stale`` on every leg when asked) and its fixed rows and thetas,
        checked against its legs; nothing is built yet."""
        mission = (scenario_mission(self.scenario, self.seed) if self.scenario is not None
                   else load_mission(self.mission))
        fixed = parse_fixed(self.fixed_rows, self.fixed_thetas, [g.name for g in mission.legs])
        if self.allow_stale:
            mission = replace(mission, legs=tuple(replace(g, allow_stale=True) for g in mission.legs))
        return mission, fixed

    def prepare(self, loaded: tuple[Mission, dict] | None = None) -> PreparedMission:
        """Load (unless given ``load``'s result) and check everything before any leg is driven: the
        tables against the policy, every leg's simulation built, every scheduled leg's scenario
        against its table."""
        mission, fixed = loaded if loaded is not None else self.load()
        scheduler = Scheduler.from_files(self.tables, self.policy, ramp_s=self.ramp, dwell_s=self.dwell_s,
                                         instant=self.instant, tolerance=self.tolerance, refined=self.refined,
                                         supervise=self.supervise)
        runner = MissionRunner(mission, scheduler.tables, scheduler.policy, load_perturbation(self.perturb))
        runner.check(scheduler, fixed)
        why = runner.cannot_start(self.seed) if self.seed is not None else None
        if why is not None:  # refused now, with the seeds that can start
            others = ", ".join(map(str, runner.startable_seeds(3, self.seed + 1)))
            raise ConfigError(f"--seed {self.seed}: {why}; seeds on which every leg can start: {others}")
        return PreparedMission(self, mission, scheduler, runner, fixed)


@dataclass
class PreparedMission:
    """A checked mission, ready to drive."""

    settings: MissionSettings
    mission: Mission
    scheduler: Scheduler
    runner: MissionRunner
    fixed: dict

    def run(self, hooks: Callable[[Leg, object], Sequence[Hook]] | None = None,
            on_leg: Callable[[int, Leg], None] | None = None,
            on_leg_done: Callable[[int, LegResult], None] | None = None) -> MissionResult:
        """Drive the mission as asked: scheduled, or held where ``--fixed-row``/``--fixed-theta`` say.

        Args:
            hooks: ``hooks(leg, simulation)`` -> the leg's extra closed-loop hooks (progress, recorders).
            on_leg: ``on_leg(i, leg)`` before leg ``i`` is driven.
            on_leg_done: ``on_leg_done(i, result)`` after it.

        Returns:
            The mission's result: every leg's objectives, score and switches.
        """
        return self.runner.run(self.scheduler, self.fixed, hooks=hooks, on_leg=on_leg, seed=self.settings.seed,
                               on_leg_done=on_leg_done)

    def run_baseline(self, hooks: Callable[[Leg, object], Sequence[Hook]] | None = None,
                     on_leg: Callable[[int, Leg], None] | None = None,
                     on_leg_done: Callable[[int, LegResult], None] | None = None) -> MissionResult:
        """The score's baseline: every leg with its scenario's default theta held, on the same legs,
        seeds and car as ``run``.

        Args:
            hooks: as for ``run``.
            on_leg: as for ``run``.
            on_leg_done: as for ``run``.

        Returns:
            The mission's result with the default thetas held.
        """
        held = {g.name: np.asarray(g.scenario.controller.default_theta, dtype=float) for g in self.mission.legs}
        with warnings.catch_warnings():  # the scheduler's warnings were given for the scheduled run
            warnings.simplefilter("ignore")
            return self.runner.run(None, held, hooks=hooks, on_leg=on_leg, seed=self.settings.seed,
                                   on_leg_done=on_leg_done)

    def selection(self) -> dict[str, str]:
        """How each scheduled leg's rows were chosen: ``"refined"`` (the table's refined schedule
        for the policy's preferences), ``"live"`` (selected live: asked, or no schedule for these
        preferences) or ``"held"`` (``--fixed-row``/``--fixed-theta``), by leg name."""
        by_kind = self.scheduler.selection
        return {g.name: "held" if g.name in self.fixed else by_kind[g.kind] for g in self.mission.legs}

    def summary(self, result: MissionResult, baseline: MissionResult | None = None,
                warnings_seen: Sequence[str] = ()) -> dict:
        """The run as one JSON-ready report: the result, how the weights were switched and chosen
        (``selection`` as in force: refined, live, held, or mixed, and per leg), the warnings, and
        beside it the baseline's score and the gain over it.

        Args:
            result: what ``run`` returned.
            baseline: what ``run_baseline`` returned, or None where it was not driven.
            warnings_seen: the warnings given while preparing and driving.

        Returns:
            The report (``adaptive-mpc run --json`` prints it).
        """
        per_leg = self.selection()
        modes = set(per_leg.values())
        summary = result.to_dict() | self.settings.describe() | {
            "selection": modes.pop() if len(modes) == 1 else "mixed", "selection_by_leg": per_leg,
            "warnings": list(warnings_seen),
            "score_scale": "0 = the fronts' ideal in every situation, 1 = their nadir; lower is better"}
        if baseline is not None:
            b = baseline.to_dict()
            summary["baseline"] = {"theta": "default", "score": b["score"],
                                   "legs": [{"name": g["name"], "score": g["score"], "reason": g["reason"]}
                                            for g in b["legs"]]}
            summary["gain_over_baseline"] = gain_over(summary["score"], b["score"])
        return summary


def gain_over(score: float | None, baseline: float | None) -> float | None:
    """1 - score / baseline (the share of the baseline's score that scheduling saves); None where
    either is missing (a crash) or the baseline is 0."""
    return None if baseline is None or score is None or not baseline else 1.0 - score / baseline
