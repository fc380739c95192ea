"""Executors run a batch of evaluations: in this process, on local processes, or on a Ray cluster.

Each worker loads the scenario and builds its evaluator (and so its MPC solver) once. A worker that
raises yields an evaluation with reason ``exception``; a worker process that dies is replaced, the
evaluations it may have held are rerun one at a time, and the one that kills a worker again is
recorded as ``exception``. ``run`` yields (index, result) as evaluations finish.

A ``stop`` event (set by the calibration on a signal) keeps ``run`` from starting more evaluations;
those in flight finish and are yielded. ``close(abort=True)`` kills the workers at once instead.
Local workers are the one runner's (``sim.runner.WorkerPool``, the loop validate and refine run
in too): they ignore SIGINT and SIGTERM (a Ctrl-C reaches the whole process group; the parent decides) and on Linux die with their
parent, so none outlives a killed calibration.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from adaptive_mpc.errors import ConfigError, StateError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.evaluator import make_evaluator
from adaptive_mpc.sim.objectives import EvaluationResult, Reason
from adaptive_mpc.sim.runner import WorkerPool

BACKENDS = ("process", "serial", "ray")
RAY_CONNECT_TIMEOUT_S = 10.0


def available_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def failed(theta, detail: str) -> EvaluationResult:
    return EvaluationResult.failed(theta, Reason.EXCEPTION, detail)


def _describe(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(exc)).strip()


_worker_evaluator = None


def scenario_with_episodes(scenario_path: str, episodes: Sequence[int] | None = None):
    """The scenario at ``scenario_path``; with ``episodes``, its evaluations drive those episode
    seeds instead of its own (the re-evaluation stage)."""
    scenario = load_scenario(scenario_path)[0]
    if episodes is None:
        return scenario
    return scenario.model_copy(update={"calibration": scenario.calibration.model_copy(
        update={"episodes": [int(e) for e in episodes]})})


def _worker_init(scenario_path: str, episodes: Sequence[int] | None = None,
                 perturbation_json: str | None = None) -> None:
    """A calibration worker's setup, after ``worker_pool``'s (SIGINT ignored, dies with its
    parent): SIGTERM is the parent's too, and the evaluator is built once."""
    global _worker_evaluator
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _worker_evaluator = make_evaluator(scenario_with_episodes(scenario_path, episodes), perturbation_json)


def _worker_evaluate(theta) -> EvaluationResult:
    return _worker_evaluator.evaluate(theta)


class SerialExecutor:
    """Evaluations one after the other in this process."""

    def __init__(self, scenario_path: str, stop: threading.Event | None = None, episodes: Sequence[int] | None = None,
                 perturbation_json: str | None = None):
        self.workers = 1
        self._stop = stop or threading.Event()
        self._evaluator = make_evaluator(scenario_with_episodes(scenario_path, episodes), perturbation_json)

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        for i, th in enumerate(thetas):
            if self._stop.is_set():
                return
            try:
                yield i, self._evaluator.evaluate(th)
            except Exception as exc:
                yield i, failed(th, _describe(exc))

    def close(self, abort: bool = False) -> None:
        pass


class ProcessExecutor:
    """A pool of local worker processes (spawned: no forked CasADi or torch state): the one runner's
    ``WorkerPool``, each worker with its evaluator."""

    def __init__(self, scenario_path: str, workers: int | None = None, stop: threading.Event | None = None,
                 episodes: Sequence[int] | None = None, perturbation_json: str | None = None):
        self.workers = workers or available_cores()
        self._stop = stop or threading.Event()
        self._pool = WorkerPool(self.workers, _worker_init,
                                (scenario_path, None if episodes is None else [int(e) for e in episodes],
                                 perturbation_json))

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        for i, fut in self._pool.imap(_worker_evaluate, [(th,) for th in thetas], self._stop):
            if fut is None:
                yield i, failed(thetas[i], "the worker process died during this evaluation")
            elif fut.exception() is not None:
                yield i, failed(thetas[i], _describe(fut.exception()))
            else:
                yield i, fut.result()

    def close(self, abort: bool = False) -> None:
        self._pool.close(abort)


