"""Coarse full-factorial scan of the theta box: which regions crash, and why.

    python tools/crash_scan.py [--scenario urban] [--levels -3,0.5,4] [--workers 2] [--solver S] [--json]

Prints the count of each outcome, and per theta component and level the share of crashed runs.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor

from adaptive_mpc.control.weights import THETA_NAMES
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import ClosedLoopSimulation, make_simulation

_sim: ClosedLoopSimulation | None = None


def _init(scenario_name: str, solver: str | None) -> None:
    global _sim
    _sim = make_simulation(load_scenario(scenario_name)[0], solver=solver)


def _evaluate(theta):
    r = _sim.evaluate(theta)
    return {"theta": list(theta), "reason": r.reason, "steps": r.steps, "objectives": list(r.objectives)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--levels", default="-3,0.5,4")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--solver", default=None, help="MPC solver (default: the scenario's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    levels = [float(v) for v in args.levels.split(",")]
    grid = list(itertools.product(levels, repeat=len(THETA_NAMES)))
    rows = []
    with ProcessPoolExecutor(args.workers, initializer=_init, initargs=(args.scenario, args.solver)) as pool:
        for i, row in enumerate(pool.map(_evaluate, grid, chunksize=4), 1):
            rows.append(row)
            print(f"\r{i}/{len(grid)} evaluated", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    counts = collections.Counter(r["reason"] for r in rows)
    share = {
        name: {lv: sum(r["reason"] != "ok" for r in rows if r["theta"][d] == lv) / len(grid) * len(levels)
               for lv in levels}
        for d, name in enumerate(THETA_NAMES)
    }
    if args.json:
        print(json.dumps({"levels": levels, "counts": counts, "crash_share": share, "runs": rows}))
        return 0
    print(f"{len(grid)} runs on {args.scenario}: " + ", ".join(f"{k} {v}" for k, v in counts.most_common()))
    print(f"{'crash share by level':<22}" + "".join(f"{lv:>8g}" for lv in levels))
    for name, by_level in share.items():
        print(f"{name:<22}" + "".join(f"{by_level[lv]:>8.0%}" for lv in levels))
    for reason in sorted(counts):
        if reason != "ok":
            examples = [r["theta"] for r in rows if r["reason"] == reason][:3]
            print(f"{reason}: e.g. {examples}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
