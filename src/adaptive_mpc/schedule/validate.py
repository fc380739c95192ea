"""Does scheduling pay on episodes nothing was tuned on? ``adaptive-mpc validate``.

A mission scheduled by situation is compared with every row of each leg's table held fixed for the
whole leg, on held-out episode seeds: seeds that no calibration episode of any leg's table used
(``ParetoTable.episodes``; refused otherwise). The baseline is chosen in hindsight on those same
seeds — one row per leg, the same for every seed, with the lowest mean mission score — the best a
user could do with fixed weights knowing the outcome.

Reported, for the mission and for each leg:

- the gain of the scheduled score over the best fixed rows per seed, 1 - scheduled / fixed, its
  median and a percentile-bootstrap confidence interval of the median over seeds (the seeds are the
  resampled unit), and the share of seeds on which scheduling wins;
- per leg, beside its realized gain, the gain its table predicts: each situation's best row at the
  calibration's own per-situation objectives, no transition cost, against the table's best single
  row (``predicted_gain``), so that the gap between what the table promises and what the closed
  loop delivers is visible;
- a sensitivity table: the mission's median gain and win share for every combination of the
  scheduler's tie tolerance, dwell and ramp in ``TOLERANCES`` x ``DWELLS`` x ``RAMPS`` (the fixed
  runs do not depend on them).

Every run goes through the one runner (``sim.runner.run_tasks``), cached in an SQLite file keyed by
what it depends on (the leg's scenario file, the table's content, the situation policy, the row or
the scheduler's settings, the seed, the package version), so a killed validation resumes and a
second one with other settings reuses the fixed runs.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from adaptive_mpc import inputs
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.schedule.gains import CONFIDENCE, RESAMPLES, best_fixed_rows, bootstrap_median, predicted_gain
from adaptive_mpc.schedule.mission import (
    DEFAULT_MISSION,
    Mission,
    MissionRunner,
    load_mission,
)
from adaptive_mpc.schedule.run_keys import rows_digest, scored_by, table_digest
from adaptive_mpc.schedule.scheduler import DWELL_S, RAMP_S, Scheduler
from adaptive_mpc.schedule.selection import NEAR_TIE
from adaptive_mpc.schedule.table import ParetoTable
from adaptive_mpc.sim.perturbation import load_perturbation
from adaptive_mpc.sim.runner import RunCache, run_key, run_tasks

#: the first held-out episode seed: calibrations use seeds from 0 (the shipped tables 0, 1, 2)
HELD_OUT_FIRST_SEED = 1000
DEFAULT_EPISODES = 10
TOLERANCES = (0.0, 0.005, 0.01, 0.02)
DWELLS = (1.0, 2.0, 3.0)
RAMPS = (0.5, 1.0, 2.0)


class ValidateError(ConfigError):
    """A validation that cannot be run as asked; the message names the option."""


@dataclass(frozen=True)
class Schedule:
    """The scheduler's settings of one scheduled run."""

    tolerance: float = NEAR_TIE
    dwell_s: float = DWELL_S
    ramp_s: float = RAMP_S

    def describe(self) -> dict:
        return {"tolerance": self.tolerance, "dwell_s": self.dwell_s, "ramp_s": self.ramp_s}


@dataclass(frozen=True)
class ValidateSettings:
    """A validation as asked for: the mission, the tables and policy (default: the shipped ones),
    explicit held-out seeds or the first ``episodes`` plannable ones from ``HELD_OUT_FIRST_SEED``,
    processes, the run cache, and whether to run the sensitivity grid."""

    mission: str = DEFAULT_MISSION
    tables: str | None = None
    policy: str | None = None
    seeds: tuple[int, ...] | None = None
    episodes: int = DEFAULT_EPISODES
    workers: int = 1
    cache: str | None = None
    sensitivity: bool = True
    allow_stale: bool = False
    resamples: int = RESAMPLES
    #: False: schedule by live selection even where a table has a refined schedule
    refined: bool = True
    #: ``--perturb``: every run on the perturbed car (standard names or .toml files)
    perturb: str | None = None

    def __post_init__(self):
        if self.episodes < 1:
            raise ValidateError(f"--episodes must be at least 1, got {self.episodes}")
        if self.workers < 1:
            raise ValidateError(f"--workers must be at least 1, got {self.workers}")
        if self.seeds is not None and (not self.seeds or len(set(self.seeds)) != len(self.seeds)):
            raise ValidateError("--seeds must name distinct seeds")

    def schedules(self) -> list[Schedule]:
        """The default schedule first, then (with ``sensitivity``) the grid."""
        out = [Schedule()]
        if self.sensitivity:
            out += [s for s in (Schedule(t, d, r) for t, d, r in itertools.product(TOLERANCES, DWELLS, RAMPS))
                    if s != out[0]]
        return out