#: how many times an evaluation runs before a worker that dies under it counts as its failure
RAY_TRIES = 3
#: a worker Ray is restarting is asked again after this; none available this long stops the run
UNAVAILABLE_BACKOFF_S = 0.5
UNAVAILABLE_STOP_S = 120.0
#: the cluster's head (its GCS) unreachable this long: the calibration stops after the evaluations
#: in flight (Ray itself ends a driver that has lost its GCS for 60 s)
HEAD_LOST_AFTER_S = 5.0


class RayExecutor:
    """One actor per worker on a Ray cluster (``address``) or a local Ray instance (None)."""

    def __init__(self, scenario_path: str, workers: int | None = None, address: str | None = None,
                 stop: threading.Event | None = None, episodes: Sequence[int] | None = None,
                 perturbation_json: str | None = None):
        self._ray = ray = start_ray(address, workers)
        self._stop = stop or threading.Event()
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        text = scenario_with_episodes(scenario_path, episodes).model_dump_json()

        @ray.remote(num_cpus=1, max_restarts=-1)
        class _Worker:
            def __init__(self, scenario_json: str, perturbation: str | None):
                from adaptive_mpc.scenario import scenario_from_json

                self._evaluator = make_evaluator(scenario_from_json(scenario_json), perturbation)

            def evaluate(self, theta):
                return self._evaluator.evaluate(theta)

        self._actors = [_Worker.remote(text, perturbation_json) for _ in range(self.workers)]
        self.reruns = 0  # evaluations asked again because their worker died or was restarting
        #: why the run was stopped from here (the cluster's head gone); "" while it was not
        self.stop_reason = ""
        self._closed = threading.Event()
        if address is not None:
            hostport = ray.get_runtime_context().gcs_address
            threading.Thread(target=self._watch_head, args=(hostport, address), daemon=True).start()

    def _watch_head(self, hostport: str, address: str) -> None:
        """Poll the GCS's port every second; unreachable for ``HEAD_LOST_AFTER_S``: stop the run
        after the evaluations in flight (they go on on the worker nodes' live actors)."""
        host, _, port = hostport.rpartition(":")
        lost_since = None
        while not self._closed.wait(1.0):
            try:
                socket.create_connection((host, int(port)), timeout=1.0).close()
                lost_since = None
            except OSError:
                lost_since = lost_since or time.monotonic()
                if time.monotonic() - lost_since >= HEAD_LOST_AFTER_S:
                    self.stop_reason = (f"the Ray cluster's head at {address} is gone (its GCS at {hostport} has not "
                                        f"answered for {HEAD_LOST_AFTER_S:g} s)")
                    self._stop.set()
                    return

    def run(self, thetas: np.ndarray) -> Iterator[tuple[int, EvaluationResult]]:
        """Each theta's result as it finishes. An evaluation whose worker died (its node lost, its
        process killed) is no result of the theta's: it runs again on another worker, up to
        ``RAY_TRIES`` times, and only then is it recorded as failed. A worker that died is given
        work again only when no other is free; while Ray restarts it (``ActorUnavailableError``)
        the evaluation waits and is tried again, not counted. No worker available for
        ``UNAVAILABLE_STOP_S``: the run stops (``stop_reason``)."""
        ray = self._ray
        unavailable = getattr(ray.exceptions, "ActorUnavailableError", ())
        queue = list(range(len(thetas)))
        tries = dict.fromkeys(queue, 0)
        healthy, suspect = list(self._actors), []  # suspect: (actor, not before this monotonic time)
        running: dict = {}
        waiting_since = None
        while queue or running:
            if self._stop.is_set():
                queue.clear()
            now = time.monotonic()
            while queue and (healthy or (suspect and not running and suspect[0][1] <= now)):
                actor = healthy.pop() if healthy else suspect.pop(0)[0]
                i = queue.pop(0)
                tries[i] += 1
                running[actor.evaluate.remote(thetas[i])] = (i, actor)
            if not running:
                if not queue:
                    break
                waiting_since = waiting_since or now  # every worker is restarting: wait for one
                if now - waiting_since > UNAVAILABLE_STOP_S:
                    self.stop_reason = f"no Ray worker has been available for {UNAVAILABLE_STOP_S:g} s"
                    self._stop.set()
                    continue
                time.sleep(max(0.0, min(a[1] for a in suspect) - now) if suspect else 0.1)
                continue
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                i, actor = running.pop(ref)
                try:
                    result = ray.get(ref)
                except unavailable:  # restarting: not this theta's doing
                    suspect.append((actor, time.monotonic() + UNAVAILABLE_BACKOFF_S))
                    tries[i] -= 1
                    queue.insert(0, i)
                    self.reruns += 1
                    continue
                except ray.exceptions.RayActorError as exc:
                    suspect.append((actor, time.monotonic()))
                    if tries[i] < RAY_TRIES and not self._stop.is_set():
                        queue.insert(0, i)  # the same evaluation, on the next free worker
                        self.reruns += 1
                        continue
                    yield i, failed(thetas[i], f"the worker died during this evaluation, {tries[i]} times: "
                                               f"{type(exc).__name__}")
                    continue
                except Exception as exc:
                    healthy.append(actor)
                    yield i, failed(thetas[i], _describe(getattr(exc, "cause", None) or exc))
                    continue
                waiting_since = None
                healthy.append(actor)
                yield i, result

    def close(self, abort: bool = False) -> None:
        self._closed.set()
        if self.stop_reason:  # no head to ask: the actors end with the cluster
            return
        for a in self._actors:
            self._ray.kill(a)


