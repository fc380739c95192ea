"""The archive is one file, has one writer, is never written before it is known to be an archive,
and a run that fails early leaves nothing behind that blocks the next attempt."""

import hashlib
import json
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.archive import Archive, ArchiveBusyError, ArchiveError, inspect
from adaptive_mpc.tuning.calibrate import Calibration, CalibrationSettings, calibrate
from tests.conftest import DATA
from tests.extras import needs

runner = CliRunner()
SLOW = str(DATA / "dtlz2_slow.toml")


def _cli(tmp_path, *args):
    return runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--budget-evals", "6",
                               "--backend", "serial", "--no-progress", *args])


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _start_slow(table: Path, budget: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "adaptive_mpc.cli", "calibrate", "--scenario", SLOW, "--optimizer", "Rand",
           "--budget-evals", str(budget), "--backend", "serial", "--batch-size", "4", "--out", str(table),
           "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_done(proc: subprocess.Popen, archive: Path, n: int, guard_s: float = 300) -> None:
    """Until the archive has ``n`` evaluations done; the test fails if the run ends first or that
    never comes (``guard_s``: a guard, not a measurement)."""
    guard = time.monotonic() + guard_s
    while not archive.exists() or _done(archive) < n:
        if proc.poll() is not None or time.monotonic() > guard:
            pytest.fail(f"the run {'ended' if proc.poll() is not None else 'runs'} and never had {n} evaluations done")
        time.sleep(0.05)


def _done(archive: Path) -> int:
    db = sqlite3.connect(f"{archive.resolve().as_uri()}?mode=ro", uri=True)
    try:
        return db.execute("SELECT COUNT(*) FROM evaluations WHERE status='done'").fetchone()[0]
    except sqlite3.OperationalError:
        return 0
    finally:
        db.close()


@pytest.mark.parametrize("args, fragment", [
    (["--out", "{d}/x.sqlite"], "must be a .json file"),
    (["--out", "{d}/y.json", "--archive", "{d}/y.json"], "are one file"),
    (["--out", "{d}/y.json", "--archive", "{d}/./sub/../y.json"], "are one file"),
    (["--out", "{d}/z.json", "--archive", "{d}/z-archive.json"], "is an SQLite file"),
    (["--out", "{d}"], "is a directory"),
    (["--out", "{d}/t.json", "--archive", "{d}"], "is a directory"),
    (["--out", "/proc/adaptive-mpc-test/t.json"], "cannot write there"),
    (["--out", "{d}/t.json", "--plot", "/proc/adaptive-mpc-test/c.png"], "cannot write there"),
    (["--out", "{d}/t.json", "--rerun", "/proc/adaptive-mpc-test/c.rrd"], "cannot write there"),
    (["--out", "{d}/file.txt/t.json"], "cannot write there"),
])
def test_bad_output_paths_are_refused_before_any_work(tmp_path, args, fragment):
    (tmp_path / "file.txt").write_text("a file, not a directory")
    (tmp_path / "sub").mkdir()
    before = sorted(p.name for p in tmp_path.iterdir())
    res = _cli(tmp_path, *(a.format(d=tmp_path) for a in args))
    assert res.exit_code == 2 and fragment in " ".join(res.output.split()), res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no archive, no table, no .tmp


def test_a_copy_of_the_archive_alone_holds_every_committed_evaluation(tmp_path):
    """The main file holds every commit (no -wal to lose): copied while the run is killed -9 in the
    middle, the copy resumes with all evaluations that were committed."""
    table, archive = tmp_path / "t.json", tmp_path / "t.sqlite"
    proc = _start_slow(table, 20)
    try:
        _wait_done(proc, archive, 7)
        proc.kill()
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    committed = _done(archive)
    copy = tmp_path / "copy" / "t.sqlite"
    copy.parent.mkdir()
    shutil.copy(archive, copy)  # the main file only: no -journal, no lock
    s = calibrate(CalibrationSettings(scenario=SLOW, optimizer="Rand", budget_evals=20, batch_size=4, resume=True,
                                    backend="serial", out=copy.with_suffix(".json"), archive=copy))
    assert committed >= 7 and s.resumed_evaluations == committed and s.evaluations == 20


def test_a_wal_archive_without_its_wal_file_names_the_missing_file(tmp_path):
    """Archives of earlier versions were WAL files; a copy without its -wal holds no tables yet."""
    from adaptive_mpc.tuning.archive import SCHEMA

    live = tmp_path / "live.sqlite"
    conn = sqlite3.connect(live)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.executescript(SCHEMA)
    conn.commit()
    copy = tmp_path / "copy.sqlite"
    shutil.copy(live, copy)  # while the writer is open: the schema is still only in live.sqlite-wal
    conn.close()
    with pytest.raises(ArchiveError, match=r"WAL mode and its copy.sqlite-wal file is missing"):
        inspect(copy)


def test_a_second_writer_is_refused_up_front_naming_the_holder(tmp_path):
    table, archive = tmp_path / "t.json", tmp_path / "t.sqlite"
    proc = _start_slow(table, 40)
    try:
        _wait_done(proc, archive, 2)
        before = _done(archive)
        res = runner.invoke(app, ["calibrate", "--scenario", SLOW, "--optimizer", "Rand", "--budget-evals", "40",
                                  "--backend", "serial", "--batch-size", "4", "--out", str(table), "--resume",
                                  "--no-progress"])
        assert res.exit_code == 2, res.output
        text = " ".join(res.output.split())
        assert "in use by process" in text and f"process {proc.pid} " in text, text
        assert proc.poll() is None  # the running calibration goes on undisturbed
        _wait_done(proc, archive, before + 1)
    finally:
        proc.kill()
        proc.wait()
    # the holder is gone (killed): its lock went with it, and the archive resumes
    s = calibrate(CalibrationSettings(scenario=SLOW, optimizer="Rand", budget_evals=12, batch_size=4, resume=True,
                                    backend="serial", out=table))
    assert s.evaluations >= 12


def test_the_lock_is_exclusive_within_a_process_too(tmp_path):
    a = Archive.create(tmp_path / "a.sqlite", {"scenario_id": "x"})
    try:
        with pytest.raises(ArchiveBusyError, match="in use by process"):
            Archive.open(tmp_path / "a.sqlite", {"scenario_id": "x"})
    finally:
        a.close()
    assert not (tmp_path / "a.sqlite.lock").exists()
    Archive.open(tmp_path / "a.sqlite", {"scenario_id": "x"}).close()


def test_a_running_calibrations_archive_can_be_read_as_a_snapshot(tmp_path):
    """Archive.read (the benchmark's analysis) takes no lock: it reads what a live run has committed,
    and the run goes on writing."""
    from adaptive_mpc.sim.objectives import EvaluationResult

    path = tmp_path / "a.sqlite"
    live = Archive.create(path, {"scenario_id": "x"})
    try:
        live.begin_iteration(0, np.zeros((2, 5)), 0.1, "Rand", 0, [])
        live.record(0, 0, EvaluationResult((0.0,) * 5, (1.0, 2.0, 3.0), True, "ok", 10, 0.5, 0.0, 0.0))
        snap = Archive.read(path)
        assert [r.done for r in snap.rows()] == [True, False] and snap.meta() == {"scenario_id": "x"}
        live.record(0, 1, EvaluationResult((0.0,) * 5, (1.0, 2.0, 3.0), True, "ok", 10, 0.5, 0.0, 0.0))
        assert [r.done for r in snap.rows()] == [True, False]  # a snapshot: later writes are not in it
        snap.close()
        assert [r.done for r in Archive.read(path).rows()] == [True, True]
        with pytest.raises(ArchiveBusyError):
            Archive.open(path, {})
    finally:
        live.close()


def test_another_programs_sqlite_file_is_refused_without_being_written(tmp_path):
    other = tmp_path / "other.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE notes (id INTEGER PRIMARY KEY, text TEXT)")
    db.execute("INSERT INTO notes (text) VALUES ('keep me')")
    db.commit()
    db.close()
    digest = _digest(other)
    res = _cli(tmp_path, "--out", str(tmp_path / "t.json"), "--archive", str(other), "--resume")
    assert res.exit_code == 2 and "is not a calibration archive" in res.output
    assert _digest(other) == digest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.sqlite"]  # no -wal, -shm, lock or table