def parse_seeds(text: str) -> tuple[int, ...]:
    """'1000,1003' or '1000-1009' (or both, comma-separated) -> the seeds."""
    return inputs.parse_seeds(text, ValidateError)


# -- the runs ---------------------------------------------------------------------------------------
_RUNNER: tuple[tuple, MissionRunner] | None = None


def _runner(spec: tuple) -> MissionRunner:
    """This process's runner for ``spec`` = (mission, tables, policy, allow_stale, perturb, ...),
    built once."""
    global _RUNNER
    spec = tuple(spec[:5])
    if _RUNNER is None or _RUNNER[0] != spec:
        mission_name, tables, policy, allow_stale, perturb = spec
        scheduler = Scheduler.from_files(tables, policy)
        mission = load_mission(mission_name)
        if allow_stale:
            mission = replace(mission, legs=tuple(replace(g, allow_stale=True) for g in mission.legs))
        _RUNNER = (spec, MissionRunner(mission, scheduler.tables, scheduler.policy, load_perturbation(perturb)))
    return _RUNNER[1]


def _run_task(spec: tuple, task: tuple) -> dict:
    """One run: ("fixed", leg, row, seed) or ("scheduled", tolerance, dwell, ramp, seed)."""
    runner = _runner(spec)
    if task[0] == "fixed":
        _, leg_name, row, seed = task
        leg = runner.mission.with_seed(seed).leg(leg_name)
        r = runner.run_leg(leg, fixed=row)
        return {"score": _finite(r.score), "duration_s": r.outcome.duration_s, "reason": r.outcome.reason.value}
    _, tolerance, dwell, ramp, seed = task
    with warnings.catch_warnings():  # the tables' warnings: ``plan`` gave them once
        warnings.simplefilter("ignore")
        scheduler = Scheduler(runner.tables, runner.policy, ramp_s=ramp, dwell_s=dwell, tolerance=tolerance,
                              refined=spec[5])
        for leg in runner.mission.legs:
            scheduler.check_scenario(leg.scenario, leg.scenario_hash, leg.allow_stale, leg.path)
        m = runner.run(scheduler, seed=seed)
    return {"score": _finite(m.score), "crashes": m.crashes, "switches": m.switches,
            "legs": [{"score": _finite(g.score), "duration_s": g.outcome.duration_s, "reason": g.outcome.reason.value}
                     for g in m.legs]}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class Plan:
    """What a validation runs: the mission, its held-out seeds, the runs and their cache keys."""

    settings: ValidateSettings
    mission: Mission
    runner: MissionRunner
    seeds: list[int]
    left_out: dict[int, str]  # seed -> why it was left out (a parking lot without a plan)
    tasks: list[tuple] = field(default_factory=list)
    keys: dict[tuple, str] = field(default_factory=dict)

    @property
    def spec(self) -> tuple:
        s = self.settings
        return (s.mission, s.tables, s.policy, s.allow_stale, s.perturb, s.refined)


