"""A peer's ask time with its library's own threads against one core (``tuning.threads.one_core``,
as the calibration loop asks every optimizer), told the first n evaluations of a run archive, with
a busy process beside it on each other core (as the evaluation workers or a second benchmark run
hold them). Median over repeats; the ratio is of the two medians, measured in the same process.

    python tools/bench_peer_ask.py --peer Ax --archive docs/benchmarks/urban-peers-300/runs/TSEMO-A-VDPF-warp-seed20.sqlite \
        --told 25,50,100 --repeats 3

``--one-core-only`` times the one-core ask alone (what a calibration's asks cost, as at 300 told
evaluations, where the ask with the library's own threads beside a busy core takes minutes).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import front_gap  # tools/: an archive's evaluations as an optimizer is told them
import numpy as np

from adaptive_mpc.control.weights import THETA_DIM
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.tuning.archive import Archive
from adaptive_mpc.tuning.optimizers import make_optimizer
from adaptive_mpc.tuning.threads import one_core


def spin(stop) -> None:
    x = np.random.default_rng(0).random((200, 200))
    while not stop.is_set():
        x = np.tanh(x @ x)


def told(path: Path):
    """(unit-box x, normalized y, feasible, steps, margin) of an archive's done evaluations (crashed ones too), on
    its scenario's normalization."""
    archive = Archive.read(path)
    try:
        meta = archive.meta()
    finally:
        archive.close()
    where = meta["scenario_path"] if Path(meta["scenario_path"]).exists() else meta["scenario_id"]
    cal = load_scenario(where)[0].calibration
    return front_gap.told(path, np.array(cal.ideal), np.array(cal.reference))


def ask_s(peer: str, data, n: int, seed: int, limit) -> float:
    x, y, ok, steps, margin = (a[:n] for a in data)
    optimizer = make_optimizer(peer, THETA_DIM, seed, n_objectives=y.shape[1])
    with limit():
        optimizer.tell(x, y, ok, steps, margin)
        client = getattr(optimizer, "client", None)
        if client is not None:
            # Ax's default strategy opens with the centre of the box wherever it stands: abandon that
            # trial (neither data nor pending), so the timed ask is its model-based one
            optimizer.ask(1)
            for index in list(optimizer._pending):
                client.mark_trial_abandoned(index)
            optimizer._pending.clear()
        t0 = time.perf_counter()
        optimizer.ask(1)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peer", default="Ax")
    ap.add_argument("--archive", type=Path, required=True, help="a run archive whose evaluations the peer is told")
    ap.add_argument("--told", default="25,50,100", help="numbers of told evaluations")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--busy", type=int, default=(os.cpu_count() or 2) - 1,
                    help="busy processes beside the ask (default: one per other core)")
    ap.add_argument("--one-core-only", action="store_true", help="time the one-core ask alone")
    args = ap.parse_args()
    data = told(args.archive)
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    busy = [ctx.Process(target=spin, args=(stop,), daemon=True) for _ in range(args.busy)]
    for p in busy:
        p.start()
    try:
        print(f"{args.peer}, told evaluations of {args.archive.name}, {args.busy} busy process(es) beside it, "
              f"{os.cpu_count()} cores; median of {args.repeats}")
        heads = (["told", "ask, one core"] if args.one_core_only
                 else ["told", "ask, library's threads", "ask, one core", "ratio"])
        print("| " + " | ".join(heads) + " |")
        print("|" + "---|" * len(heads))
        for n in (int(v) for v in args.told.split(",")):
            if n > len(data[0]):
                raise SystemExit(f"--told {n}: the archive holds {len(data[0])} evaluations")
            free, one = [], []
            for r in range(args.repeats):  # alternated, so drifting load hits both alike
                if not args.one_core_only:
                    free.append(ask_s(args.peer, data, n, r, nullcontext))
                one.append(ask_s(args.peer, data, n, r, one_core))
            b = statistics.median(one)
            cells = [f"{b:.2f} s"]
            if free:
                a = statistics.median(free)
                cells = [f"{a:.2f} s", *cells, f"{a / b:.1f}"]
            print(f"| {n} | " + " | ".join(cells) + " |", flush=True)
    finally:
        stop.set()
        for p in busy:
            p.join(timeout=5)


if __name__ == "__main__":
    main()
