"""Each situation's row chosen in closed loop: ``adaptive-mpc refine``.

A table's per-situation objectives come from runs that held one row throughout; a row switched
into a situation behaves otherwise, and between rows whose estimates differ by less than their
spread the noise decides (the winner's curse). The refinement therefore chooses each situation's
row by what the scheduler delivers: scheduled runs of the table's world on **training** episodes
(the table's re-evaluation episodes, else its calibration episodes; the urban loop, which has no
randomness, its one lap), scored as a mission leg is (``mission.situation_scores``: time share x
achievement, each situation normalized by its front in the table), the mean over the episodes, a
crash making it infinite.

1. **Caution.** Live selection takes each objective as mean + caution x standard error. Every
   caution in ``CAUTIONS`` is scheduled live on the training episodes; the lowest mean score wins
   (ties: the smaller caution). It becomes the table's caution for live selection, so a user's
   own preferences also select pessimistically.
2. **Coordinate descent.** From the rows that the live selection at that caution takes at a
   situation's first entry, each situation in turn (longest time share first) tries its
   ``candidates`` best rows by that pessimistic achievement, every other situation held; a change
   is kept when it lowers the mean training score. Sweeps repeat until none does (at most
   ``MAX_SWEEPS``).

The result is stored in the table (``ParetoTable.schedule``) with the digest of the preferences it
was made for, the training scores and the number of runs; the scheduler uses its rows for those
preferences and selects live for any other. Every run goes through the one runner
(``sim.runner.run_tasks``) and is cached (a ``sim.runner.RunCache``, by default in the table's
calibration archive), so a killed refinement resumes and a second one reuses the runs. Held-out
seeds (``validate.HELD_OUT_FIRST_SEED`` on) are refused as training episodes.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptive_mpc.errors import AdaptiveMPCError, ConfigError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.gains import row_scores
from adaptive_mpc.schedule.mission import Leg, Mission, MissionRunner
from adaptive_mpc.schedule.policy import Preference, load_policy
from adaptive_mpc.schedule.preference import achievement, normalize_by_front
from adaptive_mpc.schedule.run_keys import rows_digest, scored_by
from adaptive_mpc.schedule.scheduler import DWELL_S, RAMP_S, Scheduler, SchedulerError
from adaptive_mpc.schedule.selection import NEAR_TIE, pessimistic_front, select_live
from adaptive_mpc.schedule.table import ParetoTable, RefinedSchedule, RowRobustness, load_table, worst_margin
from adaptive_mpc.schedule.validate import HELD_OUT_FIRST_SEED
from adaptive_mpc.sim.perturbation import NOMINAL, STANDARD, Perturbation, load_perturbation
from adaptive_mpc.sim.registry import check_perturbation, scenario_seed
from adaptive_mpc.sim.runner import RunCache, WorkerPool, run_key, run_tasks

CAUTIONS = (0.0, 0.5, 1.0, 2.0)
#: rows tried per situation: at least ``MIN_CANDIDATES``, more where a run is cheap in episodes, so
#: that a situation's step of the descent is about ``RUNS_PER_STEP`` runs (the urban loop, one run
#: per schedule, tries 60)
MIN_CANDIDATES = 6
RUNS_PER_STEP = 60
MAX_SWEEPS = 3
CACHE_TABLE = "refine_runs"


ROBUSTNESS_EPISODES = 3


def pick_safe_row(rows) -> int | None:
    """The row with the best worst-case margin over the perturbations among those that never
    crashed under any; where every row crashed somewhere, the fewest crashes, then the margin."""
    def key(i):
        rob = rows[i].robustness or {}
        crashes = sum(v.crashed for v in rob.values())
        margins = [v.margin for v in rob.values() if v.margin is not None]
        return (crashes, -(min(margins) if margins else -1.0), i)

    if not rows or not rows[0].robustness:
        return None
    return min(range(len(rows)), key=key)


class RefineError(ConfigError):
    """A refinement that cannot be run as asked; the message names the option."""


@dataclass(frozen=True)
class RefineSettings:
    """A refinement as asked for: the table file, the policy (default: the shipped one), the
    scenario (default: the table's own), training seeds (default: the table's re-evaluation or
    calibration episodes), candidates per situation (default: ``candidates_for``), the cautions
    tried, processes, the run cache
    (default: the table's archive, else ``<table>.refine.sqlite``) and the scheduler's settings."""

    table: str
    policy: str | None = None
    scenario: str | None = None
    seeds: tuple[int, ...] | None = None
    candidates: int | None = None
    cautions: tuple[float, ...] = CAUTIONS
    workers: int = 1
    cache: str | None = None
    tolerance: float = NEAR_TIE
    dwell_s: float = DWELL_S
    ramp_s: float = RAMP_S
    #: the runs on a perturbed car (``--perturb``; default: the one the table was calibrated on)
    perturb: str | None = None
    #: first measure every row under each standard perturbation the world can model (on the first
    #: ``ROBUSTNESS_EPISODES`` training episodes) and name the table's safe row
    robustness: bool = True

    def __post_init__(self):
        if self.candidates is not None and self.candidates < 1:
            raise RefineError(f"--candidates must be at least 1, got {self.candidates}")
        if self.workers < 1:
            raise RefineError(f"--workers must be at least 1, got {self.workers}")
        if not self.cautions or any(not (0 <= c <= 100) for c in self.cautions):
            raise RefineError(f"cautions must be numbers in [0, 100], got {self.cautions}")
        if self.seeds is not None and (not self.seeds or len(set(self.seeds)) != len(self.seeds)):
            raise RefineError("--seeds must name distinct seeds")


# -- the runs (in worker processes too) ---------------------------------------------------------------
_RUNNER: tuple[tuple, MissionRunner, str] | None = None


def _load(spec: tuple) -> tuple[MissionRunner, str]:
    """This process's runner of the one-leg mission for ``spec`` = (table, policy, scenario,
    perturbation as JSON or None)."""
    global _RUNNER
    if _RUNNER is None or _RUNNER[0] != spec:
        table_path, policy_path, scenario, perturbation = spec
        table = load_table(table_path)
        policy, _ = load_policy(policy_path)
        target = scenario or table.scenario_id
        sc, digest = load_scenario(target)
        if sc.kind not in policy.worlds:
            raise RefineError(f"the policy has no situations for {sc.kind} scenarios")
        if table.scenario_hash != digest or table.scenario_id != sc.id:
            raise RefineError(f"{table_path} was made for another scenario or another version of {sc.id!r}'s file "
                              f"than {target!r}: refine a table with the scenario it was calibrated on (--scenario)")
        leg = Leg(sc.id, sc, digest, scenario_seed(sc), False)
        mission = Mission(f"refine-{sc.id}", "", (leg,))
        car = None if perturbation is None else Perturbation.model_validate_json(perturbation)
        _RUNNER = (spec, MissionRunner(mission, {sc.kind: table}, policy, car), sc.kind)
    return _RUNNER[1], _RUNNER[2]


def _run_fixed(spec: tuple, task: tuple) -> dict:
    """One row held throughout: (row, seed) -> crashed, reason, margin."""
    runner, _ = _load(spec)
    row, seed = task
    leg = runner.mission.legs[0] if seed is None else runner.mission.with_seed(seed).legs[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = runner.run_leg(leg, fixed=row)
    margin = r.result.margin
    return {"crashed": r.crashed, "reason": r.outcome.reason.value,
            "margin": float(margin) if math.isfinite(margin) else None}


def _run(spec: tuple, task: tuple) -> dict:
    """One scheduled run of the leg: (caution, choices as ((situation, row), ...) or None, seed)."""
    runner, kind = _load(spec)
    caution, choices, seed, tolerance, dwell, ramp = task
    leg = runner.mission.legs[0]
    if seed is not None:
        leg = runner.mission.with_seed(seed).legs[0]
    with warnings.catch_warnings():  # the table's warnings: the refinement's own checks gave them once
        warnings.simplefilter("ignore")
        scheduler = Scheduler(runner.tables, runner.policy, ramp_s=ramp, dwell_s=dwell, tolerance=tolerance,
                              refined=False, caution=caution, choices={kind: dict(choices or ())})
        r = runner.run_leg(leg, scheduler)
    return {"score": float(r.score) if math.isfinite(r.score) else None, "reason": r.outcome.reason.value,
            "duration_s": r.outcome.duration_s,
            "time_share": {n: s.time_share for n, s in r.result.situations.items()}}


# -- the search -------------------------------------------------------------------------------------
def candidates_for(episodes: int) -> int:
    """The default number of rows tried per situation for runs of ``episodes`` episodes each."""
    return max(MIN_CANDIDATES, math.ceil(RUNS_PER_STEP / max(episodes, 1)))


def ranked_candidates(table: ParetoTable, situation: str, preference: Preference, caution: float,
                      n: int) -> list[int]:
    """The ``n`` rows of ``situation``'s candidate front with the best pessimistic achievement
    (mean + caution x standard error, normalized by the front of the means), best first."""
    rows, y, pessimistic = pessimistic_front(table, situation, preference, caution)
    if not rows:
        return []
    s = achievement(normalize_by_front(pessimistic, y), preference.importance, preference.aspiration)
    return [rows[i] for i in np.argsort(s, kind="stable")[:n]]


@dataclass
class Refinement:
    """What a refinement found, and the table with it."""

    table: ParetoTable
    schedule: RefinedSchedule
    seeds: list[int | None]
    start_rows: dict[str, int]  # the live selection's first choices, where the descent began
    history: list[dict]  # per step: the stage, the situation, the rows tried and their scores

    def to_dict(self) -> dict:
        s = self.schedule
        return {"scenario": self.table.scenario_id, "rows": s.rows, "start_rows": self.start_rows, "caution": s.caution,
                "caution_scores": s.caution_scores, "start_score": s.start_score, "fixed_row": s.fixed_row,
                "fixed_score": s.fixed_score, "score": s.score,
                "gain_over_start": None if not s.start_score else 1.0 - s.score / s.start_score,
                "episodes": s.episodes, "runs": s.runs, "history": self.history}


class Refiner:
    """Runs a refinement: ``refine()`` does it all; ``on_done(done, total, stage)`` reports progress."""

    def __init__(self, settings: RefineSettings, cache: RunCache,
                 on_done: Callable[[int, int, str], None] | None = None):
        self.settings, self.cache = settings, cache
        self.on_done = on_done or (lambda done, total, stage: None)
        car = load_perturbation(settings.perturb) if settings.perturb else \
            Perturbation.model_validate(load_table(settings.table).perturbation or NOMINAL.model_dump())
        self.spec = (str(settings.table), settings.policy, settings.scenario,
                     None if car.nominal else car.model_dump_json())
        try:
            runner, self.kind = _load(self.spec)
        except SchedulerError as exc:
            raise RefineError(str(exc)) from None
        self.runner = runner
        self.table = runner.tables[self.kind]
        self.world = runner.policy.for_world(self.kind)
        self.seeds = self._training_seeds()
        self.runs = 0
        self._pool = None  # one pool of workers for all the refinement's runs (each builds its world once)
        # the runs do not depend on a refined schedule already in the table
        self._base = (runner.mission.legs[0].scenario_hash, rows_digest(self.table), scored_by(self.world))
        if self.spec[3] is not None:  # the nominal car's keys stay as they were
            self._base += (self.spec[3],)

    def _training_seeds(self) -> list[int | None]:
        leg = self.runner.mission.legs[0]
        if leg.seed is None:
            if self.settings.seeds:
                raise RefineError(f"--seeds: the {self.kind} world has no randomness; its one run is the training run")
            return [None]
        t = self.table
        seeds = list(self.settings.seeds) if self.settings.seeds is not None else \
            list(t.reevaluation.episodes if t.reevaluation is not None else t.episodes)
        held = [s for s in seeds if s >= HELD_OUT_FIRST_SEED]
        if held:
            raise RefineError(f"--seeds: {', '.join(map(str, held))} are held out for validation (seeds from "
                              f"{HELD_OUT_FIRST_SEED}); train on others")
        startable = [s for s in seeds if self.runner.cannot_start(s) is None]
        if not startable:
            raise RefineError(f"no training episode of the {self.kind} table can start")
        return startable

    def _key(self, task: tuple) -> str:
        return run_key("refine", *self._base, task)

    def scores(self, maps: Sequence[tuple | None], caution: float, stage: str) -> list[tuple[float, dict]]:
        """The mean training score of each situation -> row map (None: live selection) at
        ``caution``, and the situations' mean time shares in its runs."""
        s = self.settings
        tasks = {(m, seed): (caution, m, seed, s.tolerance, s.dwell_s, s.ramp_s) for m in maps for seed in self.seeds}
        keys = {t: self._key(t) for t in tasks.values()}
        if self._pool is None and s.workers > 1:
            self._pool = WorkerPool(s.workers)
        results = run_tasks(_run, self.spec, list(dict.fromkeys(tasks.values())), keys, self.cache, s.workers,
                            lambda done, total: self.on_done(done, total, stage), self._pool)
        self.runs += len(keys)
        out = []
        for m in maps:
            rs = [results[tasks[(m, seed)]] for seed in self.seeds]
            score = math.inf if any(r["score"] is None for r in rs) else float(np.mean([r["score"] for r in rs]))
            shares = {}
            for r in rs:
                for n, v in r["time_share"].items():
                    shares[n] = shares.get(n, 0.0) + v / len(rs)
            out.append((score, shares))
        return out

    def _fixed_candidates(self, situations: list[str], n: int) -> list[int]:
        """The ``n`` rows with the best leg score by the table's own numbers among those with
        objectives in every one of ``situations`` (a refined schedule may name them all) and that
        keep each situation's ``min_margin`` where the situation's candidates do."""
        score, _ = row_scores(self.table, self.world)
        robust = {}
        for m in situations:
            pref = self.world.preferences[m]
            if pref.min_margin is not None:
                kept = [i for i, r in enumerate(self.table.rows)
                        if (worst_margin(r.robustness) or 0.0) >= pref.min_margin]
                if kept:
                    robust[m] = set(kept)
        ok = [i for i in np.argsort(score, kind="stable") if np.isfinite(score[i])
              and all(self.table.rows[i].situations[m].objectives is not None for m in situations)
              and all(i in kept for kept in robust.values())]
        return [int(i) for i in ok[:n]]

    def close(self) -> None:
        """Stop the workers."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def robustness(self) -> ParetoTable:
        """Every row held throughout under each standard perturbation the world can model, on the
        first ``ROBUSTNESS_EPISODES`` training episodes: the table with each row's ``robustness``
        and its ``safe_row``."""
        scenario = self.runner.mission.legs[0].scenario
        names = []
        for name, p in STANDARD.items():
            try:
                check_perturbation(scenario, p)
            except AdaptiveMPCError:
                continue  # e.g. wind on highway-env: the world has no meaning for it
            names.append(name)
        seeds = self.seeds[:ROBUSTNESS_EPISODES]
        rows = self.table.rows
        rules = self.world.model_dump_json(exclude={"preferences"})  # a row held throughout: no preference matters
        found: dict[str, list[dict]] = {}
        for name in names:
            spec = (*self.spec[:3], STANDARD[name].model_dump_json())
            tasks = [(i, seed) for i in range(len(rows)) for seed in seeds]
            keys = {t: run_key("robustness", *self._base[:2], rules, STANDARD[name].model_dump_json(), t)
                    for t in tasks}
            if self._pool is None and self.settings.workers > 1:
                self._pool = WorkerPool(self.settings.workers)
            results = run_tasks(_run_fixed, spec, tasks, keys, self.cache, self.settings.workers,
                                lambda done, total, n=name: self.on_done(done, total, f"robustness {n}"), self._pool)
            self.runs += len(tasks)
            found[name] = [results[t] for t in tasks]
        out = []
        for i, row in enumerate(rows):
            rob = {}
            for name in names:
                rs = found[name][i * len(seeds):(i + 1) * len(seeds)]
                margins = [r["margin"] for r in rs if not r["crashed"] and r["margin"] is not None]
                rob[name] = RowRobustness(episodes=len(rs), crashed=sum(r["crashed"] for r in rs),
                                          margin=min(margins) if margins else None)
            out.append(row.model_copy(update={"robustness": rob}))
        return self.table.model_copy(update={"rows": out, "safe_row": pick_safe_row(out)})

    def refine(self) -> Refinement:
        history: list[dict] = []
        s = self.settings
        if s.robustness:
            self.table = self.robustness()
            history.append({"stage": "robustness", "safe_row": self.table.safe_row,
                            "perturbations": sorted(self.table.rows[0].robustness or {}),
                            "rows_never_crashed": sum(all(v.crashed == 0 for v in (r.robustness or {}).values())
                                                      for r in self.table.rows)})
        prefs = self.world.preferences
        names = [n for n in self.world.names if n in prefs and n in self.table.situations]
        # 1. the caution
        caution_scores = {}
        for c in s.cautions:
            caution_scores[c] = self.scores([None], c, f"caution {c:g}")[0][0]
        caution = min(s.cautions, key=lambda c: (caution_scores[c], c))
        history.append({"stage": "caution", "scores": {f"{c:g}": _plain(v) for c, v in caution_scores.items()},
                        "chosen": caution})
        # 2. the start: the live selection's first choices, or the best single row held throughout
        current = {n: select_live(self.table, n, prefs[n], caution) for n in names}
        current = {n: r for n, r in current.items() if r is not None}
        start_rows = dict(current)
        n_candidates = s.candidates or candidates_for(len(self.seeds))
        (best, shares), = self.scores([_as_key(current)], caution, "start")
        start = best
        fixed = self._fixed_candidates(list(current), n_candidates)
        got = self.scores([_as_key(dict.fromkeys(current, r)) for r in fixed], caution, "fixed rows")
        fixed_scores = [g[0] for g in got]
        history.append({"stage": "fixed rows", "live_score": _plain(start),
                        "tried": {str(r): _plain(v) for r, v in zip(fixed, fixed_scores, strict=True)}})
        fixed_row = fixed_score = None
        if fixed:
            k = int(np.argmin(fixed_scores))
            fixed_row, fixed_score = fixed[k], fixed_scores[k]
            if fixed_score < best:  # holding one row does better than the live choices: start there
                current, best, shares = dict.fromkeys(current, fixed_row), fixed_score, got[k][1]
        # 3. coordinate descent
        pool = {n: ranked_candidates(self.table, n, prefs[n], caution, n_candidates) for n in current}
        for n, r in current.items():
            if r not in pool[n]:
                pool[n].insert(0, r)
        for sweep in range(MAX_SWEEPS):
            improved = False
            for n in sorted(current, key=lambda n: -shares.get(n, 0.0)):
                if shares.get(n, 0.0) <= 0 or len(pool[n]) < 2:
                    continue  # a situation the training runs never met: nothing to learn about it
                trials = [r for r in pool[n] if r != current[n]]
                maps = [_as_key({**current, n: r}) for r in trials]
                got = self.scores(maps, caution, f"sweep {sweep + 1}: {n}")
                scores = [g[0] for g in got]
                k = int(np.argmin(scores))
                history.append({"stage": f"sweep {sweep + 1}", "situation": n, "held": current[n],
                                "held_score": _plain(best),
                                "tried": {str(r): _plain(v) for r, v in zip(trials, scores, strict=True)}})
                if scores[k] < best:
                    current[n], best, shares = trials[k], scores[k], got[k][1]
                    improved = True
            if not improved:
                break
        if not math.isfinite(best):
            raise RefineError(f"every schedule tried crashed on a training episode of the {self.kind} table; "
                              "nothing to refine (see the table's rows)")
        schedule = RefinedSchedule(
            preferences=self.world.preferences_digest(), rows=current, caution=caution,
            episodes=[x for x in self.seeds if x is not None], tolerance=s.tolerance, dwell_s=s.dwell_s,
            ramp_s=s.ramp_s, caution_scores={f"{c:g}": _plain(v) for c, v in caution_scores.items()},
            start_score=_plain(start), score=best, runs=self.runs, fixed_row=fixed_row,
            fixed_score=None if fixed_score is None else _plain(fixed_score))
        return Refinement(self.table.model_copy(update={"schedule": schedule}), schedule, self.seeds, start_rows,
                          history)


def _as_key(choices: Mapping[str, int]) -> tuple:
    return tuple(sorted(choices.items()))


def _plain(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def default_cache(table_path: str | Path, table: ParetoTable) -> Path:
    """The table's calibration archive where it lies beside the table, else ``<table>.refine.sqlite``."""
    table_path = Path(table_path)
    archive = Path(table.archive)
    for candidate in (archive, table_path.parent / archive.name):
        if candidate.is_file() and candidate.suffix == ".sqlite":
            return candidate
    return table_path.with_suffix(".refine.sqlite")


def refine_table(settings: RefineSettings, out: str | Path | None = None,
                 on_done: Callable[[int, int, str], None] | None = None) -> Refinement:
    """Refine the table at ``settings.table`` and write it to ``out`` (default: in place)."""
    table = load_table(settings.table)
    cache = RunCache(settings.cache or default_cache(settings.table, table), CACHE_TABLE)
    refiner = None
    try:
        refiner = Refiner(settings, cache, on_done)
        result = refiner.refine()
    finally:
        if refiner is not None:
            refiner.close()
        cache.close()
    result.table.save(out or settings.table)
    return result
