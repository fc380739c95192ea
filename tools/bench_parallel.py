"""Evaluations per hour of a calibration: serial against the local process pool (and Ray).

Every backend runs the same Rand calibration (same seed, so the same points, one batch) on the
scenario, each in a fresh temporary directory, one after the other in this process, ``--repeats``
times in turn; wall times are medians, the speed-up is the median of the per-round ratios to the
serial run of the same round (this shared machine's speed drifts by 20 % between minutes). The pool's start-up cost is measured apart: the time from
creating the executor until one evaluation per worker has come back, less one serial evaluation
of the same θ (spawning the workers, importing, building the MPC in each).

    python tools/bench_parallel.py [--scenario urban] [--evals 16] [--workers N] [--repeats 3]
                                   [--backends serial,process,ray] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import make_simulation
from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate
from adaptive_mpc.tuning.executors import available_cores, make_executor


def evals_per_hour(scenario: str, evals: int, backend: str, workers: int | None) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = calibrate(CalibrationSettings(scenario=scenario, optimizer="Rand", seed=0, budget_evals=evals,
                                        backend=backend, workers=workers, batch_size=evals,
                                        out=Path(d) / "t.json"))
        wall = time.perf_counter() - t0
    return {"backend": backend, "evaluations": s.evaluations, "wall_s": wall, "evals_per_hour": 3600 * evals / wall}


def startup_cost(scenario: str, backend: str, workers: int) -> dict:
    """Executor creation to one default-θ evaluation back per worker, less one serial evaluation."""
    sim = make_simulation(load_scenario(scenario)[0])
    sim.mpfc.wait_compiled()
    theta = sim.default_theta
    sim.evaluate(theta)
    t0 = time.perf_counter()
    sim.evaluate(theta)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    ex = make_executor(backend, scenario, workers)
    try:
        list(ex.run(np.repeat(theta[None, :], workers, axis=0)))
        first = time.perf_counter() - t0
    finally:
        ex.close()
    return {"backend": backend, "first_batch_s": first, "one_evaluation_s": one, "startup_s": first - one}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--evals", type=int, default=16)
    ap.add_argument("--workers", type=int, default=None)
    default_backends = "serial,process" + (",ray" if importlib.util.find_spec("ray") else "")
    ap.add_argument("--backends", default=default_backends, help=f"comma-separated (default: {default_backends})")
    ap.add_argument("--repeats", type=int, default=3, help="rounds of all backends, in turn")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    workers = args.workers or available_cores()
    backends = ["serial"] + [b for b in args.backends.split(",") if b and b != "serial"]  # serial first: the baseline
    rounds: dict[str, list[dict]] = {b: [] for b in backends}
    for i in range(args.repeats):
        for backend in backends:
            print(f"{backend} ({i + 1}/{args.repeats}) ...", file=sys.stderr, flush=True)
            r = evals_per_hour(args.scenario, args.evals, backend, args.workers)
            r["speedup"] = rounds["serial"][-1]["wall_s"] / r["wall_s"] if backend != "serial" else 1.0
            rounds[backend].append(r)
    rows = []
    for backend, runs in rounds.items():
        wall = statistics.median(r["wall_s"] for r in runs)
        rows.append({"backend": backend, "evaluations": runs[0]["evaluations"], "wall_s": wall,
                     "evals_per_hour": 3600 * args.evals / wall,
                     "speedup": statistics.median(r["speedup"] for r in runs),
                     "speedups": [r["speedup"] for r in runs], "walls_s": [r["wall_s"] for r in runs]})
    startups = [startup_cost(args.scenario, b, workers) for b in backends if b != "serial"]
    report = {"scenario": args.scenario, "workers": workers, "evaluations": args.evals, "results": rows,
              "startup": startups}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.scenario}, Rand, {args.evals} evaluations, {workers} workers (start-up included), "
          f"medians of {args.repeats} rounds")
    for r in rows:
        each = ", ".join(f"{v:.2f}" for v in r["speedups"])
        print(f"{r['backend']:<8} {r['wall_s']:7.1f} s  {r['evals_per_hour']:8.0f} evals/h  {r['speedup']:5.2f}x"
              + (f"  (rounds: {each})" if r["backend"] != "serial" else ""))
    for s in startups:
        print(f"{s['backend']} start-up: {s['startup_s']:.1f} s (first batch {s['first_batch_s']:.1f} s, "
              f"one evaluation {s['one_evaluation_s']:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
