"""Summarize benchmark reports against the default for the calibration page: median HV and crash
share at evaluation counts, the one-sided p-value of "the default's HV greater than the peer's",
and each optimizer's median ask time (from the run archives).

    python tools/peer_table.py docs/benchmarks/urban-peers-300 [--default TSEMO-A-VDPF-warp]
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import statistics
from pathlib import Path


def ask_times(runs: Path, optimizer: str) -> tuple[float, float]:
    """(median ask, median of each run's last ten asks) in seconds over the optimizer's archives."""
    medians, lasts = [], []
    for archive in sorted(runs.glob(f"{optimizer}-seed*.sqlite")):
        with sqlite3.connect(f"file:{archive}?mode=ro", uri=True) as db:
            asks = [row[0] for row in db.execute("SELECT ask_overhead_s FROM iterations ORDER BY iteration")]
        if asks:
            medians.append(statistics.median(asks))
            lasts.append(statistics.median(asks[-10:]))
    return (statistics.median(medians) if medians else float("nan"),
            statistics.median(lasts) if lasts else float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--default", default="TSEMO-A-VDPF-warp")
    args = ap.parse_args()
    report = json.loads((args.folder / "report.json").read_text())
    at = report["at_evaluations"]
    counts = at["counts"]
    n_runs: dict[str, int] = {}
    for run in report["runs"]:
        n_runs[run["optimizer"]] = n_runs.get(run["optimizer"], 0) + 1
    print(f"| optimizer | runs | {' | '.join(f'{c} evals: HV / crashes / p' for c in counts)} | median ask (last ten) |")
    print("|---|---|" + "---|" * len(counts) + "---|")
    for name, per in at["optimizers"].items():
        cells = []
        for c in counts:
            cell = per.get(str(c))
            if cell is None:
                cells.append("–")
                continue
            p = "" if name == args.default else at["optimizers"][args.default].get(str(c), {}).get(
                "p_greater", {}).get(name)
            p_text = "" if p in ("", None) else f" / {p:.3g}"
            cells.append(f"{cell['median_hv']:.4f} / {cell['median_crash_share']:.2f}{p_text}")
        ask, last = ask_times(args.folder / "runs", name)
        n = n_runs.get(name, 0)
        label = f"**{name}** (the default)" if name == args.default else name
        print(f"| {label} | {n} | {' | '.join(cells)} | {ask:.3g} s ({last:.3g} s) |")

    steps = report.get("medians_at_steps", {})
    grid = sorted({k for per in steps.values() for k in per}, key=float)
    if grid:
        print()
        print(f"| optimizer | {' | '.join(f'HV at {g} steps' for g in grid)} |")
        print("|---|" + "---|" * len(grid))
        for name, per in steps.items():
            print(f"| {name} | {' | '.join(f'{per[g]:.4f}' if per.get(g) is not None else '–' for g in grid)} |")


if __name__ == "__main__":
    main()
