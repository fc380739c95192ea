"""The scheduled mission under each perturbation: crashes, scores and how each leg ended, per seed.

    python tools/bench_perturbations.py --mission tour --seeds 0-9 --perturb nominal,heavy,light,wet,delay,noise

A perturbation a leg's world cannot model (``wind`` on the highway-env legs) is reported as
refused; a seed on which a leg cannot start (a parking lot without a plan) is skipped. Prints one
line per perturbation and seed, then a summary table; ``--json`` writes the rows to a file.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np

from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.schedule.mission import MissionSettings
from adaptive_mpc.schedule.validate import parse_seeds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default="tour")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--perturb", default="nominal,heavy,light,wet,delay,noise,wind")
    ap.add_argument("--json", default=None, help="write the rows to this file")
    args = ap.parse_args()
    rows = []
    for name in args.perturb.split(","):
        spec = None if name == "nominal" else name
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                prepared = MissionSettings(args.mission, perturb=spec).prepare()  # the worlds, built once
        except AdaptiveMPCError as exc:
            rows.append({"perturbation": name, "refused": str(exc)})
            print(f"{name:8s}: refused ({exc})", flush=True)
            continue
        for seed in parse_seeds(args.seeds):
            t0 = time.perf_counter()
            why = prepared.runner.cannot_start(seed)
            if why is not None:
                print(f"{name:8s} seed {seed}: cannot start ({why})", flush=True)
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = prepared.runner.run(prepared.scheduler, prepared.fixed, seed=seed)
            legs = {g.leg.name: g.outcome.reason.value for g in result.legs}
            sup = result.to_dict()["supervisor"]["interventions"]
            rows.append({"perturbation": name, "seed": seed, "score": result.score, "crashes": result.crashes,
                         "switches": result.switches, "interventions": sup, "legs": legs,
                         "wall_s": time.perf_counter() - t0})
            print(f"{name:8s} seed {seed}: score {result.score:.4f}, crashes {result.crashes}, supervisor "
                  f"interventions {sup}, legs {legs}", flush=True)
    print("\n| perturbation | runs | crashed | median score | supervisor interventions | crashed legs |")
    print("|---|---|---|---|---|---|")
    for name in args.perturb.split(","):
        mine = [r for r in rows if r["perturbation"] == name]
        if mine and "refused" in mine[0]:
            print(f"| {name} | refused | | | | {mine[0]['refused']} |")
            continue
        crashed = [f"s{r['seed']} {leg}: {why}" for r in mine for leg, why in r["legs"].items() if why != "ok"]
        scores = [r["score"] for r in mine if np.isfinite(r["score"])]
        med = f"{np.median(scores):.4f}" if scores else "–"
        print(f"| {name} | {len(mine)} | {sum(r['crashes'] > 0 for r in mine)} | {med} | "
              f"{sum(r['interventions'] for r in mine)} | {'; '.join(crashed) or '–'} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1, default=float)


if __name__ == "__main__":
    main()
