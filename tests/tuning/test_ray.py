"""The Ray backend on a local Ray instance (needs the 'ray' extra)."""

import sqlite3
import sys
from pathlib import Path

import pytest

from tests.extras import reason

ray = pytest.importorskip("ray", reason=reason("ray"))

from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate  # noqa: E402
from tests.conftest import DATA  # noqa: E402
from tests.tuning.test_archive_safety import _done  # noqa: E402  the evaluations an archive has done, read while it runs

sys.path.insert(0, str(DATA))  # ray_loopback


def test_ray_backend_runs_a_calibration_and_survives_a_raising_worker(tmp_path):

    faulty = str(DATA / "dtlz2_faulty.toml")
    try:
        s = calibrate(CalibrationSettings(scenario=faulty, optimizer="Rand", budget_evals=16, backend="ray", workers=2,
                                        batch_size=8, out=tmp_path / "t.json"))
        # every process of the local instance on the loopback address, none on the machine's other one
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    finally:
        ray.shutdown()
    assert s.evaluations == 16
    db = sqlite3.connect(s.archive)
    reasons = [r for (r,) in db.execute("SELECT reason FROM evaluations WHERE status='done'")]
    assert len(reasons) == 16
    details = [d for (d,) in db.execute("SELECT detail FROM evaluations WHERE reason='exception'")]
    assert details and all("injected fault" in d for d in details)
    assert "ok" in reasons


def test_a_benchmark_on_ray_gives_the_report_of_the_process_pool(tmp_path):
    import json

    from adaptive_mpc.tuning import benchmark as bm

    def cfg(out, **kw):
        return bm.BenchmarkSettings(scenario="dtlz2", optimizers=("Rand", "Grid"), seeds=(0, 1), out=out,
                                  budget_evals=8, batch_size=4, declared_overhead_s=0.5, time_model=2.0, workers=2,
                                  **kw)

    try:
        on_ray = bm.run_benchmark(cfg(tmp_path / "ray", backend="ray"))
    finally:
        ray.shutdown()
    assert [(r["optimizer"], r["seed"]) for r in on_ray] == [("Rand", 0), ("Rand", 1), ("Grid", 0), ("Grid", 1)]
    bm.run_benchmark(cfg(tmp_path / "pool"))
    a, b = bm.analyse(cfg(tmp_path / "ray", backend="ray")), bm.analyse(cfg(tmp_path / "pool"))
    assert json.dumps(a["with_overhead"]) == json.dumps(b["with_overhead"])


def test_ray_as_completed_keeps_one_item_per_submitter_in_flight_and_starts_none_after_stop():
    import threading

    from adaptive_mpc.tuning.executors import ray_as_completed

    class FirstDone:  # a Ray whose calls finish in the order they started
        @staticmethod
        def wait(refs, num_returns):
            return refs[:num_returns], refs[num_returns:]

    started, in_flight = [], set()

    def submitter(name):
        def submit(item):
            assert name not in in_flight  # one item in flight per submitter
            in_flight.add(name)
            started.append(item)
            return name, item
        return submit

    stop = threading.Event()
    seen = []
    for i, (name, item) in ray_as_completed(FirstDone, "abcde", [submitter("x"), submitter("y")], stop):
        in_flight.discard(name)
        seen.append((i, item))
        if i == 1:
            stop.set()
    assert started == ["a", "b", "c"]  # "c" started before the stop; "d" and "e" never
    assert seen == [(0, "a"), (1, "b"), (2, "c")]  # and what was in flight still came back


def test_a_local_instance_started_by_the_project_binds_to_the_loopback_address():
    import os
    import subprocess
    import sys

    code = ("from adaptive_mpc.tuning.executors import start_ray\n"
            "ray = start_ray(None, 1)\n"
            "print(sorted({n['NodeManagerAddress'] for n in ray.nodes()}), ray.get_runtime_context().gcs_address)\n"
            "ray.shutdown()\n")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                         check=True).stdout
    assert out.startswith("['127.0.0.1'] 127.0.0.1:"), out