@pytest.mark.parametrize("content, fragment", [(b"hello, not a database", "not an SQLite file"),
                                               (b"", "not an SQLite file")])
def test_a_file_that_is_no_database_is_refused(tmp_path, content, fragment):
    path = tmp_path / "t.sqlite"
    path.write_bytes(content)
    res = _cli(tmp_path, "--out", str(tmp_path / "t.json"), "--resume")
    assert res.exit_code == 2 and fragment in res.output
    assert path.read_bytes() == content


def test_garbage_in_a_middle_page_is_refused_by_the_integrity_check(tmp_path):
    s = calibrate(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=200, batch_size=50,
                                    backend="serial", out=tmp_path / "t.json"))
    path = Path(s.archive)
    data = bytearray(path.read_bytes())
    page = 4096
    assert len(data) >= 6 * page
    data[3 * page : 3 * page + 512] = bytes(range(256)) * 2
    path.write_bytes(bytes(data))
    digest = _digest(path)
    res = _cli(tmp_path, "--out", str(tmp_path / "t.json"), "--resume", "--budget-evals", "250")
    assert res.exit_code == 2, res.output
    assert "damaged" in res.output and "Traceback" not in res.output
    assert _digest(path) == digest


def test_a_run_that_fails_before_its_first_evaluation_leaves_no_archive(tmp_path, monkeypatch):
    """A bug in the loop keeps its traceback, and the next attempt is not blocked by an empty archive."""
    from adaptive_mpc.tuning.optimizers.sampling import RandomSearch

    def broken_ask(self, n):
        raise ZeroDivisionError("a bug in ask")

    monkeypatch.setattr(RandomSearch, "ask", broken_ask)
    cfg = CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=6, backend="serial",
                            out=tmp_path / "t.json")
    with pytest.raises(ZeroDivisionError):
        calibrate(cfg)
    assert list(tmp_path.iterdir()) == []
    res = _cli(tmp_path, "--out", str(tmp_path / "t.json"))  # under the CLI: a traceback, not a one-liner
    assert res.exit_code == 1 and isinstance(res.exception, ZeroDivisionError)
    monkeypatch.undo()
    assert calibrate(cfg).evaluations == 6


