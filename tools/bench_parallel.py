"""Evaluations per hour of a calibration with the local process pool against serial evaluation.

Both run the same Rand calibration (same seed, so the same points) on the scenario, each in a
fresh temporary directory; the ratio is measured in one process, one after the other.

    python tools/bench_parallel.py [--scenario urban] [--evals 16] [--workers N] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from adaptive_mpc.tuning.calibrate import CalibrationConfig, calibrate
from adaptive_mpc.tuning.executors import available_cores


def evals_per_hour(scenario: str, evals: int, backend: str, workers: int | None) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = calibrate(CalibrationConfig(scenario=scenario, optimizer="Rand", seed=0, budget_evals=evals,
                                        backend=backend, workers=workers, batch_size=evals,
                                        out=Path(d) / "t.json"))
        wall = time.perf_counter() - t0
    return {"backend": backend, "evaluations": s.evaluations, "wall_s": wall, "evals_per_hour": 3600 * evals / wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--evals", type=int, default=16)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for backend in ("serial", "process"):
        print(f"{backend} ...", file=sys.stderr, flush=True)
        rows.append(evals_per_hour(args.scenario, args.evals, backend, args.workers))
    ratio = rows[1]["evals_per_hour"] / rows[0]["evals_per_hour"]
    report = {"scenario": args.scenario, "workers": args.workers or available_cores(), "results": rows,
              "speedup": ratio}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{args.scenario}, Rand, {args.evals} evaluations, {report['workers']} workers (pool start-up included)")
    for r in rows:
        print(f"{r['backend']:<8} {r['wall_s']:7.1f} s  {r['evals_per_hour']:8.0f} evals/h")
    print(f"speed-up {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
