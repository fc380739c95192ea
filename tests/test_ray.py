"""The Ray backend on a local Ray instance (needs the 'ray' extra)."""

import sqlite3

import pytest

ray = pytest.importorskip("ray")

from adaptive_mpc.tuning.calibrate import CalibrationConfig, calibrate  # noqa: E402


def test_ray_backend_runs_a_calibration_and_survives_a_raising_worker(tmp_path):
    from pathlib import Path

    faulty = str(Path(__file__).parent / "data" / "dtlz2_faulty.toml")
    try:
        s = calibrate(CalibrationConfig(scenario=faulty, optimizer="Rand", budget_evals=16, backend="ray", workers=2,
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
        return bm.BenchmarkConfig(scenario="dtlz2", optimizers=("Rand", "Grid"), seeds=(0, 1), out=out,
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
