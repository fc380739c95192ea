"""Missions: legs of different scenarios run back to back by one scheduler on one time line.

A mission file (``scenarios/missions/<name>.toml``)::

    name = "tour"
    [[legs]]
    scenario = "urban"        # a scenario name, or a .toml path relative to the mission file
    [[legs]]
    scenario = "highway"
    seed = 3                  # highway-env legs: the episode (default: the scenario's seed)

At each leg boundary the scheduler switches to the table of the leg's scenario kind
(``Scheduler.use``); inside a leg it switches by situation. A leg can instead hold one row of its
table, or one theta, fixed for the whole leg: the comparison the mission score is made for.

**Mission score** (lower is better): the sum over every leg's situations of the situation's share of
the mission's time times the situation score (``preference.situation_score``: the achievement
under the situation's preference on the scale of the situation's front, 0 at its ideal and 1 at
its nadir) of the objectives measured over that situation's steps, normalized by the ideal and nadir
of the situation's front in the leg's table (within the preference's reservation levels), as the
selection normalizes them. So a score of 0 is every situation's ideal and 1 its nadir (above 1:
worse than the worst row of the front). A crashed leg makes it infinite.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import Field

from adaptive_mpc.control.weights import parse_theta, validate_theta
from adaptive_mpc.errors import ConfigError, InputError
from adaptive_mpc.inputs import StrictModel, load_toml
from adaptive_mpc.scenario import MAX_SEED, ScenarioError, find_toml, load_scenario, scenario_dirs
from adaptive_mpc.schedule.policy import SituationPolicy
from adaptive_mpc.schedule.preference import normalize_by_front, situation_score
from adaptive_mpc.schedule.scheduler import DWELL_S, NEAR_TIE, RAMP_S, Decision, Scheduler, candidate_front
from adaptive_mpc.schedule.table import ParetoTable
from adaptive_mpc.sim.loop import RunOutcome
from adaptive_mpc.sim.objectives import N_OBJECTIVES, EvaluationResult, Reason, finite_or_none
from adaptive_mpc.sim.perturbation import NOMINAL, Perturbation, PerturbationError, load_perturbation
from adaptive_mpc.sim.registry import has_world, scenario_seed
from adaptive_mpc.sim.world import Hook

MISSION_DIR = "missions"
DEFAULT_MISSION = "tour"
LegName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")]


class MissionError(InputError):
    """A mission file, or a request on a mission, that cannot be used; the message names the field."""


class LegSpec(StrictModel):
    scenario: str = Field(min_length=1, max_length=300)
    #: how the leg is called in reports and on the command line (default: the scenario's id)
    name: LegName | None = None
    #: highway-env legs: the episode seed (default: the scenario's own)
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    #: schedule this leg from the table of its kind although the table was made for another scenario
    #: (another track of the same kind) or another version of its file
    allow_stale: bool = False


class MissionSpec(StrictModel):
    name: LegName
    description: str = Field("", max_length=500)
    legs: list[LegSpec] = Field(min_length=1, max_length=20)


@dataclass(frozen=True)
class Leg:
    """A leg with its scenario loaded."""

    name: str
    scenario: object  # UrbanScenario | HighwayScenario | ParkingScenario
    scenario_hash: str
    seed: int | None  # None for the urban loop, which has no randomness
    allow_stale: bool
    path: str | None = None  # the scenario file (for messages)

    @property
    def kind(self) -> str:
        return self.scenario.kind


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    legs: tuple[Leg, ...]
    path: Path | None = None

    def leg(self, name: str) -> Leg:
        for leg in self.legs:
            if leg.name == name:
                return leg
        raise MissionError(f"mission {self.name!r} has no leg {name!r}; its legs: "
                           f"{', '.join(leg.name for leg in self.legs)}")

    def with_seed(self, seed: int) -> Mission:
        """The same mission with every highway-env leg on episode ``seed``."""
        legs = tuple(replace(g, seed=None if g.seed is None else seed) for g in self.legs)
        return Mission(self.name, self.description, legs, self.path)


def mission_names() -> list[str]:
    """The missions known by name (``missions/`` of the scenario directories)."""
    dirs = [d / MISSION_DIR for d in scenario_dirs() if (d / MISSION_DIR).is_dir()]
    return sorted({f.stem for d in dirs for f in d.glob("*.toml")})


def mission_path(name_or_path: str | Path) -> Path:
    """A mission file: a path to a .toml file, or a name looked up in ``missions/`` of the scenario
    directories."""
    path, known, as_path = find_toml(name_or_path, MISSION_DIR)
    if path is not None:
        return path
    if as_path:
        raise MissionError(f"{Path(name_or_path)}: no such mission file")
    raise MissionError(f"no mission {str(name_or_path)!r}; known missions: {', '.join(known) or '(none)'}")


def load_mission(name_or_path: str | Path = DEFAULT_MISSION) -> Mission:
    """The validated mission with every leg's scenario loaded; refusals name the file and the field."""
    path = mission_path(name_or_path)
    spec, _ = load_toml(path, MissionSpec, "mission", MissionError)
    legs, names = [], set()
    for i, ls in enumerate(spec.legs):
        target = ls.scenario
        if target.endswith(".toml") and not Path(target).is_absolute():
            target = str(path.parent / target)
        try:
            scenario, digest = load_scenario(target)
        except ScenarioError as exc:
            raise MissionError(f"{path}: legs.{i}.scenario: {exc}") from None
        if not has_world(scenario):
            raise MissionError(f"{path}: legs.{i}.scenario: {scenario.id!r} is a {scenario.kind} test problem, "
                               "not a driving scenario")
        own_seed = scenario_seed(scenario)
        if ls.seed is not None and own_seed is None:
            raise MissionError(f"{path}: legs.{i}.seed: the {scenario.kind} loop has no randomness (seeds are for "
                               "the legs whose world has episodes)")
        name = ls.name or scenario.id
        if name in names:
            raise MissionError(f"{path}: legs.{i}.name: {name!r} names two legs; give each leg its own name")
        names.add(name)
        seed = None if own_seed is None else (ls.seed if ls.seed is not None else own_seed)
        legs.append(Leg(name, scenario, digest, seed, ls.allow_stale, _scenario_file(target)))
    return Mission(spec.name, spec.description, tuple(legs), path)