@needs("ray")
def test_an_unreachable_ray_cluster_is_refused_before_anything_starts(tmp_path, monkeypatch):
    """The address is checked first, by one connection with a bounded timeout: the refusal (exit 2,
    naming the address) comes before Ray is started (``ray.init`` retries an unreachable address for
    minutes), before an archive is created and before the optimizer asks for its first point."""
    import math
    import socket

    import ray

    from adaptive_mpc.tuning import executors
    from adaptive_mpc.tuning.optimizers.sampling import RandomSearch

    events = []
    connect, check, create, ask = socket.create_connection, executors.check_ray_address, Archive.create, RandomSearch.ask

    def connecting(address, *args, **kwargs):
        events.append(("connect", address, kwargs.get("timeout", args[0] if args else None)))
        return connect(address, *args, **kwargs)

    def checking(*args, **kwargs):
        try:
            return check(*args, **kwargs)
        except Exception as exc:
            events.append(("refused", str(exc)))
            raise

    def ray_init(*args, **kwargs):
        events.append("ray.init")
        raise RuntimeError("ray.init called for an address nothing answers at")

    def creating(*args, **kwargs):
        events.append("archive")
        return create(*args, **kwargs)

    def asking(self, n):
        events.append("ask")
        return ask(self, n)

    monkeypatch.setattr(socket, "create_connection", connecting)
    monkeypatch.setattr(executors, "check_ray_address", checking)
    monkeypatch.setattr(ray, "init", ray_init)
    monkeypatch.setattr(Archive, "create", creating)
    monkeypatch.setattr(RandomSearch, "ask", asking)
    res = runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--budget-evals", "6",
                              "--backend", "ray", "--address", "127.0.0.1:1", "--out", str(tmp_path / "t.json"),
                              "--no-progress"])
    assert res.exit_code == 2 and "127.0.0.1:1" in res.output, res.output
    assert [e[0] if isinstance(e, tuple) else e for e in events] == ["connect", "refused"], events
    (_, address, timeout_s), (_, message) = events
    assert address == ("127.0.0.1", 1) and timeout_s is not None and math.isfinite(timeout_s) and timeout_s > 0
    assert message in " ".join(res.output.split())  # the refusal the user reads is the check's
    assert list(tmp_path.iterdir()) == []  # no archive with pending rows