# -- a started cluster: a head and two worker nodes, every one on 127.0.0.1 -------------------------
LOOPBACK_RAY = DATA / "ray_loopback.py"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node(args: list[str], log: Path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # a cluster: Ray's multi-node addressing, kept on loopback
    return subprocess.Popen([sys.executable, str(LOOPBACK_RAY), "start", "--block", "--node-ip-address", "127.0.0.1",
                             "--disable-usage-stats", *args], start_new_session=True, env=env,
                            stdout=subprocess.DEVNULL, stderr=log.open("w"))


def _session(sid: int) -> list[int]:
    """The processes of session ``sid`` (a node started in a session of its own)."""
    import os

    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getsid(int(entry.name)) == sid:
                    pids.append(int(entry.name))
            except OSError:  # ended since the listing
                pass
    return pids


class Cluster:
    """``ray start --head`` on a free loopback port (no CPUs of its own) and ``workers`` worker
    nodes of one CPU each, every node in its own temp dir and session. ``kill(i)`` SIGKILLs
    worker node i's whole session (its raylet and its workers); leaving the ``with`` stops the rest,
    whatever happened."""

    def __init__(self, workers: int = 2):
        self.n = workers

    def __enter__(self):
        import socket
        import tempfile
        import time

        from ray_loopback import patch_driver  # tests/data

        port = _free_port()
        self.address = f"127.0.0.1:{port}"
        self.tmp = Path(tempfile.mkdtemp(prefix="amr", dir="/tmp"))  # short: Ray's socket paths must fit
        self.nodes = [_node(["--head", "--port", str(port), "--num-cpus", "0", "--include-dashboard", "false",
                             "--temp-dir", str(self.tmp / "head")], self.tmp / "head.log")]
        self.mp = pytest.MonkeyPatch()
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    socket.create_connection(("127.0.0.1", port), 1).close()
                    break
                except OSError:
                    if time.monotonic() > deadline or self.nodes[0].poll() is not None:
                        raise RuntimeError("the head did not start: " + (self.tmp / "head.log").read_text()[-2000:]) \
                            from None
                    time.sleep(0.2)
            for i in range(self.n):
                self.nodes.append(_node(["--address", self.address, "--num-cpus", "1", "--temp-dir",
                                         str(self.tmp / f"w{i}")], self.tmp / f"w{i}.log"))
            patch_driver(self.mp.setattr)
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False)
            while ray.cluster_resources().get("CPU", 0) < self.n:
                if time.monotonic() > deadline:
                    raise RuntimeError("the worker nodes did not join: " + (self.tmp / "w0.log").read_text()[-2000:])
                time.sleep(0.5)
            ray.shutdown()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def kill_head(self) -> None:
        import os
        import signal

        os.killpg(self.nodes[0].pid, signal.SIGKILL)
        self.nodes[0].wait(10)

    def kill(self, i: int) -> None:
        import os
        import signal

        node = self.nodes[1 + i]
        # Ray gives each worker process a process group of its own: the node's process group holds
        # its raylet but not the actor that evaluates, which would finish its evaluation and answer
        # the driver before it noticed its raylet gone. The node's session holds both.
        for pid in _session(node.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        node.wait(10)

    def replace(self, i: int) -> None:
        """A new worker node in worker node i's place (after ``kill(i)``), once it has joined."""
        import time

        self.nodes[1 + i] = _node(["--address", self.address, "--num-cpus", "1", "--temp-dir",
                                   str(self.tmp / f"w{i}-{len(self.nodes)}")], self.tmp / f"w{i}.log")
        deadline = time.monotonic() + 60
        while sum(n["Alive"] and n["Resources"].get("CPU", 0) > 0 for n in ray.nodes()) < self.n:
            if time.monotonic() > deadline:
                raise RuntimeError("the new worker node did not join")
            time.sleep(0.2)

    def __exit__(self, *exc):
        import os
        import shutil
        import signal
        import subprocess

        ray.shutdown()
        self.mp.undo()
        for node in reversed(self.nodes):
            try:
                os.killpg(node.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for node in self.nodes:
            try:
                node.wait(40)
            except subprocess.TimeoutExpired:
                os.killpg(node.pid, signal.SIGKILL)
        shutil.rmtree(self.tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    """A started cluster of a head and two worker nodes (``Cluster``), its address."""
    with Cluster(2) as c:
        yield c.address


@pytest.fixture
def on_cluster(cluster, monkeypatch):
    """The cluster's address, this process's Ray kept on loopback while the test connects to it."""
    from ray_loopback import patch_driver

    patch_driver(monkeypatch.setattr)
    yield cluster
    ray.shutdown()


def _evaluations(archive) -> list[tuple]:
    db = sqlite3.connect(archive)
    try:
        return db.execute("SELECT iteration, theta, j1, j2, j3, reason FROM evaluations WHERE status='done' "
                          "ORDER BY iteration, theta").fetchall()
    finally:
        db.close()


def test_a_calibration_on_a_started_cluster_equals_the_process_pools(on_cluster, tmp_path):
    from typer.testing import CliRunner

    from adaptive_mpc.cli import app

    args = ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--budget-evals", "12", "--batch-size", "4",
            "--no-progress", "--json"]
    res = CliRunner().invoke(app, [*args, "--backend", "ray", "--address", on_cluster, "--out",
                                   str(tmp_path / "ray.json")])
    assert res.exit_code == 0, res.output
    nodes = [n for n in ray.nodes() if n["Alive"]]
    assert len(nodes) == 3 and {n["NodeManagerAddress"] for n in nodes} == {"127.0.0.1"}
    ray.shutdown()
    pool = CliRunner().invoke(app, [*args, "--workers", "2", "--out", str(tmp_path / "pool.json")])
    assert pool.exit_code == 0, pool.output
    a, b = _evaluations(tmp_path / "ray.sqlite"), _evaluations(tmp_path / "pool.sqlite")
    assert len(a) == 12 and a == b


@pytest.mark.slow  # with the other cluster tests, beyond the default suite's time on 2 cores
def test_a_benchmark_on_a_started_cluster_gives_the_report_of_the_process_pool(on_cluster, tmp_path):
    import json

    from adaptive_mpc.tuning import benchmark as bm

    def cfg(out, **kw):
        return bm.BenchmarkSettings(scenario="dtlz2", optimizers=("Rand", "Grid"), seeds=(0, 1), out=out,
                                  budget_evals=8, batch_size=4, declared_overhead_s=0.5, time_model=2.0, workers=2,
                                  **kw)

    on_ray = bm.run_benchmark(cfg(tmp_path / "ray", backend="ray", address=on_cluster))
    assert len(on_ray) == 4
    ray.shutdown()
    bm.run_benchmark(cfg(tmp_path / "pool"))
    a, b = bm.analyse(cfg(tmp_path / "ray", backend="ray")), bm.analyse(cfg(tmp_path / "pool"))
    assert json.dumps(a["with_overhead"]) == json.dumps(b["with_overhead"])


def _pending(archive: Path) -> int:
    """The evaluations an archive has asked and not yet done, read while it runs."""
    with sqlite3.connect(f"{archive.resolve().as_uri()}?mode=ro", uri=True) as db:
        return db.execute("SELECT COUNT(*) FROM evaluations WHERE status = 'pending'").fetchone()[0]


def _calibrating(c: Cluster, tmp_path: Path, budget: int, until: int, in_flight: int = 0, batch_size: int = 4):
    """A Rand calibration of dtlz2_slow (0.3 s an evaluation) on cluster ``c`` in a thread, once
    its archive has ``until`` evaluations done and ``in_flight`` asked and not done: (the thread,
    its result dict, the archive). The test fails here if that never comes (the calibration ended
    first, or nothing came within a generous guard): whatever follows is done after it, never at a
    deadline."""
    import threading
    import time

    slow = str(DATA / "dtlz2_slow.toml")
    cfg = CalibrationSettings(scenario=slow, optimizer="Rand", budget_evals=budget, backend="ray", address=c.address,
                            batch_size=batch_size, out=tmp_path / "t.json")
    out: dict = {}
    run = threading.Thread(target=lambda: out.update(summary=calibrate(cfg)), daemon=True)
    run.start()
    archive = tmp_path / "t.sqlite"
    guard = time.monotonic() + 300  # fails the test only if the state never comes
    while not (archive.exists() and _done(archive) >= until and _pending(archive) >= in_flight):
        if not run.is_alive() or time.monotonic() > guard:
            done = _done(archive) if archive.exists() else 0
            pytest.fail(f"the calibration {'runs' if run.is_alive() else 'ended'} and never had {until} evaluations "
                        f"done and {in_flight} in flight ({done} done)")
        time.sleep(0.1)
    return run, out, archive


def test_a_worker_node_killed_mid_calibration_loses_and_doubles_no_evaluation(tmp_path, monkeypatch):
    """SIGKILL of one worker node's raylet and workers while it evaluates: its evaluations run
    again on the other node; the archive has every evaluation once, ids 1..N, none failed for it."""

    from ray_loopback import patch_driver

    from adaptive_mpc.tuning import executors

    executors_made = []
    made = executors.RayExecutor.__init__

    def record(self, *args, **kwargs):
        made(self, *args, **kwargs)
        executors_made.append(self)

    monkeypatch.setattr(executors.RayExecutor, "__init__", record)
    with Cluster(2) as c:
        patch_driver(monkeypatch.setattr)
        # six of a batch of eight left: one runs on each one-CPU node, and either finds the next when
        # done, so node 0 holds one at the kill unless five finish between the poll and the kill
        run, out, archive = _calibrating(c, tmp_path, 24, until=6, in_flight=6, batch_size=8)
        c.kill(0)  # with an evaluation in flight on it
        killed_at = _done(archive)
        run.join(300)
        assert not run.is_alive()
        ray.shutdown()
    assert 6 <= killed_at < 24
    assert sum(e.reruns for e in executors_made) >= 1  # the node held evaluations when it died
    s = out["summary"]
    assert s.evaluations == 24
    db = sqlite3.connect(archive)
    rows = db.execute("SELECT id, status, reason, detail FROM evaluations ORDER BY id").fetchall()
    db.close()
    assert [r[0] for r in rows] == list(range(1, 25)) and {r[1] for r in rows} == {"done"}
    assert not [r for r in rows if r[2] == "exception"], "a lost node's evaluation was recorded as failed"




@pytest.mark.slow  # with the other cluster tests, beyond the default suite's time on 2 cores
def test_a_worker_node_killed_mid_benchmark_resumes_its_run_elsewhere(tmp_path, monkeypatch):
    """Two benchmark runs as Ray tasks, one per worker node; one node SIGKILLed mid-run: Ray runs
    its task again on the other node, which resumes the run from its archive; both archives end
    with the evaluations of an uninterrupted process-pool benchmark, ids contiguous."""
    import threading
    import time

    from ray_loopback import patch_driver

    from adaptive_mpc.tuning import benchmark as bm

    slow = str(DATA / "dtlz2_slow.toml")

    def cfg(out, **kw):
        return bm.BenchmarkSettings(scenario=slow, optimizers=("Rand",), seeds=(0, 1), out=out, budget_evals=16,
                                  batch_size=4, declared_overhead_s=0.5, time_model=2.0, workers=2, **kw)

    runs = tmp_path / "ray" / "runs"
    with Cluster(2) as c:
        patch_driver(monkeypatch.setattr)
        out: dict = {}
        bench = threading.Thread(target=lambda: out.update(results=bm.run_benchmark(
            cfg(tmp_path / "ray", backend="ray", address=c.address))), daemon=True)
        bench.start()
        guard = time.monotonic() + 300  # fails the test only if the state never comes
        archives = [runs / f"Rand-seed{s}.sqlite" for s in (0, 1)]
        while not all(a.exists() and _done(a) >= 4 for a in archives):
            if not bench.is_alive() or time.monotonic() > guard:
                pytest.fail(f"the two runs never had 4 evaluations done each: {[_done(a) for a in archives]}")
            time.sleep(0.1)
        killed_at = [_done(a) for a in archives]
        c.kill(0)  # one of the two runs is on it
        bench.join(300)
        assert not bench.is_alive()
        ray.shutdown()
    assert all(4 <= n < 16 for n in killed_at), killed_at
    assert [r["evaluations"] for r in out["results"]] == [16, 16]
    assert any(r["resumed"] for r in out["results"])  # the killed run's task ran again and resumed
    bm.run_benchmark(cfg(tmp_path / "pool"))
    for s in (0, 1):
        got, want = runs / f"Rand-seed{s}.sqlite", tmp_path / "pool" / "runs" / f"Rand-seed{s}.sqlite"
        db = sqlite3.connect(got)
        ids = [i for (i,) in db.execute("SELECT id FROM evaluations ORDER BY id")]
        reasons = {r for (r,) in db.execute("SELECT reason FROM evaluations")}
        db.close()
        assert ids == list(range(1, 17)) and "exception" not in reasons
        assert _evaluations(got) == _evaluations(want)


def test_benchmark_plan_counts_the_cpus_of_the_cluster_at_hand(on_cluster, tmp_path):
    from adaptive_mpc.tuning import benchmark as bm

    cfg = bm.BenchmarkSettings(scenario="dtlz2", optimizers=("Rand", "Grid"), seeds=(0, 1, 2), out=tmp_path / "b",
                             budget_evals=20, backend="ray", address=on_cluster, workers=1)
    p = bm.plan(cfg)
    assert p["runs"] == 6 and p["workers"] == 2  # the cluster's two worker CPUs, not this process's one
    assert p["wall_hours"] == pytest.approx(p["cpu_hours"] / 2)
    assert "Ray cluster's 2 CPU(s)" in bm.describe_plan(p)


@pytest.mark.slow  # with the other cluster tests, beyond the default suite's time on 2 cores
def test_the_head_lost_mid_calibration_stops_it_with_its_table_and_a_resume_finishes_it(tmp_path, monkeypatch):
    """The head's process group SIGKILLed mid-run: the calibration stops after the evaluations in
    flight (the worker nodes' actors finish them) with the reason, writes its table, and a resume
    on the process pool finishes it: every evaluation once, ids contiguous."""
    from ray_loopback import patch_driver

    from adaptive_mpc.schedule.table import load_table

    slow = str(DATA / "dtlz2_slow.toml")
    with Cluster(2) as c:
        patch_driver(monkeypatch.setattr)
        run, out, archive = _calibrating(c, tmp_path, 200, until=6)
        c.kill_head()
        run.join(50)  # a guard: within the 60 s after which Ray ends a driver without its GCS
        assert not run.is_alive()
        ray.shutdown()
    s = out["summary"]
    assert s.stopped and "head" in s.stop_reason  # the head's watcher stopped it, not Ray's own end
    assert 6 <= s.evaluations < 200 and load_table(s.table).evaluations == s.evaluations
    resumed = calibrate(CalibrationSettings(scenario=slow, optimizer="Rand", budget_evals=s.evaluations + 8,
                                          batch_size=4, workers=2, out=tmp_path / "t.json", resume=True))
    assert resumed.evaluations == s.evaluations + 8 and not resumed.stopped
    db = sqlite3.connect(archive)
    ids = [i for (i,) in db.execute("SELECT id FROM evaluations WHERE status='done' ORDER BY id")]
    reasons = {r for (r,) in db.execute("SELECT reason FROM evaluations")}
    db.close()
    assert ids == list(range(1, resumed.evaluations + 1)) and "exception" not in reasons


@pytest.mark.slow
def test_five_node_kills_at_random_moments_lose_and_double_no_evaluation(tmp_path, monkeypatch):
    """Five times a random worker node SIGKILLed at a random moment of a calibration and replaced
    by a new one: every evaluation archived once, ids 1..N, none failed for it."""
    import threading
    import time

    import numpy as np
    from ray_loopback import patch_driver

    from adaptive_mpc.tuning import executors

    made = []
    init = executors.RayExecutor.__init__
    monkeypatch.setattr(executors.RayExecutor, "__init__", lambda self, *a, **k: (init(self, *a, **k),
                                                                                   made.append(self))[0])
    slow = str(DATA / "dtlz2_slow.toml")
    rng = np.random.default_rng(5)
    budget = 120
    with Cluster(2) as c:
        patch_driver(monkeypatch.setattr)
        cfg = CalibrationSettings(scenario=slow, optimizer="Rand", budget_evals=budget, backend="ray",
                                address=c.address, batch_size=4, out=tmp_path / "t.json")
        out: dict = {}
        run = threading.Thread(target=lambda: out.update(summary=calibrate(cfg)))
        t0 = time.monotonic()
        run.start()
        archive = tmp_path / "t.sqlite"
        kills = []
        for at in sorted(rng.integers(4, budget - 16, size=5)):
            while not (archive.exists() and _done(archive) >= at) and run.is_alive():
                time.sleep(0.05)
            node = int(rng.integers(0, 2))
            kills.append((int(_done(archive)), node))
            c.kill(node)
            c.replace(node)
        run.join(600)
        wall = time.monotonic() - t0
        assert not run.is_alive()
        ray.shutdown()
    db = sqlite3.connect(archive)
    rows = db.execute("SELECT id, status, reason FROM evaluations ORDER BY id").fetchall()
    db.close()
    reruns = sum(e.reruns for e in made)
    print(f"\n{budget} evaluations, kills (evaluations done, node) {kills}, {reruns} evaluations run again, "
          f"{wall:.1f} s")
    assert len(kills) == 5 and out["summary"].evaluations == budget
    assert [r[0] for r in rows] == list(range(1, budget + 1)) and {r[1] for r in rows} == {"done"}
    assert not [r for r in rows if r[2] == "exception"]
