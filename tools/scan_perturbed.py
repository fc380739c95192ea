"""Which weightings survive a perturbed car: random θ from the box (and the default θ), or every
row of a table, each held throughout on some episodes of a scenario, under one perturbation.

    python tools/scan_perturbed.py --scenario parking --perturb wet --thetas 59 --seeds 0,1,2
    python tools/scan_perturbed.py --scenario parking --perturb noise --table calibration/parking.json --seeds 0,1,2

Prints how the runs ended and how many θ finished every episode. Two processes by default.
"""

from __future__ import annotations

import argparse
import collections
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.sim.simulation import SimulationSettings


def _one(args) -> tuple[int, int, str]:
    scenario, perturb, i, theta, seed = args
    sim, th = SimulationSettings(scenario, theta=theta, seed=seed, perturb=perturb).build()
    return i, seed, sim.run(th).reason.value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="parking")
    ap.add_argument("--perturb", default="wet", help="a perturbation, or nominal")
    ap.add_argument("--thetas", type=int, default=60, help="random θ (seeded 1..N) besides the default θ")
    ap.add_argument("--table", default=None, help="scan this table's rows instead of random θ")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    perturb = None if args.perturb == "nominal" else args.perturb
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.table:
        thetas = [list(r.theta) for r in load_table(args.table).rows]
    else:
        thetas = [None] + [list(np.random.default_rng(i).uniform(-3, 4, 5)) for i in range(1, args.thetas + 1)]
    tasks = [(args.scenario, perturb, i, th, s) for i, th in enumerate(thetas) for s in seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(_one, tasks))
    print(f"{args.scenario} under {args.perturb}: {len(thetas)} θ x {len(seeds)} episodes")
    print("runs ended:", dict(collections.Counter(r for _, _, r in results).most_common()))
    per = collections.defaultdict(list)
    for i, _, r in results:
        per[i].append(r)
    ok = sorted(i for i, rs in per.items() if all(r == "ok" for r in rs))
    print(f"θ that finished every episode: {len(ok)} of {len(thetas)}", ok[:20])


if __name__ == "__main__":
    main()
