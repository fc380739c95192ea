"""Executors run a batch of evaluations: in this process, on local processes, or on a Ray cluster.

Each worker loads the scenario and builds its evaluator (and so its MPC solver) once. A worker that
raises yields an evaluation with reason ``exception``; a worker process that dies is replaced, the
evaluations it may have held are rerun one at a time, and the one that kills a worker again is
recorded as ``exception``. ``run`` yields (index, result) as evaluations finish.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.evaluator import make_evaluator
from adaptive_mpc.sim.objectives import EvaluationResult, Reason

BACKENDS = ("process", "serial", "ray")


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def failed(theta, detail: str) -> EvaluationResult:
    return EvaluationResult(tuple(float(v) for v in theta), (np.nan,) * 3, False, Reason.EXCEPTION.value, 0, 0.0,
                            np.nan, np.nan, detail)


def _describe(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(exc)).strip()


_worker_evaluator = None


def _worker_init(scenario_path: str) -> None:
    global _worker_evaluator
    _worker_evaluator = make_evaluator(load_scenario(scenario_path)[0])


def _worker_evaluate(theta) -> EvaluationResult:
    return _worker_evaluator.evaluate(theta)


class SerialExecutor:
    """Evaluations one after the other in this process."""

    def __init__(self, scenario_path: str):
        self.workers = 1
        self._evaluator = make_evaluator(load_scenario(scenario_path)[0])

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        for i, th in enumerate(thetas):
            try:
                yield i, self._evaluator.evaluate(th)
            except Exception as exc:
                yield i, failed(th, _describe(exc))

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A pool of local worker processes (spawned: no forked CasADi or torch state)."""

    def __init__(self, scenario_path: str, workers: int | None = None):
        self.workers = workers or available_cores()
        self._scenario_path = scenario_path
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                   initargs=(self._scenario_path,))

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        queue = list(range(len(thetas)))
        suspects: list[int] = []  # in flight when a worker died: rerun alone
        while queue or suspects:
            # no more in flight than workers, so every in-flight evaluation is really running
            isolate = bool(suspects)
            source = suspects if isolate else queue
            limit = 1 if isolate else self.workers
            running: dict = {}
            broken = False
            while (source or running) and not broken:
                while source and len(running) < limit:
                    try:
                        fut = self._pool.submit(_worker_evaluate, thetas[source[0]])
                    except BrokenProcessPool:  # a worker died and the pool noticed first
                        broken = True
                        break
                    running[fut] = source.pop(0)
                if broken:
                    break
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = running.pop(fut)
                    outcome = self._outcome(fut, i, thetas, isolate)
                    if outcome is None:
                        broken = True
                        suspects.append(i)
                    else:
                        yield outcome
            if broken:
                # what finished before the pool broke is kept; the rest is suspect
                for fut, i in running.items():
                    outcome = self._outcome(fut, i, thetas, isolate) if fut.done() else None
                    if outcome is None:
                        suspects.append(i)
                    else:
                        yield outcome
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()

    @staticmethod
    def _outcome(fut, i: int, thetas: np.ndarray, isolate: bool) -> tuple[int, EvaluationResult] | None:
        """(index, result) of a finished future; None when its worker died and it must be rerun."""
        try:
            return i, fut.result()
        except BrokenProcessPool:
            if isolate:
                return i, failed(thetas[i], "the worker process died during this evaluation")
            return None
        except Exception as exc:
            return i, failed(thetas[i], _describe(exc))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor:
    """One actor per worker on a Ray cluster (``address``) or a local Ray instance (None)."""

    def __init__(self, scenario_path: str, workers: int | None = None, address: str | None = None):
        try:
            import ray
        except ImportError:
            raise RuntimeError("the ray backend needs the 'ray' extra: pip install 'adaptive-mpc[ray]'") from None
        self._ray = ray
        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     **({} if address else {"num_cpus": workers}))
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        text = load_scenario(scenario_path)[0].model_dump_json()

        @ray.remote(num_cpus=1, max_restarts=-1)
        class _Worker:
            def __init__(self, scenario_json: str):
                from adaptive_mpc.scenario import scenario_from_json

                self._evaluator = make_evaluator(scenario_from_json(scenario_json))

            def evaluate(self, theta):
                return self._evaluator.evaluate(theta)

        self._actors = [_Worker.remote(text) for _ in range(self.workers)]

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        ray = self._ray
        queue = list(range(len(thetas)))
        idle = list(self._actors)
        running = {}
        while queue or running:
            while queue and idle:
                i, actor = queue.pop(0), idle.pop()
                running[actor.evaluate.remote(thetas[i])] = (i, actor)
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                i, actor = running.pop(ref)
                idle.append(actor)  # a dead actor is restarted by Ray (max_restarts=-1)
                try:
                    yield i, ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    yield i, failed(thetas[i], f"the worker died during this evaluation: {type(exc).__name__}")
                except Exception as exc:
                    yield i, failed(thetas[i], _describe(getattr(exc, "cause", None) or exc))

    def close(self) -> None:
        for a in self._actors:
            self._ray.kill(a)


def make_executor(backend: str, scenario_path: str, workers: int | None = None, address: str | None = None):
    if backend == "serial":
        return SerialExecutor(scenario_path)
    if backend == "process":
        return ProcessExecutor(scenario_path, workers)
    if backend == "ray":
        return RayExecutor(scenario_path, workers, address)
    raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