#: Ray's switch between single-machine and cluster addressing: off, every process of a local
#: instance binds to the loopback address (on, as by default on Linux, Ray takes the address by
#: which the machine reaches the internet, even for an instance no other machine joins)
LOCAL_RAY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def start_ray(address: str | None, workers: int | None):
    """The ray module, connected to the cluster at ``address`` (checked first) or to a local Ray
    instance of ``workers`` CPUs on the loopback address (``LOCAL_RAY_ENV``, where ray is imported
    here first); a connection already made is kept."""
    if address is None and "ray" not in sys.modules:
        os.environ.setdefault(LOCAL_RAY_ENV, "0")
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray backend needs the 'ray' extra: pip install 'adaptive-mpc[ray]'") from None
    if address is not None:
        check_ray_address(address)
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 **({} if address else {"num_cpus": workers}))
    return ray


def ray_as_completed(ray, items: Sequence, submitters: Sequence[Callable], stop: threading.Event | None = None
                     ) -> Iterator[tuple[int, object]]:
    """(index, object ref) of each of ``items`` as its Ray call finishes: each item goes to a free
    submitter (a remote function or actor method; one item in flight per submitter), in order; once
    ``stop`` is set no further item starts and those in flight are still yielded."""
    queue = list(range(len(items)))
    free = list(submitters)
    running = {}
    while queue or running:
        if stop is not None and stop.is_set():
            queue.clear()
        while queue and free:
            i, submit = queue.pop(0), free.pop()
            running[submit(items[i])] = (i, submit)
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            i, submit = running.pop(ref)
            free.append(submit)
            yield i, ref


def check_ray_address(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Refuse a Ray address that is malformed or where nothing answers, within ``timeout_s``
    (``ray.init`` itself retries an unreachable address for many minutes)."""
    if address in ("auto", "local"):
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"Ray address {address!r} is not HOST:PORT, ray://HOST:PORT, 'auto' or 'local'")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise StateError(f"no Ray cluster answers at {address!r}: {exc.strerror or exc}") from None


def make_executor(backend: str, scenario_path: str, workers: int | None = None, address: str | None = None,
                  stop: threading.Event | None = None, episodes: Sequence[int] | None = None,
                  perturbation_json: str | None = None):
    """An executor for ``backend``; ``stop`` (an event) keeps it from starting more evaluations;
    ``episodes`` replaces the scenario's own episode seeds; ``perturbation_json`` (a
    ``sim.perturbation.Perturbation`` as JSON) drives a perturbed car."""
    if backend == "serial":
        return SerialExecutor(scenario_path, stop, episodes, perturbation_json)
    if backend == "process":
        return ProcessExecutor(scenario_path, workers, stop, episodes, perturbation_json)
    if backend == "ray":
        return RayExecutor(scenario_path, workers, address, stop, episodes, perturbation_json)
    raise ConfigError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
