"""ONE runner of many resumable runs: a content-keyed cache of finished runs, the key of a run, one
pool of spawned workers, and ``run_tasks``, which drives what the cache does not hold yet.

Who uses it: ``schedule.validate`` and ``schedule.refine`` run their closed-loop runs through
``run_tasks`` into a ``RunCache`` (keys by ``run_key``), so a killed validation or refinement
resumes and a second one reuses the runs; ``tuning.executors.ProcessExecutor`` (calibrate's
evaluations) and ``tuning.benchmark.run`` (a benchmark's calibrations) build their pools with
``worker_pool``. It knows nothing of tables or missions: a task is a plain tuple, a result a plain
JSON object, a key a digest the caller makes of what the run depends on.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import signal
import sqlite3
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from pathlib import Path

from adaptive_mpc import __version__
from adaptive_mpc.errors import InputError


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
        pool: a pool (``worker_pool``) to run in instead of one of this call's own; it stays open
            for the caller's next tasks.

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
        pool = worker_pool(min(workers, len(todo)))
    futures = {pool.submit(run, spec, task): task for task in todo}
    try:
        for future in as_completed(futures):
            task = futures[future]
            results[task] = value = future.result()
            cache.put(keys[task], value)
            if on_done is not None:
                on_done(len(results), total)
    except BaseException:  # Ctrl-C: the runs in flight finish, the queued ones are dropped
        for future in futures:
            future.cancel()
        try:
            pool.shutdown(wait=True, cancel_futures=True)
        finally:  # also where a second Ctrl-C cuts the wait short
            _keep_finished(futures, results, keys, cache)
        raise
    if own:
        pool.shutdown(wait=True)
    return results


def _keep_finished(futures: dict[Future, tuple], results: dict, keys: dict[tuple, str], cache: RunCache) -> None:
    """Commit the runs that finished while the pool stopped, so that a rerun does not drive them again."""
    for future, task in futures.items():
        if task not in results and future.done() and not future.cancelled() and future.exception() is None:
            cache.put(keys[task], future.result())
