"""ONE runner of many resumable runs: a content-keyed cache of finished runs, the key of a run, one
pool of spawned workers, and ``run_tasks``, which drives what the cache does not hold yet.

Who uses it: ``schedule.validate`` and ``schedule.refine`` run their closed-loop runs through
``run_tasks`` into a ``RunCache`` (keys by ``run_key``), so a killed validation or refinement
resumes and a second one reuses the runs; ``tuning.executors.ProcessExecutor`` runs calibrate's
evaluations and re-evaluations in the same ``WorkerPool`` loop (bounded runs in flight, a dying
worker isolated, a stop event, Ctrl-C), its archive being its store; ``tuning.benchmark.run``
builds its pool of whole calibrations with ``worker_pool``. It knows nothing of tables or missions: a task is a plain tuple, a result a plain
JSON object, a key a digest the caller makes of what the run depends on.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import signal
import sqlite3
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from adaptive_mpc import __version__
from adaptive_mpc.errors import InputError, StateError


class RunCache:
    """Finished runs by key, in SQLite: committed one by one, so a killed batch loses at most the
    runs in flight."""

    def __init__(self, path: str | Path, table: str = "runs"):
        """Open (or create) the cache.

        Args:
            path: the SQLite file; created with its folder where missing (an archive may hold it).
            table: the SQL table of the runs in the file (several kinds of runs can share a file).

        Raises:
            InputError: ``path`` is not an SQLite file (the message names it).
        """
        self.path, self.table = Path(path), table
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path)
        try:
            self._db.execute(f"CREATE TABLE IF NOT EXISTS {table} (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._db.commit()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise InputError(f"--cache {self.path}: not a run cache ({exc})") from None

    def __enter__(self) -> RunCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def get(self, key: str) -> dict | None:
        """A finished run's result.

        Args:
            key: the run's key (``run_key``).

        Returns:
            The result stored under ``key``, or None where there is none.
        """
        row = self._db.execute(f"SELECT value FROM {self.table} WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def put(self, key: str, value: dict) -> None:
        """Store a finished run's result, committed at once (one that was there is replaced).

        Args:
            key: the run's key (``run_key``).
            value: its result, plain JSON data.
        """
        self._db.execute(f"INSERT OR REPLACE INTO {self.table} (key, value) VALUES (?, ?)",
                         (key, json.dumps(value)))
        self._db.commit()

    def close(self) -> None:
        """Close the file."""
        self._db.close()


def run_key(*parts) -> str:
    """A run's cache key: the SHA-256 of what it depends on and the package version (another release
    may drive the same inputs otherwise).

    Args:
        *parts: what the run's result depends on, JSON-serializable (others by ``str``); dict keys
            are sorted, so their order does not matter.

    Returns:
        The key as 64 hex digits.
    """
    return hashlib.sha256(json.dumps([__version__, *parts], sort_keys=True, default=str).encode()).hexdigest()


def worker_pool(workers: int, initializer: Callable[..., None] | None = None,
                initargs: tuple = ()) -> ProcessPoolExecutor:
    """Spawned worker processes (no forked CasADi, torch or Ray state) that leave Ctrl-C to the
    parent and, on Linux, die with it, so none outlives a killed run.

    Args:
        workers: how many processes.
        initializer: a module-level function each worker calls once after that, with ``initargs``
            (its own setup: build an evaluator, or take SIGINT back to stop gracefully).
        initargs: the initializer's arguments (picklable).

    Returns:
        The pool; the caller shuts it down.
    """
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_start_worker,
                               initargs=(initializer, initargs))


def _start_worker(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """A worker ignores SIGINT (a Ctrl-C reaches the whole process group; the parent decides and
    stops the pool), dies with its parent, then runs the caller's initializer."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    if initializer is not None:
        initializer(*initargs)


def _die_with_parent() -> None:
    """Linux: have the kernel SIGKILL this process when its parent dies (prctl PR_SET_PDEATHSIG)."""
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
        except OSError:
            pass


