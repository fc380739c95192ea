"""Cost per evaluation of the durable archive: committing one finished evaluation (``record``).

The archive uses a rollback journal with synchronous=FULL, so that every commit is in the main file
when ``record`` returns; the earlier archive used WAL with synchronous=NORMAL, which keeps commits
in the -wal file until a checkpoint. Both are timed in the same process on the same disk: one
iteration of --batch pending points, then each point recorded, medians over --repeats runs.

    python tools/bench_archive.py [--evaluations 400] [--batch 20] [--repeats 5] [--dir DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from adaptive_mpc.sim.objectives import EvaluationResult
from adaptive_mpc.tuning.archive import Archive

MODES = {"durable (journal=DELETE, synchronous=FULL)": None,
         "earlier (journal=WAL, synchronous=NORMAL)": ("WAL", "NORMAL")}


def time_records(directory: Path, mode: tuple[str, str] | None, evaluations: int, batch: int) -> float:
    """Seconds per recorded evaluation."""
    path = directory / f"bench-{time.perf_counter_ns()}.sqlite"
    archive = Archive.create(path, {"scenario_id": "bench"})
    if mode is not None:
        archive._db.execute(f"PRAGMA journal_mode={mode[0]}")
        archive._db.execute(f"PRAGMA synchronous={mode[1]}")
    rng = np.random.default_rng(0)
    spent = 0.0
    for k in range(evaluations // batch):
        thetas = -3 + 7 * rng.random((batch, 5))
        archive.begin_iteration(k, thetas, 0.1, "Rand", 0)
        for i, th in enumerate(thetas):
            r = EvaluationResult(tuple(th), tuple(rng.random(3)), True, "ok", 8400, 1.0, 1.0, 1.2, "")
            t0 = time.perf_counter()
            archive.record(k, i, r)
            spent += time.perf_counter() - t0
        archive.end_iteration(k, 0.01, {"hypervolume": 0.5})
    archive.close()
    for p in directory.glob(path.name + "*"):
        p.unlink()
    return spent / (evaluations // batch * batch)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evaluations", type=int, default=400)
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dir", type=Path, default=None, help="where the archives are written (default: a temp dir "
                                                          "on the disk of the working directory)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir or Path.cwd()) as tmp:
        times = {name: [] for name in MODES}
        for _ in range(args.repeats):  # interleaved, so both see the same disk load
            for name, mode in MODES.items():
                times[name].append(time_records(Path(tmp), mode, args.evaluations, args.batch))
    medians = {name: statistics.median(v) for name, v in times.items()}
    base = medians["earlier (journal=WAL, synchronous=NORMAL)"]
    if args.json:
        print(json.dumps({"per_evaluation_ms": {k: v * 1e3 for k, v in medians.items()},
                          "ratio": medians["durable (journal=DELETE, synchronous=FULL)"] / base}))
        return
    for name, med in medians.items():
        print(f"{name:45s} {med * 1e3:7.3f} ms per evaluation  ({med / base:.2f}x)")


if __name__ == "__main__":
    main()