def _scenario_file(name_or_path: str) -> str:
    """How to name a leg's scenario on a command line: its name, or its file's path."""
    return name_or_path if not name_or_path.endswith(".toml") else str(Path(name_or_path))


def scenario_mission(name_or_path: str, seed: int | None = None) -> Mission:
    """A mission of one leg: the scenario ``name_or_path`` (``adaptive-mpc run --scenario``)."""
    try:
        scenario, digest = load_scenario(name_or_path)
    except ScenarioError as exc:
        raise MissionError(f"--scenario: {exc}") from None
    if not has_world(scenario):
        raise MissionError(f"--scenario: {scenario.id!r} is a {scenario.kind} test problem, not a driving scenario")
    own_seed = scenario_seed(scenario)
    leg_seed = None if own_seed is None else (seed if seed is not None else own_seed)
    leg = Leg(scenario.id, scenario, digest, leg_seed, False, _scenario_file(str(name_or_path)))
    return Mission(scenario.id, scenario.description, (leg,), None)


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


def mission_score(leg_scores: Sequence[float], durations_s: Sequence[float]) -> float:
    """Sum over legs of (leg time / mission time) x leg score; inf if a leg crashed (inf/NaN score)."""
    scores, d = np.asarray(leg_scores, dtype=float), np.asarray(durations_s, dtype=float)
    if not np.all(np.isfinite(scores)) or d.sum() <= 0:
        return math.inf
    return float(np.dot(scores, d) / d.sum())


#: the scale of leg and mission scores; the caches of scored runs (``validate``, ``refine``) key on it
SCORE_SCALE = "situation score: front ideal 0, nadir 1"