class WorkerPool:
    """Spawned workers (``worker_pool``) that run a module-level function over many items and hand
    each result back as it finishes: the one loop of every local pool of runs (validate, refine,
    calibrate's evaluations through ``tuning.executors.ProcessExecutor``).

    At most ``workers`` runs are in flight, so that each one really runs. A worker that dies (a
    segfault in a solver, the OOM killer) takes down only its own run: the runs in flight when the
    pool broke are run again one at a time on a new pool, and one whose worker dies alone is
    reported as such. ``stop`` set (by a signal handler) ends ``imap`` after the runs in flight.
    """

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()):
        """Start the workers.

        Args:
            workers: how many processes, >= 1.
            initializer: each worker's own setup, after ``worker_pool``'s (a module-level function).
            initargs: its arguments (picklable).
        """
        self.workers = workers
        self._setup = (initializer, initargs)
        self._pool = worker_pool(workers, initializer, initargs)
        #: the runs in flight: future -> item index (``drain`` waits for them after a Ctrl-C)
        self.in_flight: dict[Future, int] = {}

    def imap(self, fn: Callable, items: Sequence[tuple], stop: threading.Event | None = None
             ) -> Iterator[tuple[int, Future | None]]:
        """``fn(*items[i])`` for every item, in the workers.

        Args:
            fn: a module-level function.
            items: each run's arguments (picklable tuples).
            stop: set: no run is started any more; the runs in flight are still handed back.

        Yields:
            (i, the finished future) as each run ends — its ``result()`` or ``exception()`` is the
            run's — or (i, None) where the run's worker died while it ran alone.
        """
        queue, suspects = list(range(len(items))), []  # suspects: in flight when a worker died
        while queue or suspects:
            isolate = bool(suspects)
            source, limit = (suspects, 1) if isolate else (queue, self.workers)
            broken = False
            while (source or self.in_flight) and not broken:
                if stop is not None and stop.is_set():
                    queue.clear()
                    suspects.clear()
                while source and len(self.in_flight) < limit:
                    try:
                        self.in_flight[self._pool.submit(fn, *items[source[0]])] = source[0]
                    except BrokenProcessPool:  # a worker died and the pool noticed first
                        broken = True
                        break
                    source.pop(0)
                if broken:
                    break
                done, _ = wait(self.in_flight, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = self.in_flight.pop(fut)
                    if isinstance(fut.exception(), BrokenProcessPool):
                        if isolate:
                            yield i, None
                        else:
                            broken = True
                            suspects.append(i)
                    else:
                        yield i, fut
            if broken:  # what finished before the pool broke is kept; the rest is suspect
                for fut, i in list(self.in_flight.items()):
                    if fut.done() and not isinstance(fut.exception(), BrokenProcessPool):
                        yield i, fut
                    else:
                        suspects.append(i)
                self.in_flight.clear()
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = worker_pool(self.workers, *self._setup)

    def drain(self) -> list[tuple[int, Future]]:
        """After ``imap`` was interrupted (Ctrl-C): let the runs in flight finish.

        Returns:
            (i, future) of those that finished without an error.
        """
        running, self.in_flight = self.in_flight, {}
        wait(running)
        return [(i, fut) for fut, i in running.items() if not fut.cancelled() and fut.exception() is None]

    def close(self, abort: bool = False) -> None:
        """Stop the workers: after their runs (or killed, ``abort``), and wait for them to exit."""
        procs = list((self._pool._processes or {}).values())  # the pool offers no way to kill its workers
        if abort:
            for proc in procs:
                proc.kill()
        self._pool.shutdown(wait=True, cancel_futures=True)
        for proc in procs:
            proc.join(timeout=10)


def run_tasks(run: Callable[[tuple, tuple], dict], spec: tuple, tasks: Sequence[tuple], keys: dict[tuple, str],
              cache: RunCache, workers: int, on_done: Callable[[int, int], None] | None = None,
              pool: ProcessPoolExecutor | None = None) -> dict[tuple, dict]:
    """Every task's result: from the cache where it is there, the rest run and each committed to the
    cache as it finishes. Ctrl-C lets the runs in flight finish (their results are committed too)
    and drops the queued ones.

    Args:
        run: ``run(spec, task) -> result`` (plain JSON data); a module-level function, for spawned
            workers.
        spec: what every run shares (each worker builds its world from it once), picklable.
        tasks: the runs, each a tuple.
        keys: each task's cache key (``run_key``).
        cache: where finished runs are looked up and committed.
        workers: processes for the runs not cached; 1 (or a single run to do) runs them in this
            process.
        on_done: ``on_done(done, total)`` once with the cached ones, then after each run.
        pool: a ``WorkerPool`` to run in instead of one of this call's own; it stays open for the
            caller's next tasks.

    Returns:
        {task: result} for every task.

    Raises:
        KeyboardInterrupt: after a Ctrl-C, once the runs in flight have finished; what finished is
            in the cache. An exception a run raises propagates the same way.
    """
    results, todo = {}, []
    for task in tasks:
        found = cache.get(keys[task])
        if found is not None:
            results[task] = found
        else:
            todo.append(task)
    total = len(tasks)
    if on_done is not None:
        on_done(len(results), total)
    if pool is None and (workers == 1 or len(todo) <= 1):
        for task in todo:
            results[task] = value = run(spec, task)
            cache.put(keys[task], value)
            if on_done is not None:
                on_done(len(results), total)
        return results
    own = pool is None
    if own:
        pool = WorkerPool(min(workers, len(todo)))
    try:
        for i, future in pool.imap(run, [(spec, task) for task in todo]):
            if future is None:
                raise StateError(f"a worker process died running {todo[i]!r}, twice: not a run to retry")
            results[todo[i]] = value = future.result()  # a run's own exception propagates
            cache.put(keys[todo[i]], value)
            if on_done is not None:
                on_done(len(results), total)
    except BaseException:  # Ctrl-C: the runs in flight finish and are kept, the queued ones are dropped
        try:
            for i, future in pool.drain():
                cache.put(keys[todo[i]], future.result())
        finally:  # also where a second Ctrl-C cuts the wait short
            if own:
                pool.close()
        raise
    if own:
        pool.close()
    return results