def plan(settings: ValidateSettings) -> Plan:
    """Load and check everything, pick the held-out seeds, and list the runs (nothing is driven but
    each seed's episode start, to leave out seeds on which a leg cannot start)."""
    runner = _runner((settings.mission, settings.tables, settings.policy, settings.allow_stale, settings.perturb))
    mission = runner.mission
    probe = Scheduler(runner.tables, runner.policy, refined=settings.refined)  # warns what the runs will meet
    for leg in mission.legs:
        probe.check_scenario(leg.scenario, leg.scenario_hash, leg.allow_stale, leg.path)
    has_episodes = any(leg.seed is not None for leg in mission.legs)
    used = {s for leg in mission.legs if leg.seed is not None for s in _training_seeds(runner.tables[leg.kind])}
    if settings.seeds is not None:
        clash = sorted(set(settings.seeds) & used)
        if clash:
            raise ValidateError(f"--seeds: {', '.join(map(str, clash))} trained a table of this mission (its "
                                "calibration, re-evaluation or refinement episodes); held-out seeds must be others "
                                f"(default: from {HELD_OUT_FIRST_SEED})")
    seeds, left_out = [], {}
    if not has_episodes:  # no leg has randomness: one run of each kind is all there is
        seeds = [settings.seeds[0] if settings.seeds else HELD_OUT_FIRST_SEED]
    elif settings.seeds is not None:
        for seed in settings.seeds:
            why = runner.cannot_start(seed)
            if why is None:
                seeds.append(seed)
            else:
                left_out[seed] = why
    else:
        seed = HELD_OUT_FIRST_SEED
        while len(seeds) < settings.episodes:
            if seed not in used:
                why = runner.cannot_start(seed)
                if why is None:
                    seeds.append(seed)
                else:
                    left_out[seed] = why
                if len(left_out) > 10 * settings.episodes:
                    raise ValidateError(f"{len(left_out)} seeds from {HELD_OUT_FIRST_SEED} on cannot start every leg")
            seed += 1
    if not seeds:
        raise ValidateError("no seed on which every leg can start: "
                            + "; ".join(f"{s}: {w}" for s, w in left_out.items()))
    p = Plan(settings, mission, runner, seeds, left_out)
    policy_digests = runner.policy.digests()
    for leg in mission.legs:
        table = runner.tables[leg.kind]
        # a fixed row's run does not depend on the table's refined schedule: a refinement keeps them
        base = (leg.scenario_hash, rows_digest(table), policy_digests[leg.kind],
                scored_by(runner.policy.for_world(leg.kind)))
        if not runner.perturbation.nominal:  # the nominal car's keys stay as they were
            base += (runner.perturbation.model_dump_json(),)
        for row in range(len(table.rows)):
            for seed in (seeds if leg.seed is not None else seeds[:1]):
                task = ("fixed", leg.name, row, seed)
                p.tasks.append(task)
                p.keys[task] = run_key("fixed", *base, row, seed if leg.seed is not None else None)
    context = [(g.name, g.scenario_hash, table_digest(runner.tables[g.kind]), policy_digests[g.kind],
                scored_by(runner.policy.for_world(g.kind)), g.allow_stale) for g in mission.legs] + [settings.refined]
    if not runner.perturbation.nominal:
        context.append(runner.perturbation.model_dump_json())
    for schedule in settings.schedules():
        for seed in seeds:
            task = ("scheduled", schedule.tolerance, schedule.dwell_s, schedule.ramp_s, seed)
            p.tasks.append(task)
            p.keys[task] = run_key("scheduled", context, schedule.describe(), seed)
    return p


def _training_seeds(table: ParetoTable) -> set[int]:
    """Every episode seed a stage of the table's making used: calibration, re-evaluation, refinement."""
    used = set(table.episodes)
    if table.reevaluation is not None:
        used |= set(table.reevaluation.episodes)
    if table.schedule is not None:
        used |= set(table.schedule.episodes)
    return used


def run_plan(p: Plan, cache: RunCache, on_done: Callable[[int, int], None] | None = None) -> dict[tuple, dict]:
    """Every run of the plan, from the cache where it is there, the rest in ``workers`` processes
    (in this one for 1); ``on_done(done, total)`` after each."""
    return run_tasks(_run_task, p.spec, p.tasks, p.keys, cache, p.settings.workers, on_done)


def default_out(p: Plan) -> Path:
    """Where a validation writes its report by default: ``runs/validate-<mission>``."""
    return Path("runs") / f"validate-{p.mission.name}"


def open_cache(p: Plan, out_dir: str | Path) -> RunCache:
    """The validation's cache of finished runs: ``settings.cache``, else ``<out_dir>/runs.sqlite``.

    Args:
        p: what ``plan`` returned.
        out_dir: the report's folder.

    Returns:
        The open cache (close it, or use it as a context manager).

    Raises:
        InputError: the file is not a run cache.
    """
    return RunCache(p.settings.cache if p.settings.cache is not None else Path(out_dir) / "runs.sqlite")


def validate(p: Plan, cache: RunCache, on_done: Callable[[int, int], None] | None = None) -> dict:
    """A validation: the plan's runs (from ``cache`` where they are there, the rest driven and
    committed one by one) and their analysis.

    Args:
        p: what ``plan`` returned.
        cache: the cache of finished runs (``open_cache``).
        on_done: ``on_done(done, total)`` after each run.

    Returns:
        The report of ``analyse``, with the wall time it took (``wall_time_s``).

    Raises:
        KeyboardInterrupt: Ctrl-C; the runs in flight finish and are cached, the same call resumes.
    """
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the scheduler's warnings: ``plan`` gave them once
        results = run_plan(p, cache, on_done)
    return analyse(p, results) | {"wall_time_s": time.perf_counter() - t0}


