"""The one runner of many resumable runs (``sim.runner``): a cached run is not driven again, a killed
batch resumes from what it committed, Ctrl-C drops the queued runs and keeps the finished ones, the
pool's workers leave Ctrl-C to the parent and die with it, and a key stays the same bytes."""

import ctypes
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adaptive_mpc.errors import AdaptiveMPCError, InputError
from adaptive_mpc.sim import runner
from adaptive_mpc.sim.runner import RunCache, run_key, run_tasks, worker_pool

from ..conftest import ROOT

TASKS = [(i,) for i in range(6)]


def _square(spec: tuple, task: tuple) -> dict:
    """A toy run: spec = (folder, tag[, seconds]); leaves a mark in the folder once it has finished."""
    folder, tag, *rest = spec
    if rest:
        time.sleep(rest[0])
    (Path(folder) / f"ran-{task[0]}").write_text(tag)
    return {"square": task[0] ** 2, "tag": tag}


def _interrupted_at_2(spec: tuple, task: tuple) -> dict:
    if task[0] == 2:
        raise KeyboardInterrupt
    return _square(spec, task)


def _ran(folder: Path) -> set[int]:
    return {int(p.name.removeprefix("ran-")) for p in folder.glob("ran-*")}


def _keys(tasks) -> dict:
    return {t: run_key("toy", t) for t in tasks}


def _cached(cache: RunCache, tasks) -> set[int]:
    keys = _keys(tasks)
    return {t[0] for t in tasks if cache.get(keys[t]) is not None}


def test_a_cached_run_is_not_driven_again(tmp_path):
    cache = RunCache(tmp_path / "runs.sqlite")
    keys = _keys(TASKS)
    cache.put(keys[(3,)], {"square": -1, "tag": "cached"})
    results = run_tasks(_square, (str(tmp_path), "now"), TASKS, keys, cache, workers=1)
    assert _ran(tmp_path) == {0, 1, 2, 4, 5}
    assert results[(3,)] == {"square": -1, "tag": "cached"}
    assert results[(4,)] == {"square": 16, "tag": "now"}
    cache.close()


KILLED = """
import os, signal, sys
from pathlib import Path
from adaptive_mpc.sim.runner import RunCache, run_key, run_tasks

def killed_at_3(spec, task):
    if task[0] == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    Path(spec[0], f"ran-{task[0]}").write_text(spec[1])
    return {"square": task[0] ** 2, "tag": spec[1]}

tasks = [(i,) for i in range(6)]
cache = RunCache(sys.argv[1])
run_tasks(killed_at_3, (sys.argv[2], "killed"), tasks, {t: run_key("toy", t) for t in tasks}, cache, 1)
"""