def situation_scores(result: EvaluationResult, table: ParetoTable, situations) -> tuple[dict[str, float], float]:
    """Per situation that occurred in ``result``: the situation score of its measured objectives
    (``preference.situation_score``: under the situation's preference, normalized by the situation's
    front in ``table``); and the leg score (the time-share-weighted sum; inf for a crashed run or a
    situation the table has no front for)."""
    if not result.feasible:
        return {}, math.inf
    return score_situations(table, situations, {name: (sit.time_share, sit.objectives)
                                                for name, sit in result.situations.items()})


def score_situations(table: ParetoTable, world, measured: Mapping[str, tuple[float, Sequence[float]]]
                     ) -> tuple[dict[str, float], float]:
    """Per situation of ``measured`` ({name: (time share, objectives J1..J3)}, as any loop can
    measure them) its situation score and the leg score, the time-share-weighted sum (inf where a
    situation that took time has no preference or front in ``table``, or non-finite objectives)."""
    out, total = {}, 0.0
    for name, (share, objectives) in measured.items():
        if share <= 0:
            continue
        pref = world.preferences.get(name)
        front = candidate_front(table, name, pref)[1] if pref is not None else np.empty((0, N_OBJECTIVES))
        if not len(front) or objectives is None or not all(np.isfinite(objectives)):
            return out, math.inf
        y = normalize_by_front(np.array([objectives], dtype=float), front)
        out[name] = float(situation_score(y, pref.importance, pref.aspiration)[0])
        total += share * out[name]
    return out, total


def leg_score(table: ParetoTable, world, measured: Mapping[str, tuple[float, Sequence[float]]]) -> float:
    """The leg score of objectives measured per situation ({name: (time share, (J1, J2, J3))}) by
    ``table``'s fronts and ``world``'s preferences (``WorldPolicy``), as ``adaptive-mpc run`` scores
    a leg: 0 = every situation's ideal, 1 = its nadir; inf where one cannot be scored."""
    return score_situations(table, world, measured)[1]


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
            on_leg: Callable[[int, Leg], None] | None = None, seed: int | None = None) -> MissionResult:
        """Drive every leg: scheduled by ``scheduler``, or with ``fixed[leg]`` (a table row index, or a
        theta) held for the whole leg; ``seed`` puts every highway-env leg on that episode.
        ``hooks(leg, simulation)`` gives extra hooks per leg (a recorder, a progress bar), called
        after the scheduler's."""
        mission = self.mission if seed is None else self.mission.with_seed(seed)
        fixed = dict(fixed or {})
        self.check(scheduler, fixed)
        t_start, t0, legs = time.perf_counter(), 0.0, []
        for i, leg in enumerate(mission.legs):
            if on_leg is not None:
                on_leg(i, leg)
            legs.append(self.run_leg(leg, scheduler, fixed.get(leg.name), hooks, t0))
            t0 += legs[-1].outcome.duration_s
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
def parse_fixed(rows: Sequence[str], thetas: Sequence[str], leg_names: Sequence[str]) -> dict:
    """'LEG=ROW' and '[LEG=]t1,...,t5' (``--fixed-row``, ``--fixed-theta``) -> {leg: row index or
    theta}; a theta without a leg holds for every leg."""
    fixed: dict = {}
    for text in rows:
        leg, sep, row = text.partition("=")
        if not sep or not row.strip().lstrip("-").isdigit():
            raise ConfigError(f"--fixed-row must be LEG=ROW (a leg of the mission and a row index), got {text!r}")
        fixed[leg.strip()] = int(row)
    for text in thetas:
        leg, sep, values = text.rpartition("=")
        for name in [leg.strip()] if sep else leg_names:
            if name in fixed:
                raise ConfigError(f"leg {name!r} is given both a fixed row and a fixed theta")
            fixed[name] = parse_theta(values, "--fixed-theta")
    for name in fixed:
        if name not in leg_names:
            raise ConfigError(f"--fixed-row/--fixed-theta: the mission has no leg {name!r}; its legs: "
                              f"{', '.join(leg_names)}")
    return fixed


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
            on_leg: Callable[[int, Leg], None] | None = None) -> MissionResult:
        return self.runner.run(self.scheduler, self.fixed, hooks=hooks, on_leg=on_leg, seed=self.settings.seed)