# -- the analysis -----------------------------------------------------------------------------------
def _fixed_arrays(p: Plan, results: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per leg: (scores, durations), each (rows, seeds), inf where the run crashed."""
    out = []
    for leg in p.mission.legs:
        n = len(p.runner.tables[leg.kind].rows)
        s, d = np.full((n, len(p.seeds)), np.inf), np.zeros((n, len(p.seeds)))
        for row in range(n):
            for k, seed in enumerate(p.seeds):
                r = results[("fixed", leg.name, row, seed if leg.seed is not None else p.seeds[0])]
                s[row, k] = math.inf if r["score"] is None else r["score"]
                d[row, k] = r["duration_s"]
        out.append((s, d))
    return out


def _gains(scheduled: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        g = 1.0 - scheduled / fixed
    return np.where(np.isfinite(scheduled), g, -np.inf)


def _summary(gains: np.ndarray, resamples: int) -> dict:
    finite = np.isfinite(gains)
    if not finite.all():  # a crashed scheduled run: no interval, the crash counts as a loss
        med = float(np.median(gains))
        return {"median": med, "low": -math.inf, "high": med if math.isfinite(med) else -math.inf,
                "win_share": float(np.mean(gains > 0))}
    med, lo, hi = bootstrap_median(gains, resamples)
    return {"median": med, "low": lo, "high": hi, "win_share": float(np.mean(gains > 0))}


def analyse(p: Plan, results: dict) -> dict:
    """The report as plain data (see the module's docstring)."""
    arrays = _fixed_arrays(p, results)
    combo, fixed = best_fixed_rows(arrays)
    schedules = p.settings.schedules()
    default = schedules[0]
    mission = p.mission
    legs_out = []
    if not combo:
        raise ValidateError("no row of some leg finishes every held-out seed: there is no fixed baseline")
    sched = {sc: [results[("scheduled", sc.tolerance, sc.dwell_s, sc.ramp_s, seed)] for seed in p.seeds]
             for sc in schedules}
    runs = sched[default]
    scheduled = np.array([math.inf if r["score"] is None else r["score"] for r in runs])
    gains = _gains(scheduled, fixed)
    for j, leg in enumerate(mission.legs):
        s, _ = arrays[j]
        feasible = np.flatnonzero(np.all(np.isfinite(s), axis=1))
        own = int(feasible[np.argmin(s[feasible].mean(axis=1))])
        here = np.array([math.inf if r["legs"][j]["score"] is None else r["legs"][j]["score"] for r in runs])
        table = p.runner.tables[leg.kind]
        legs_out.append({
            "name": leg.name, "scenario": leg.scenario.id, "kind": leg.kind,
            "rows": len(table.rows), "rows_finishing_every_seed": len(feasible),
            "best_fixed_row": own, "best_fixed_score": float(s[own].mean()),
            "scheduled_score": float(np.mean(here)),
            "gain": _summary(_gains(here, s[own]), p.settings.resamples),
            "predicted": predicted_gain(table, p.runner.policy.for_world(leg.kind)),
            "table_episodes": table.episodes,
        })
    sensitivity = []
    for sc in schedules:
        sc_scores = np.array([math.inf if r["score"] is None else r["score"] for r in sched[sc]])
        g = _gains(sc_scores, fixed)
        sensitivity.append(sc.describe() | {"median_gain": float(np.median(g)), "win_share": float(np.mean(g > 0)),
                                            "crashes": int(sum(r["crashes"] for r in sched[sc]))})
    signs = {np.sign(row["median_gain"]) for row in sensitivity}
    return _plain({
        "mission": mission.name,
        "legs_of_mission": [g.name for g in mission.legs],
        "seeds": p.seeds,
        "episodic": any(g.seed is not None for g in mission.legs),
        "left_out": {str(k): v for k, v in p.left_out.items()},
        "schedule": default.describe(),
        "perturbation": p.runner.perturbation.name,
        "best_fixed_rows": {g.name: r for g, r in zip(mission.legs, combo, strict=True)},
        "per_seed": [{"seed": seed, "scheduled": _finite(float(scheduled[k])), "best_fixed": float(fixed[k]),
                      "gain": _finite(float(gains[k])), "crashes": runs[k]["crashes"],
                      "switches": runs[k]["switches"]} for k, seed in enumerate(p.seeds)],
        "gain": _summary(gains, p.settings.resamples),
        "legs": legs_out,
        "sensitivity": sensitivity,
        "sign_stable": len(signs) == 1,
        "confidence": CONFIDENCE,
        "fixed_runs": sum(1 for t in p.tasks if t[0] == "fixed"),
        "scheduled_runs": sum(1 for t in p.tasks if t[0] == "scheduled"),
    })


def _plain(x):
    """``x`` with every non-finite float as None (JSON has no infinity), numpy scalars as Python's."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer | np.bool_):
        return x.item()
    return x