def test_a_killed_batch_resumes_from_the_runs_it_committed(tmp_path):
    marks = tmp_path / "marks"
    marks.mkdir()
    proc = subprocess.run([sys.executable, "-c", KILLED, str(tmp_path / "runs.sqlite"), str(marks)],
                          check=False, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert _ran(marks) == {0, 1, 2}
    for p in marks.glob("ran-*"):
        p.unlink()
    cache = RunCache(tmp_path / "runs.sqlite")
    results = run_tasks(_square, (str(marks), "resumed"), TASKS, _keys(TASKS), cache, workers=1)
    assert _ran(marks) == {3, 4, 5}  # only what the killed batch had not finished
    assert [results[(i,)]["tag"] for i in range(6)] == ["killed"] * 3 + ["resumed"] * 3
    assert [results[(i,)]["square"] for i in range(6)] == [i * i for i in range(6)]
    cache.close()


def test_ctrl_c_in_this_process_keeps_the_finished_runs_and_drops_the_queued_ones(tmp_path):
    cache = RunCache(tmp_path / "runs.sqlite")
    with pytest.raises(KeyboardInterrupt):
        run_tasks(_interrupted_at_2, (str(tmp_path), "first"), TASKS, _keys(TASKS), cache, workers=1)
    assert _ran(tmp_path) == {0, 1}
    assert _cached(cache, TASKS) == {0, 1}
    cache.close()


def test_ctrl_c_in_the_pool_lets_the_runs_in_flight_finish_and_drops_the_queued_ones(tmp_path):
    tasks = [(i,) for i in range(12)]
    cache = RunCache(tmp_path / "runs.sqlite")

    def ctrl_c_after_the_first(done: int, total: int) -> None:
        if done >= 1:
            raise KeyboardInterrupt  # as a Ctrl-C reaches the parent's loop

    with pytest.raises(KeyboardInterrupt):
        run_tasks(_square, (str(tmp_path), "pool", 0.5), tasks, _keys(tasks), cache, 2, ctrl_c_after_the_first)
    ran = _ran(tmp_path)
    assert 1 <= len(ran) < len(tasks)  # the queued runs were dropped
    assert _cached(cache, tasks) == ran  # every run that finished is committed, those in flight too
    cache.close()


def _worker_state() -> tuple:
    """In a worker: is SIGINT ignored, the signal it gets when its parent dies, the initializer's mark."""
    pdeathsig = ctypes.c_int()
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(2, ctypes.byref(pdeathsig))  # 2 = PR_GET_PDEATHSIG
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN, pdeathsig.value, _MARK


_MARK = None


def _mark(value: str) -> None:
    global _MARK
    _MARK = value


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")
def test_pool_workers_leave_ctrl_c_to_the_parent_die_with_it_and_run_the_initializer():
    pool = worker_pool(1, _mark, ("set up",))
    try:
        ignores_sigint, pdeathsig, mark = pool.submit(_worker_state).result(timeout=120)
    finally:
        pool.shutdown()
    assert ignores_sigint and pdeathsig == signal.SIGKILL and mark == "set up"


def test_a_file_that_is_no_cache_is_refused_naming_it(tmp_path):
    path = tmp_path / "notes.sqlite"
    path.write_text("not a database, " * 100)
    with pytest.raises(InputError, match=re.escape(str(path))) as caught:
        RunCache(path)
    assert isinstance(caught.value, AdaptiveMPCError) and "not a run cache" in str(caught.value)


def test_a_run_key_is_the_same_bytes_as_before(monkeypatch):
    """Existing caches of validate and refine must keep hitting: the key of the same inputs never
    changes (dict order does not matter; non-JSON values by str)."""
    monkeypatch.setattr(runner, "__version__", "0.1.0")
    key = run_key("fixed", "abc", {"b": 1, "a": [2.5, None]}, 3, Path("x"))
    assert key == run_key("fixed", "abc", {"a": [2.5, None], "b": 1}, 3, "x")
    assert key == "a93e7140dc855535a6de38e21c381d01f17e8b741f49caca0ae6bd557525e196"  # validate._digest's, before the move


def _dies_on_3(spec: tuple, task: tuple) -> dict:
    """A run whose worker process dies (as under a segfault) on task 3."""
    import os

    if task[0] == 3:
        os._exit(1)
    return _square(spec, task)


def test_a_dying_worker_takes_down_only_its_own_run(tmp_path):
    pool = runner.WorkerPool(2)
    try:
        got = dict(pool.imap(_dies_on_3, [((str(tmp_path), "a"), t) for t in TASKS]))
    finally:
        pool.close()
    assert set(got) == {t[0] for t in TASKS} and got[3] is None  # reported as died, once run alone
    assert all(got[i].result()["square"] == i * i for i in got if i != 3)
    cache = RunCache(tmp_path / "c.sqlite")
    with pytest.raises(AdaptiveMPCError, match="died"):
        run_tasks(_dies_on_3, (str(tmp_path), "b"), TASKS, _keys(TASKS), cache, 2)
    assert _cached(cache, TASKS) <= {0, 1, 2, 4, 5} and 3 not in _cached(cache, TASKS)
    cache.close()


def test_a_stop_starts_no_more_runs_and_hands_back_those_in_flight(tmp_path):
    import threading

    stop = threading.Event()
    pool = runner.WorkerPool(2)
    got = []
    try:
        for i, fut in pool.imap(_square, [((str(tmp_path), "s", 0.3), t) for t in TASKS], stop):
            got.append(i)
            stop.set()
    finally:
        pool.close()
    assert 1 <= len(got) <= 2 and _ran(tmp_path) == set(got)  # the two in flight at most, nothing after