def test_the_library_refuses_bad_settings_in_its_own_terms(tmp_path):
    for kw, fragment in [({"budget_evals": 0}, "budget_evals"), ({"batch_size": -1}, "batch_size"),
                         ({"workers": 0}, "workers"), ({"seed": 2**64}, "seed"), ({"overhead_share": 0.0}, "(0, 1]"),
                         ({"optimizer": "CMA-ES"}, "CMA-ES"), ({"backend": "slurm"}, "slurm"),
                         ({"budget_evals": None}, "exactly one budget"), ({"levels": 40}, "levels")]:
        args = {"scenario": "dtlz2", "optimizer": "Rand", "budget_evals": 6, "backend": "serial",
                "out": tmp_path / "t.json", **kw}
        with pytest.raises(ConfigError, match=fragment.replace("(", r"\(").replace("]", r"\]")):
            Calibration(CalibrationSettings(**args))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, flag", [
    (["--budget-evals", "0"], "--budget-evals"), (["--budget-steps", "0"], "--budget-steps"),
    (["--batch-size", "-1"], "--batch-size"), (["--workers", "-1"], "--workers"),
    (["--seed", str(2**64)], "--seed"), (["--seed", "-1"], "--seed"), (["--levels", "1"], "--levels"),
    (["--overhead-share", "nan"], "--overhead-share"), (["--overhead-share", "1.5"], "--overhead-share"),
    (["--address", "127.0.0.1:6379"], "--address"),
])
def test_bad_calibrate_values_name_the_flag(tmp_path, args, flag):
    res = runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--backend", "serial",
                              "--out", str(tmp_path / "t.json"), "--no-progress", *args])
    assert res.exit_code == 2 and flag in res.output and "Traceback" not in res.output, res.output
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("theta", ["1,,-1,0,0,1", "1,-1,0,0,", ",1,-1,0,0,1", "1,-1,0,0,nan", "1,-1,0,0,9"])
def test_bad_theta_is_refused(theta):
    res = runner.invoke(app, ["simulate", f"--theta={theta}", "--json"])
    assert res.exit_code == 2 and "theta" in res.output, res.output


def test_summary_reports_pending_points_and_fallbacks(tmp_path):
    res = _cli(tmp_path, "--out", str(tmp_path / "t.json"), "--json")
    obj = json.loads(res.stdout)
    assert obj["stopped"] is False and obj["pending"] == 0 and obj["fallbacks"] == 0


def test_an_archive_of_an_earlier_version_is_migrated_on_resume(tmp_path):
    """Archives written before fallback notes, situations and margins were stored lack their columns."""
    from adaptive_mpc.tuning.archive import SCHEMA

    s = calibrate(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=6, backend="serial",
                                    out=tmp_path / "t.json"))
    old = tmp_path / "old.sqlite"
    db = sqlite3.connect(old)
    db.executescript(SCHEMA.replace(",\n    situations TEXT NOT NULL DEFAULT '{}'", "").replace(",\n    margin REAL", "")
                     .replace(",\n    notes TEXT NOT NULL DEFAULT '[]'", ""))
    src = sqlite3.connect(s.archive)
    db.executemany("INSERT INTO meta VALUES (?, ?)", src.execute("SELECT key, value FROM meta").fetchall())
    cols = [r[1] for r in db.execute("PRAGMA table_info(evaluations)")]
    db.executemany(f"INSERT INTO evaluations ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                   src.execute(f"SELECT {', '.join(cols)} FROM evaluations").fetchall())
    icols = [r[1] for r in db.execute("PRAGMA table_info(iterations)")]
    db.executemany(f"INSERT INTO iterations ({', '.join(icols)}) VALUES ({', '.join('?' * len(icols))})",
                   src.execute(f"SELECT {', '.join(icols)} FROM iterations").fetchall())
    db.commit()
    assert "situations" not in cols and "margin" not in cols and "notes" not in icols
    db.close()
    resumed = calibrate(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=10, backend="serial",
                                          out=tmp_path / "old.json", archive=old, resume=True))
    assert resumed.resumed_evaluations == 6 and resumed.evaluations == 10
    db = sqlite3.connect(old)
    assert {"situations", "margin"} <= {r[1] for r in db.execute("PRAGMA table_info(evaluations)")}
    assert {"notes"} <= {r[1] for r in db.execute("PRAGMA table_info(iterations)")}


def test_margins_are_archived_and_read_back(tmp_path):
    """A finished run's margin goes into the archive and comes back when it is read (a resume tells it
    again); a crash has none."""
    from adaptive_mpc.tuning.archive import Archive

    sc = str(DATA / "spheres_crash.toml")
    s = calibrate(CalibrationSettings(scenario=sc, optimizer="Rand", budget_evals=12, backend="serial",
                                    out=tmp_path / "t.json"))
    rows = Archive.read(s.archive).rows()
    margins = np.array([r.result.margin for r in rows])
    feasible = np.array([r.result.feasible for r in rows])
    assert feasible.any() and (~feasible).any()
    assert np.all(np.isfinite(margins[feasible])) and np.all((margins[feasible] >= 0) & (margins[feasible] <= 1))
    assert np.all(np.isnan(margins[~feasible]))
