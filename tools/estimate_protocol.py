"""What the paper's full protocol (paper-bo to 1e7 steps and paper-all to 3.25e7 steps, 10 seeds each,
--time-model paper) would cost in CPU hours, extrapolated from a finished smaller benchmark.

From the benchmark's archives under DIR/runs: each optimizer's overhead per iteration against the
number of evaluations it was told (t = t0 + c n^3, see ``ask_model``), its mean evaluation wall time
and steps per evaluation. Asks measured elsewhere at larger n (``--ask-at NAME:N=S``, e.g. from
tools/bench_overhead.py at n = 1000) set the growth. Each
run is then played forward under the paper's time model: an ask, a batch (one point for the "-1"
variants, the paper's adaptive size for "-A", a generation for the rest), its steps and overhead
steps, until the budget. Optimizers the benchmark did not run borrow from one it did (``--like``).

    python tools/estimate_protocol.py DIR [--ask-at TSEMO-A-VDP:1000=11.3] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from adaptive_mpc.tuning.archive import Archive
from adaptive_mpc.tuning.batch import P_OVERHEAD_DESIRED
from adaptive_mpc.tuning.cost import PAPER_SECONDS_PER_STEP
from adaptive_mpc.tuning.optimizers import MOBO_SPECS

PROTOCOL = {  # the paper's Figs. 2 and 4, 10 seeds each
    "paper-bo": (1e7, ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP")),
    "paper-all": (3.25e7, ("TSEMO-A-VDP", "NSGA-II", "MOPSO-MC", "Rand", "Grid")),
}
SEEDS = 10
LIKE = {"TSEMO-1-C": "TSEMO-A-C", "TSEMO-1-VDP": "TSEMO-A-VDP", "EIM-1-VDP": "TSEMO-A-VDP", "MOPSO-MC": "Rand",
        "Grid": "Rand"}


def measured(directory: Path) -> dict[str, dict]:
    """Per optimizer: (n, ask seconds) of every iteration, evaluation wall time and steps per evaluation."""
    out: dict[str, dict] = {}
    for path in sorted((directory / "runs").glob("*.sqlite")):
        archive = Archive.read(path)
        try:
            name = archive.meta()["optimizer"]
            rows = [r for r in archive.rows() if r.done]
            iterations = archive.iterations()
        finally:
            archive.close()
        d = out.setdefault(name, {"n": [], "ask_s": [], "wall_s": [], "steps": []})
        told = 0
        for it in iterations:
            d["n"].append(told)
            d["ask_s"].append(it["ask_overhead_s"] + (it["tell_overhead_s"] or 0.0))
            told += it["batch_size"]
        d["wall_s"] += [r.result.wall_time_s for r in rows]
        d["steps"] += [r.result.steps for r in rows]
    return out


def ask_model(n: list[int], s: list[float], anchors: list[tuple[int, float]]):
    """t(n) = t0 + c * n^3: t0 the median measured overhead of an iteration, c through the anchors
    (asks measured at larger n elsewhere) or, without one, least squares on the measured iterations;
    the GP fits are O(n^3), which dominates from a few hundred observations on."""
    pts = [(k, v) for k, v in zip(n, s, strict=True) if k >= 5]
    if not pts:
        return lambda k: 0.0
    t0 = float(np.median([v for _, v in pts]))
    fit = anchors or pts
    k3 = np.array([float(k) ** 3 for k, _ in fit])
    c = max(0.0, float(np.dot(k3, [v - t0 for _, v in fit]) / np.dot(k3, k3)))
    return lambda k: t0 + c * k**3


def play(name: str, budget: float, ask, wall_s: float, steps: float) -> dict:
    """One run forward under the paper's time model: CPU seconds, evaluations, asks."""
    t_sim = steps * PAPER_SECONDS_PER_STEP
    spec = MOBO_SPECS.get(name)  # the model-based variants ask once per iteration; the others draw their batches
    n, used, cpu, asks = 0, 0.0, 0.0, 0
    while used < budget:
        if spec is None:
            n_left = math.ceil((budget - used) / steps)
            cpu += n_left * wall_s
            n += n_left
            break
        t_o = ask(n) if n else 0.0
        batch = 5 if n == 0 else (max(1, math.ceil(t_o / (P_OVERHEAD_DESIRED * t_sim))) if spec.batch == "A" else 1)
        used += batch * steps + t_o / PAPER_SECONDS_PER_STEP
        cpu += t_o + batch * wall_s
        n, asks = n + batch, asks + 1
    return {"cpu_h": cpu / 3600, "evaluations": n, "asks": asks}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("directory", type=Path)
    ap.add_argument("--ask-at", action="append", default=[], help="NAME:N=SECONDS, an ask time measured elsewhere")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    data = measured(args.directory)
    if not data:
        print(f"no archives under {args.directory / 'runs'}", file=sys.stderr)
        return 2
    anchors: dict[str, list[tuple[int, float]]] = {}
    for spec in args.ask_at:
        name, _, rest = spec.partition(":")
        k, _, v = rest.partition("=")
        anchors.setdefault(name, []).append((int(k), float(v)))
    report = {"from": str(args.directory), "seeds": SEEDS, "presets": {}}
    for preset, (budget, names) in PROTOCOL.items():
        rows = {}
        for name in names:
            src = name if name in data else LIKE.get(name)
            if src not in data:
                rows[name] = None
                continue
            d = data[src]
            ask = ask_model(d["n"], d["ask_s"], anchors.get(name, anchors.get(src, [])))
            run = play(name, budget, ask, float(np.mean(d["wall_s"])), float(np.mean(d["steps"])))
            rows[name] = {**run, "like": None if src == name else src, "cpu_h_all_seeds": run["cpu_h"] * SEEDS}
        report["presets"][preset] = {"budget_steps": budget, "optimizers": rows,
                                     "cpu_h": sum(r["cpu_h_all_seeds"] for r in rows.values() if r)}
    report["cpu_h"] = sum(p["cpu_h"] for p in report["presets"].values())
    if args.json:
        print(json.dumps(report))
        return 0
    for preset, p in report["presets"].items():
        print(f"{preset}: {p['budget_steps']:.3g} steps, {SEEDS} seeds: {p['cpu_h']:.0f} CPU-h")
        for name, r in p["optimizers"].items():
            if r is None:
                print(f"  {name:<14} (nothing measured to borrow from)")
                continue
            like = f"  (ask and evaluation times of {r['like']})" if r["like"] else ""
            print(f"  {name:<14} {r['cpu_h']:6.2f} CPU-h per run, {r['evaluations']:5d} evaluations, "
                  f"{r['asks']:5d} asks{like}")
    print(f"total: {report['cpu_h']:.0f} CPU-h")
    return 0


if __name__ == "__main__":
    sys.exit(main())
