"""The calibration loop: ask -> evaluate (archived one by one) -> tell, with the paper's cost accounting.

Cost is counted in simulation steps, the optimizer's overhead included (section V-B): the overhead
time of an iteration (ask + tell) is converted to equivalent steps by the mean wall time of one
simulation step so far. Budgets are in those steps or in evaluations. A point asked but not yet
evaluated stays pending in the archive, whether the run was killed, stopped or ran out of budget;
a resumed run evaluates pending points first.

Everything that can be checked is checked before the archive is created or the first point is
asked (settings, output paths, the executor and its workers), and a run that fails before its first
evaluation removes the archive it created. ``request_stop`` (e.g. from a signal handler) ends the
run after the evaluations in flight: no new points are asked or started, the table of what is done
is written, and the unstarted points stay pending for a resume.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from adaptive_mpc import __version__
from adaptive_mpc.control.weights import THETA_DIM, theta_to_unit, unit_to_theta
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import load_scenario, resolve_scenario_path
from adaptive_mpc.schedule.table import Budget, ParetoTable, Reevaluation
from adaptive_mpc.sim.objectives import N_OBJECTIVES, EvaluationResult, Reason
from adaptive_mpc.sim.perturbation import load_perturbation
from adaptive_mpc.sim.registry import check_perturbation, has_world, scenario_episodes
from adaptive_mpc.sim.situations import load_situations
from adaptive_mpc.tuning.archive import Archive, ArchiveError, Row, theta_key
from adaptive_mpc.tuning.batch import adaptive_batch_size, full_evaluation_time_s, robust_batch_size
from adaptive_mpc.tuning.calibration_report import CalibrationObserver, CalibrationSummary, Observers, ProgressFn
from adaptive_mpc.tuning.calibration_settings import (
    DEFAULT_BUDGET_EVALS,
    DEFAULT_REEVALUATE_EPISODES,
    CalibrationSettings,
)
from adaptive_mpc.tuning.cost import Cost, evaluation_time_s
from adaptive_mpc.tuning.executors import available_cores, make_executor
from adaptive_mpc.tuning.indicators import normalize_objectives, pareto_mask
from adaptive_mpc.tuning.optimizers import make_optimizer, optimizer_settings
from adaptive_mpc.tuning.run_files import RunFiles
from adaptive_mpc.tuning.tables import build_table, feasible_hypervolume
from adaptive_mpc.tuning.threads import one_core

#: the settings and the summary live in calibration_settings and calibration_report; a calibration's
#: users read them here, beside ``calibrate``
__all__ = ["DEFAULT_BUDGET_EVALS", "DEFAULT_REEVALUATE_EPISODES", "Calibration", "CalibrationSettings",
           "CalibrationSummary", "calibrate"]


class Calibration:
    """One calibration, composed of its files (``RunFiles``), an executor, the cost accounting
    (``Cost``), the archive and its replay, the observers and the table (``build_table``)."""

    def __init__(self, cfg: CalibrationSettings, on_progress: ProgressFn | None = None,
                 observers: Sequence[CalibrationObserver] = (),
                 on_reevaluation: Callable[[int, int, int], None] | None = None):
        self.cfg = cfg
        #: the re-evaluation stage's progress: (rows done, rows, episodes per row)
        self.on_reevaluation = on_reevaluation or (lambda done, total, episodes: None)
        self.scenario, self.digest = load_scenario(cfg.scenario)
        self.scenario_path = str(resolve_scenario_path(cfg.scenario))
        cal = self.scenario.calibration
        self.ideal, self.reference = np.array(cal.ideal), np.array(cal.reference)
        self.files = RunFiles.of(self.scenario.id, cfg.out, cfg.archive)
        self.files.check(cfg.resume)
        self.perturbation = load_perturbation(cfg.perturb)
        check_perturbation(self.scenario, self.perturbation)
        #: what the workers build their simulations with (None: the nominal car)
        self.perturbation_json = None if self.perturbation.nominal else self.perturbation.model_dump_json()
        if has_world(self.scenario):
            situations = load_situations()[self.scenario.kind]
            self.situation_names, self.policy_hash = situations.names, situations.detection_digest()
            self.episodes = scenario_episodes(self.scenario)
        else:  # a test problem: no situations, one episode
            self.situation_names, self.policy_hash, self.episodes = (), None, ()
        n = cfg.reevaluate_episodes
        if n and not self.episodes:
            raise ConfigError(f"scenario {self.scenario.id!r} has no episode randomness: there is nothing to "
                              "re-evaluate on other episodes (reevaluate_episodes 0)")
        #: the re-evaluation stage's episode seeds (empty: no stage)
        self.reevaluation = tuple(range(DEFAULT_REEVALUATE_EPISODES if n is None else n)) if self.episodes else ()
        self.reevaluated: dict[str, EvaluationResult] = {}  # by the archive's theta key
        self.on_progress = on_progress or (lambda _: None)
        self.observers = Observers(observers)
        self.start = None
        if cfg.start_from_default:
            if not hasattr(self.scenario, "controller"):
                raise ConfigError(f"scenario {self.scenario.id!r} has no controller.default_theta to start from")
            self.start = theta_to_unit(self.scenario.controller.default_theta)[None, :]
        self.optimizer = make_optimizer(cfg.optimizer, THETA_DIM, cfg.seed, cfg.levels, self.start, n_objectives=len(self.ideal))
        self.cost = Cost()
        self.rows: list[Row] = []  # every finished evaluation, in archive order
        self._last: tuple[float, float, int] | None = None  # (overhead_s, mean eval time, batch) of the last iteration
        self._executor = None
        self._stop = threading.Event()
        self.stop_reason = ""  # set where the executor stopped the run (e.g. the Ray head gone)

    def request_stop(self) -> None:
        """End the run after the evaluations in flight (safe to call from a signal handler)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # -- helpers ---------------------------------------------------------------------------------
    def normalize(self, y: np.ndarray) -> np.ndarray:
        return normalize_objectives(y, self.ideal, self.reference)

    def _meta(self) -> dict:
        return {"scenario_id": self.scenario.id, "scenario_hash": self.digest, "optimizer": self.cfg.optimizer,
                "settings": optimizer_settings(self.cfg.optimizer, self.cfg.levels, self.start), "seed": self.cfg.seed,
                "policy_hash": self.policy_hash, "time_model": self.cfg.time_model, "batch_rule": self.cfg.batch_rule,
                "perturbation": None if self.perturbation.nominal else self.perturbation.model_dump()}

    def _budget_left_evals(self) -> int:
        return self.cost.evaluations_left(self.cfg.budget_evals, self.cfg.budget_steps)

    def _batch_hint(self) -> int:
        opt = self.optimizer
        if opt.batching == "adaptive":
            if self._last is None:
                return 1
            overhead_s, mean_time_s, previous = self._last
            if self.cfg.batch_rule == "paper":
                return adaptive_batch_size(overhead_s, mean_time_s, self.cfg.overhead_share)
            full = full_evaluation_time_s([evaluation_time_s(r.result, self.cfg.time_model) for r in self.rows],
                                          [r.result.feasible for r in self.rows])
            return robust_batch_size(overhead_s, full, previous, len(self.rows), self.cfg.overhead_share)
        if opt.batching == "fixed":  # MOBO "-1" variants take one point whatever they are offered
            return self.cfg.batch_size or 4 * self._workers()
        return 1

    def _workers(self) -> int:
        return 1 if self.cfg.backend == "serial" else (self.cfg.workers or available_cores())

    def _overhead_s(self, measured_s: float) -> float:
        return measured_s if self.cfg.declared_overhead_s is None else self.cfg.declared_overhead_s

    def hypervolume(self) -> float:
        return feasible_hypervolume(self.rows, self.ideal, self.reference)

    def _xy(self, rows: list[Row]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What the optimizer is told of ``rows``: unit-box points, normalized objectives, feasibility,
        steps and margins."""
        x = theta_to_unit(np.array([r.theta for r in rows]))
        y = self.normalize(np.array([r.result.objectives for r in rows]))
        ok = np.array([r.result.feasible for r in rows], dtype=bool)
        steps = np.array([r.result.steps for r in rows], dtype=float)
        margin = np.array([r.result.margin for r in rows], dtype=float)
        return x, y, ok, steps, margin

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> CalibrationSummary:
        """The calibration; a KeyboardInterrupt abandons the evaluations in flight (they stay pending)
        and still writes the table of what is done."""
        cfg = self.cfg
        archive = Archive.open(self.files.archive, self._meta()) if cfg.resume else None
        try:
            self._executor = make_executor(cfg.backend, self.scenario_path, cfg.workers, cfg.address, self._stop,
                                           perturbation_json=self.perturbation_json)
        except BaseException:
            if archive is not None:
                archive.close()
            raise
        aborted, replayed, resumed = False, False, 0
        try:
            if archive is None:
                archive = Archive.create(self.files.archive, {**self._meta(), "package_version": __version__,
                                                             "scenario_path": self.scenario_path})
                pending = None
            else:
                pending = self._replay(archive)
            replayed, resumed = True, self.cost.evaluations
            self._loop(archive, pending)
            if self.reevaluation and not self.stopping and self._budget_left_evals() <= 0:
                self._close_executor(abort=False)
                self._reevaluate(archive)
        except KeyboardInterrupt:
            aborted = True
        except BaseException:
            self._close_executor(abort=True)
            if archive is not None:
                _release(archive)
            raise
        finally:
            self._close_executor(abort=aborted)
        if aborted:
            self._stop.set()
            if archive is None or not replayed or not archive.holds_results():
                if archive is not None:
                    _release(archive)
                raise KeyboardInterrupt
        return self._finish(archive, resumed)

    def _close_executor(self, abort: bool) -> None:
        if self._executor is not None:
            executor, self._executor = self._executor, None
            self.stop_reason = self.stop_reason or getattr(executor, "stop_reason", "")
            executor.close(abort=abort)

    def _loop(self, archive: Archive, pending) -> None:
        cfg = self.cfg
        k = len(archive.iterations())
        if pending is not None and not self._complete(archive, *pending):
            return
        while self._budget_left_evals() > 0 and not self.stopping:
            t0 = time.perf_counter()
            with one_core():  # the optimizer's math beside the workers, each optimizer alike
                x = self.optimizer.ask(min(self._batch_hint(), self._budget_left_evals()))
            ask_s = self._overhead_s(time.perf_counter() - t0)
            if len(x) == 0:  # a finished grid
                break
            archive.begin_iteration(k, unit_to_theta(x), ask_s, cfg.optimizer, cfg.seed, self.optimizer.ask_notes)
            if self.optimizer.ask_notes:
                self.on_progress({**self._progress(len(x)), "iteration": k, "notes": list(self.optimizer.ask_notes)})
            if not self._complete(archive, k, x, {}, ask_s):
                break
            k += 1

    def _complete(self, archive: Archive, k: int, x: np.ndarray, done: dict[int, Row], ask_s: float) -> bool:
        """Evaluate the missing points of iteration k (within budget), then tell; False if the budget
        or a stop request left some of them unevaluated."""
        thetas = unit_to_theta(x)
        todo = [i for i in range(len(x)) if i not in done][: self._budget_left_evals()]
        batch_t0 = time.perf_counter()
        if todo and not self.stopping:
            for j, res in self._executor.run(thetas[todo]):
                i = todo[j]
                res = _checked(res)
                archive.record(k, i, res)
                row = Row(k, i, thetas[i], True, res)
                done[i] = row
                self._add(row)
                self._report(len(x))
        if len(done) < len(x):
            return False
        batch_wall = time.perf_counter() - batch_t0
        ordered = [done[i] for i in range(len(x))]
        _, y, ok, steps, margin = self._xy(ordered)
        t1 = time.perf_counter()
        with one_core():
            self.optimizer.tell(x, y, ok, steps, margin)
        tell_s = 0.0 if self.cfg.declared_overhead_s is not None else time.perf_counter() - t1
        self._account(archive, k, ordered, ask_s, tell_s, batch_wall)
        return True

    def _account(self, archive: Archive, k: int, rows: list[Row], ask_s: float, tell_s: float,
                 batch_wall: float) -> None:
        overhead_s = ask_s + tell_s
        overhead_steps = self.cost.add_overhead(overhead_s)
        sim_time = sum(evaluation_time_s(r.result, self.cfg.time_model) for r in rows)
        self._last = (overhead_s, sim_time / len(rows), len(rows))
        hv = self.hypervolume()
        self._close_iteration(k, len(rows), hv)
        archive.end_iteration(k, tell_s, {
            "overhead_s": overhead_s, "sim_time_s": sim_time, "batch_wall_s": batch_wall,
            "sim_steps": sum(r.result.steps for r in rows), "overhead_steps": overhead_steps,
            "cum_sim_steps": self.cost.sim_steps, "cum_overhead_steps": self.cost.overhead_steps,
            "cum_overhead_s": self.cost.overhead_s, "cum_sim_time_s": self.cost.sim_time_s, "hypervolume": hv,
        })
        self._report(len(rows), hv)

    def _progress(self, batch: int, hv: float | None = None) -> dict:
        return {"evaluations": self.cost.evaluations, "crashes": self.cost.crashes,
                "hypervolume": self.hypervolume() if hv is None else hv, "batch_size": batch,
                "overhead_share": self.cost.overhead_share, "steps_used": self.cost.steps_used,
                "budget_evals": self.cfg.budget_evals, "budget_steps": self.cfg.budget_steps}

    def _report(self, batch: int, hv: float | None = None) -> None:
        self.on_progress(self._progress(batch, hv))

    def _add(self, row: Row) -> None:
        self.rows.append(row)
        self.cost.add(row.result, evaluation_time_s(row.result, self.cfg.time_model))
        self.observers.evaluation(row, self.cost)

    def _close_iteration(self, k: int, batch: int, hv: float) -> None:
        if self.observers:
            y = np.array([r.result.objectives for r in self.rows if r.result.feasible]).reshape(-1, N_OBJECTIVES)
            self.observers.iteration(k, self._progress(batch, hv), y[pareto_mask(y)] if len(y) else y)

    # -- resume ----------------------------------------------------------------------------------
    def _replay(self, archive: Archive):
        """Rebuild cost totals and optimizer state from the archive; return the unfinished iteration."""
        iters = archive.iterations()
        by_iter: dict[int, list[Row]] = {}
        for row in archive.rows():
            by_iter.setdefault(row.iteration, []).append(row)
        opt = self.optimizer
        pending = None
        for it in iters:
            k, rows = it["iteration"], by_iter.get(it["iteration"], [])
            x = theta_to_unit(np.array([r.theta for r in rows]))
            if opt.replay == "asks":
                with one_core():
                    asked = opt.ask(it["batch_size"])
                if asked.shape != x.shape or not np.allclose(unit_to_theta(asked), np.array([r.theta for r in rows])):
                    raise ArchiveError(f"{archive.path}: iteration {k} does not match a replay of {opt.name} with "
                                       f"seed {self.cfg.seed}; was it written by another version?")
            done = {r.batch_index: r for r in rows if r.done}
            for r in done.values():
                self._add(r)
            if it["finished"]:
                ordered = [done[i] for i in range(len(rows))]
                _, y, ok, steps, margin = self._xy(ordered)
                if opt.replay == "asks":
                    with one_core():
                        opt.tell(x, y, ok, steps, margin)
                self.cost.add_overhead(it["overhead_s"], it["overhead_steps"])
                self._last = (it["overhead_s"], it["sim_time_s"] / len(rows), len(rows))
                self._close_iteration(k, len(rows), it["hypervolume"])
            else:
                pending = (k, x, done, it["ask_overhead_s"])
        if opt.replay == "data":
            closed = {it["iteration"] for it in iters if it["finished"]}
            finished = [r for r in self.rows if r.iteration in closed]
            if finished:
                x, y, ok, steps, margin = self._xy(finished)
                with one_core():
                    opt.tell(x, y, ok, steps, margin)
        return pending

    # -- the re-evaluation stage -----------------------------------------------------------------
    def _reevaluate(self, archive: Archive) -> None:
        """Drive every row of the optimizer's table again on ``self.reevaluation``'s episodes (one
        evaluation per row), committing each to the archive; rows re-evaluated before (a resumed
        run) are not driven again. The table then rests on these results."""
        episodes = self.reevaluation = _startable(self.scenario, len(self.reevaluation))
        done = archive.reevaluations(episodes)
        thetas = [np.array(row.theta) for row in self._optimizer_table().rows]
        todo = [th for th in thetas if theta_key(th) not in done]
        self.reevaluated = {k: v for k, v in done.items() if k in {theta_key(th) for th in thetas}}
        total = len(thetas)
        self.on_reevaluation(len(self.reevaluated), total, len(episodes))
        if not todo:
            return
        self._executor = make_executor(self.cfg.backend, self.scenario_path, self.cfg.workers, self.cfg.address,
                                       self._stop, episodes, self.perturbation_json)
        try:
            for i, result in self._executor.run(np.array(todo)):
                result = _checked(result)
                archive.record_reevaluation(todo[i], episodes, result)
                self.reevaluated[theta_key(todo[i])] = result
                self.on_reevaluation(len(self.reevaluated), total, len(episodes))
        except BaseException:
            self._close_executor(abort=True)
            raise
        self._close_executor(abort=self.stopping)

    # -- output ----------------------------------------------------------------------------------
    def _finish(self, archive: Archive, resumed: int) -> CalibrationSummary:
        table = self.table()
        table.save(self.files.table)
        history = archive.iterations()
        pending = sum(not r.done for r in archive.rows())
        archive.close()
        return CalibrationSummary(
            scenario=self.scenario.id, optimizer=self.cfg.optimizer, seed=self.cfg.seed,
            evaluations=self.cost.evaluations, crashes=self.cost.crashes, hypervolume=self.hypervolume(),
            steps_used=self.cost.steps_used, overhead_share=self.cost.overhead_share, iterations=len(history),
            pareto_points=len(table.rows), table=str(self.files.table), archive=str(self.files.archive),
            resumed_evaluations=resumed, stopped=self.stopping, stop_reason=self.stop_reason, pending=pending,
            fallbacks=sum(bool(it["notes"]) for it in history), reevaluation_episodes=len(self.reevaluation),
            reevaluated_rows=len(self.reevaluated),
            reevaluation_crashes=sum(not r.feasible for r in self.reevaluated.values()), history=history,
        )

    def table(self) -> ParetoTable:
        """The Pareto table of the evaluations finished so far (see ``build_table``); once every row
        is re-evaluated, the table of the re-evaluated rows (their fronts, objectives and spreads
        over the re-evaluation's episodes; a row that crashed there is left out)."""
        table = self._optimizer_table()
        keys = [theta_key(row.theta) for row in table.rows]
        if not self.reevaluation or not keys or not all(k in self.reevaluated for k in keys):
            return table
        rows = [Row(-1, i, np.array(row.theta), True, self.reevaluated[k]) for i, (row, k) in
                enumerate(zip(table.rows, keys, strict=True))]
        return self._optimizer_table(rows, Reevaluation(episodes=list(self.reevaluation), candidates=len(rows),
                                                        crashed=sum(not r.result.feasible for r in rows)))

    def _optimizer_table(self, reevaluated: list[Row] | None = None,
                         reevaluation: Reevaluation | None = None) -> ParetoTable:
        """The table of the optimizer's evaluations, or with ``reevaluated`` rows in their place."""
        return build_table(self.scenario, self.digest, self.policy_hash, self.situation_names,
                           self.episodes if reevaluation is None else reevaluation.episodes, self.rows,
                           self.cfg.optimizer, self.cfg.seed, Budget(steps=self.cfg.budget_steps,
                                                                     evals=self.cfg.budget_evals),
                           str(self.files.archive), table_rows_from=reevaluated, reevaluation=reevaluation,
                           perturbation=None if self.perturbation.nominal else self.perturbation.model_dump())


def _startable(scenario, count: int) -> tuple[int, ...]:
    """The re-evaluation's episodes: the first ``count`` seeds from 0 on which the world can start."""
    from adaptive_mpc.sim.simulation import make_simulation, startable_seeds

    return startable_seeds(make_simulation(scenario), count)  # a start does not depend on the car


def _release(archive: Archive) -> None:
    """Close an archive after a failure; one this run created and left without a result is removed."""
    if archive.created and not archive.holds_results():
        archive.discard()
    else:
        archive.close()


def _checked(r: EvaluationResult) -> EvaluationResult:
    """A feasible result must carry finite objectives; one that does not is a crash (nan_state)."""
    if r.feasible and not all(math.isfinite(v) for v in r.objectives):
        detail = f"objectives {r.objectives} are not finite" + (f"; {r.detail}" if r.detail else "")
        return replace(r, objectives=(math.nan,) * len(r.objectives), feasible=False, reason=Reason.NAN_STATE.value,
                       detail=detail)
    return r


def calibrate(cfg: CalibrationSettings, on_progress: ProgressFn | None = None,
              observers: Sequence[CalibrationObserver] = ()) -> CalibrationSummary:
    """Calibrate one scenario: ask -> evaluate (archived one by one) -> tell until the budget is spent,
    then the re-evaluation stage where the world has episodes, and write the Pareto table.

    Args:
        cfg: the calibration's settings (scenario, optimizer, seed, budget, files, executor).
        on_progress: called after every evaluation and every iteration with the totals so far
            (evaluations, crashes, hypervolume, batch size, overhead share, steps used, budgets).
        observers: see every finished evaluation and every closed iteration (e.g. the rerun
            recording), replayed ones of a resumed run first.

    Returns:
        The summary; the table is at ``summary.table``, the archive at ``summary.archive``.

    Raises:
        InputError: a scenario that does not load (``ScenarioError``); settings that do not fit
            it, such as re-evaluation without episodes or no default theta to start from
            (``ConfigError``); an archive that exists without ``resume``, or that belongs to
            another run or is damaged (``ArchiveError``).
        StateError: the archive in use by another run, no Ray cluster at ``cfg.address``.
        KeyboardInterrupt: an interrupt before any result was archived (an archive the run
            created is removed); a later one ends the run, which returns what is done.
    """
    return Calibration(cfg, on_progress, observers).run()
