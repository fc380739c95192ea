"""A calibration killed with SIGKILL in a real subprocess resumes and keeps every committed evaluation."""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate
from tests.conftest import DATA

SLOW = str(DATA / "dtlz2_slow.toml")


def _done_rows(archive: Path) -> list[tuple]:
    if not archive.exists():
        return []
    db = sqlite3.connect(archive)
    try:
        return db.execute("SELECT iteration, batch_index, theta, j1, j2, j3, feasible, reason, steps FROM evaluations "
                          "WHERE status='done' ORDER BY iteration, batch_index").fetchall()
    except sqlite3.OperationalError:  # schema not written yet
        return []
    finally:
        db.close()


def _kill_after(cmd: list[str], archive: Path, n_done: int, guard_s: float = 300) -> list[tuple]:
    """SIGKILL once the archive has ``n_done`` evaluations done (``guard_s``: a guard that fails the
    test where that never comes, not a measurement)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    guard = time.monotonic() + guard_s
    try:
        while len(_done_rows(archive)) < n_done:
            assert proc.poll() is None, "the calibration ended before it could be killed"
            if time.monotonic() > guard:
                pytest.fail(f"the calibration never had {n_done} evaluations done")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    return _done_rows(archive)


@pytest.mark.parametrize("optimizer, budget, kill_at", [("Rand", 24, 9), ("TSEMO-1-C", 10, 7)])
def test_killed_calibration_resumes_without_loss(tmp_path, optimizer, budget, kill_at):
    table, archive = tmp_path / "t.json", tmp_path / "t.sqlite"
    cmd = [sys.executable, "-m", "adaptive_mpc.cli", "calibrate", "--scenario", SLOW, "--optimizer", optimizer,
           "--budget-evals", str(budget), "--backend", "serial", "--batch-size", "4", "--out", str(table),
           "--no-progress"]
    before = _kill_after(cmd, archive, kill_at)
    assert kill_at <= len(before) < budget
    s = calibrate(CalibrationSettings(scenario=SLOW, optimizer=optimizer, budget_evals=budget, out=table,
                                    resume=True, backend="serial", batch_size=4))
    after = _done_rows(archive)
    assert s.resumed_evaluations == len(before)
    assert s.evaluations == budget == len(after)
    assert after[: len(before)] == before  # nothing committed was lost or rewritten
    if optimizer == "Rand":  # deterministic: the resumed run is the uninterrupted one
        ref = calibrate(CalibrationSettings(scenario=SLOW, optimizer=optimizer, budget_evals=budget, batch_size=4,
                                          out=tmp_path / "ref" / "t.json", backend="serial"))
        assert [r[2] for r in _done_rows(Path(ref.archive))] == [r[2] for r in after]
