"""SIGINT and SIGTERM stop a calibration cleanly: no new points, the table of what is done, a
resume command, exit 130 / 143, and no worker process left behind."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate
from tests.conftest import DATA

SLOW = str(DATA / "dtlz2_slow.toml")


def _counts(archive: Path) -> tuple[int, int]:
    if not archive.exists():
        return 0, 0
    db = sqlite3.connect(f"{archive.resolve().as_uri()}?mode=ro", uri=True)
    try:
        rows = dict(db.execute("SELECT status, COUNT(*) FROM evaluations GROUP BY status").fetchall())
    except sqlite3.OperationalError:
        return 0, 0
    finally:
        db.close()
    return rows.get("done", 0), rows.get("pending", 0)


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text().split()
        out |= {int(c) for c in text}
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"


def _start(tmp_path, backend: str, budget: int, workers: int = 2):
    table = tmp_path / "t.json"
    cmd = [sys.executable, "-m", "adaptive_mpc.cli", "calibrate", "--scenario", SLOW, "--optimizer", "Rand",
           "--budget-evals", str(budget), "--backend", backend, "--batch-size", "8", "--out", str(table),
           "--no-progress", *(["--workers", str(workers)] if backend == "process" else [])]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), table


def _wait_for(proc, archive: Path, n_done: int, guard_s: float = 300) -> None:
    """Until the archive has ``n_done`` evaluations done; the test fails if the run ends first or that
    never comes (``guard_s``: a guard, not a measurement)."""
    guard = time.monotonic() + guard_s
    while _counts(archive)[0] < n_done:
        assert proc.poll() is None, proc.communicate()
        if time.monotonic() > guard:
            pytest.fail(f"the run never had {n_done} evaluations done")
        time.sleep(0.05)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads child processes from /proc")
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_process_backend_cleanly(tmp_path, signum, code):
    proc, table = _start(tmp_path, "process", budget=40)
    archive = table.with_suffix(".sqlite")
    try:
        _wait_for(proc, archive, 4)
        children = _children(proc.pid)
        assert len(children) >= 2  # the two workers (and spawn's resource tracker)
        os.kill(proc.pid, signum)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, stderr
    text = " ".join(stderr.split())
    assert f"stopped by {signal.Signals(signum).name}" in text and "--resume" in text, text
    done, _ = _counts(archive)
    assert 4 <= done < 40
    assert load_table(table).evaluations == done  # the table holds what is done
    guard = time.monotonic() + 60  # the workers die with their parent: wait for that event, not a time
    while any(_alive(c) for c in children) and time.monotonic() < guard:
        time.sleep(0.1)
    assert not [c for c in children if _alive(c)], "worker processes outlived the calibration"
    # the printed command continues the run; pending points are evaluated first
    s = calibrate(CalibrationSettings(scenario=SLOW, optimizer="Rand", budget_evals=40, batch_size=8, resume=True,
                                    backend="serial", out=table))
    assert s.resumed_evaluations == done and s.evaluations == 40 and s.pending == 0 and not s.stopped


def test_a_second_signal_abandons_the_evaluations_in_flight(tmp_path):
    proc, table = _start(tmp_path, "serial", budget=40)
    archive = table.with_suffix(".sqlite")
    try:
        _wait_for(proc, archive, 2)
        os.kill(proc.pid, signal.SIGTERM)
        time.sleep(0.05)
        os.kill(proc.pid, signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    done, pending = _counts(archive)
    assert pending > 0 and load_table(table).evaluations == done
    text = " ".join(stderr.split())
    assert "SIGTERM again: abandoning the evaluations in flight" in text and "--resume" in text, text


def test_request_stop_in_the_library_keeps_unstarted_points_pending(tmp_path):
    from adaptive_mpc.tuning.calibrate import Calibration

    seen = []

    def on_progress(p):
        seen.append(p["evaluations"])
        if p["evaluations"] == 3:
            run.request_stop()

    run = Calibration(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=20, batch_size=8,
                                        backend="serial", out=tmp_path / "t.json"), on_progress)
    s = run.run()
    assert s.stopped and s.evaluations == 3 and s.pending == 5 and s.iterations == 1
    assert load_table(s.table).evaluations == 3
