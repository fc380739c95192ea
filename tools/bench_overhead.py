"""Optimizer overhead per iteration of each MOBO variant at n = 50, 200, 500, 1000 observations.

For each n: the optimizer is told n evaluations of the urban-like synthetic problem (DTLZ2 with its
crash region), asks once to warm up its GP hyperparameters (as the previous iteration of a run
would have), is told one more batch and then timed on the next ask: GP fit(s), crash handling and
acquisition, i.e. the overhead t_o of one iteration. Medians over --repeats such iterations.
``--busy N`` keeps N other processes spinning on the CPU meanwhile, as the other runs of a
benchmark or anything else on a shared machine would.

The machine's speed is measured in the same process right before and after each measurement (a
shared machine's speed drifts within minutes): the median time of a 1000 x 1000 Cholesky
factorization on one core (float64, torch's LAPACK), the operation that bounds the GP fits at
large n. The issue that set the ask targets (0.2 / 0.5 / 2 s at n = 50 / 200 / 1000) measured
~12 ms for it on its machine; the table is also printed scaled to that machine (each time x
REFERENCE_CHOLESKY_S / the mean of its two Cholesky times). That is an estimate, close where the
factorizations dominate (n = 1000) and rougher at small n, where per-call overheads do.

    python tools/bench_overhead.py [--sizes 50,200,500,1000] [--batch 10] [--repeats 3] [--busy 1] [--json]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import json
import statistics
import sys
import time

import numpy as np
import torch

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.synthetic import SyntheticProblem
from adaptive_mpc.control.weights import unit_to_theta
from adaptive_mpc.tuning.optimizers import make_optimizer
from adaptive_mpc.tuning.surrogate import single_threaded

#: the one-core 1000 x 1000 Cholesky factorization on the machine of the issue's ask targets
REFERENCE_CHOLESKY_S = 0.012
VARIANTS = ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP", "qLogNEHVI-A-VDP")


def observations(problem: SyntheticProblem, x: np.ndarray, ideal, ref):
    res = [problem.evaluate(t) for t in unit_to_theta(x)]
    y = (np.array([r.objectives for r in res]) - ideal) / (ref - ideal)
    return y, np.array([r.feasible for r in res])


def bench(variant: str, n: int, batch: int, repeats: int, seed: int = 0) -> dict:
    sc, _ = load_scenario("dtlz2")
    problem = SyntheticProblem(sc)
    ideal, ref = np.array(sc.calibration.ideal), np.array(sc.calibration.reference)
    rng = np.random.default_rng(seed)
    opt = make_optimizer(variant, 5, seed)
    x = rng.random((n, 5))
    opt.tell(x, *observations(problem, x, ideal, ref))
    opt.ask(batch)  # warm-up: the hyperparameters of "the previous iteration"
    times = []
    for _ in range(repeats):
        x = rng.random((batch, 5))
        opt.tell(x, *observations(problem, x, ideal, ref))
        t0 = time.perf_counter()
        got = opt.ask(batch)
        times.append(time.perf_counter() - t0)
    return {"variant": variant, "n": n, "batch": len(got), "overhead_s_median": statistics.median(times),
            "overhead_s_max": max(times), "repeats": repeats}


def cholesky_time(n: int = 1000, repeats: int = 7) -> float:
    """Median seconds of one n x n Cholesky factorization (float64) on one core, as the optimizer
    runs its math (``single_threaded``)."""
    x = torch.rand(n, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    k = torch.exp(-0.5 * torch.cdist(x, x) ** 2 / 0.3**2) + 1e-4 * torch.eye(n, dtype=torch.float64)
    times = []
    with single_threaded():
        torch.linalg.cholesky(k)  # warm-up
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.linalg.cholesky(k)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _spin() -> None:
    while True:
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="50,200,500,1000")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--batch", type=int, default=10, help="batch size of the adaptive variants")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--busy", type=int, default=0, help="other processes spinning on the CPU meanwhile")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    spinners = [mp.Process(target=_spin, daemon=True) for _ in range(args.busy)]
    for p in spinners:
        p.start()
    try:
        rows = _measure(args)
    finally:
        for p in spinners:
            p.terminate()
    if args.json:
        print(json.dumps({"results": rows, "busy": args.busy, "reference_cholesky_s": REFERENCE_CHOLESKY_S}))
        return 0
    sizes = sorted({r["n"] for r in rows})
    busy = f"; {args.busy} other process(es) spinning" if args.busy else ""
    print(f"optimizer overhead per iteration in s (median of {args.repeats}; adaptive variants ask {args.batch}{busy})")
    print(f"{'variant':<17}" + "".join(f"{'n=' + str(n):>10}" for n in sizes))
    _print_cells(rows, sizes, "overhead_s_median", "{:>10.2f}")
    print("1000 x 1000 Cholesky on one core around each measurement (mean of before and after), ms")
    _print_cells(rows, sizes, "cholesky_1000_ms", "{:>10.1f}")
    print(f"scaled to the targets' machine ({1e3 * REFERENCE_CHOLESKY_S:.0f} ms for that Cholesky; an estimate)")
    _print_cells(rows, sizes, "overhead_s_scaled", "{:>10.2f}")
    return 0


def _print_cells(rows: list[dict], sizes: list[int], key: str, fmt: str) -> None:
    """One line per variant: its rows' ``key`` at each size."""
    for v in dict.fromkeys(r["variant"] for r in rows):
        cells = {r["n"]: r[key] for r in rows if r["variant"] == v}
        print(f"{v:<17}" + "".join(fmt.format(cells[n]) for n in sizes))


def _measure(args) -> list[dict]:
    rows = []
    for v in args.variants.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            print(f"{v} n={n} ...", end=" ", file=sys.stderr, flush=True)
            before = cholesky_time()
            row = bench(v, n, args.batch, args.repeats)
            chol = [before, cholesky_time()]
            row.update(cholesky_1000_s=chol, cholesky_1000_ms=1e3 * statistics.mean(chol),
                       overhead_s_scaled=row["overhead_s_median"] * REFERENCE_CHOLESKY_S / statistics.mean(chol))
            rows.append(row)
            print(f"{row['overhead_s_median']:.2f} s", file=sys.stderr, flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
