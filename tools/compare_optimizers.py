"""Median hypervolume of optimizers over seeds at one budget, with the paper's one-sided Wilcoxon
rank-sum test of each against Rand (5 % level).

    python tools/compare_optimizers.py --scenario tests/data/dtlz2_slow.toml \
        --optimizers Rand,TSEMO-A-VDP,qLogNEHVI-A-VDP --budget-evals 20 --seeds 5 [--backend process] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from scipy.stats import mannwhitneyu

from adaptive_mpc.tuning.calibrate import CalibrationConfig, calibrate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="dtlz2")
    ap.add_argument("--optimizers", default="Rand,TSEMO-A-VDP,qLogNEHVI-A-VDP")
    ap.add_argument("--budget-evals", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--backend", default="process")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    hv: dict[str, list[float]] = {}
    for name in args.optimizers.split(","):
        hv[name] = []
        for seed in range(args.seeds):
            print(f"{name} seed {seed} ...", file=sys.stderr, flush=True)
            with tempfile.TemporaryDirectory() as d:
                s = calibrate(CalibrationConfig(scenario=args.scenario, optimizer=name, seed=seed,
                                                budget_evals=args.budget_evals, backend=args.backend,
                                                out=Path(d) / "t.json"))
            hv[name].append(s.hypervolume)
    rows = []
    for name, values in hv.items():
        p = None
        if name != "Rand" and "Rand" in hv:
            p = float(mannwhitneyu(values, hv["Rand"], alternative="greater").pvalue)
        rows.append({"optimizer": name, "median_hv": statistics.median(values), "hv": values, "p_greater_than_rand": p})
    if args.json:
        print(json.dumps({"scenario": args.scenario, "budget_evals": args.budget_evals, "results": rows}))
        return 0
    print(f"{args.scenario}: {args.budget_evals} evaluations, {args.seeds} seeds")
    for r in rows:
        p = "" if r["p_greater_than_rand"] is None else f"  p(> Rand) = {r['p_greater_than_rand']:.3f}"
        print(f"{r['optimizer']:<17} median HV {r['median_hv']:.4f}{p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
