"""Where a peer's front beats a MOBO's, and why the MOBO did not go there: per seed of a benchmark
report, the peer's Pareto points that add hypervolume over the MOBO's final front, and at those
points what the MOBO's models believed at the end of its run (refitted on its archive as its next
ask would): its GPs' predicted objectives against the measured ones, its posterior probability of
finishing (TSEMO keeps candidates of at least ``FEASIBLE_PROBABILITY``), and how many of its own
evaluations lie near them.

    python tools/front_gap.py docs/benchmarks/highway-peers-100 --peer Optuna-TPE-pruned
"""

from __future__ import annotations

import argparse
import json
import statistics
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import norm

from adaptive_mpc.control.weights import THETA_DIM, theta_to_unit
from adaptive_mpc.tuning.archive import Archive
from adaptive_mpc.tuning.indicators import hypervolume, normalize_objectives, pareto_mask
from adaptive_mpc.tuning.optimizers import DEFAULT, make_optimizer
from adaptive_mpc.tuning.optimizers.acquisitions import FEASIBLE_PROBABILITY

NEAR = 0.25  # a MOBO evaluation this close (unit-box distance) to a gap point counts as a visit


def told(path: Path, ideal: np.ndarray, reference: np.ndarray):
    """(unit-box x, normalized y, feasible, steps, margin) of an archive's finished evaluations."""
    archive = Archive.read(path)
    try:
        rows = [r for r in archive.rows() if r.done]
    finally:
        archive.close()
    x = theta_to_unit(np.array([r.theta for r in rows]))
    y = normalize_objectives(np.array([r.result.objectives for r in rows], dtype=float), ideal, reference)
    ok = np.array([r.result.feasible for r in rows], dtype=bool)
    steps = np.array([r.result.steps for r in rows], dtype=float)
    margin = np.array([np.nan if r.result.margin is None else r.result.margin for r in rows], dtype=float)
    return x, y, ok, steps, margin


def front(y: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Indices of the finished runs' Pareto points inside the reference box."""
    idx = np.flatnonzero(ok & np.all(y < 1.0, axis=1))
    return idx[pareto_mask(y[idx])]


def gap(mobo: Path, peer: Path, name: str, seed: int, ideal: np.ndarray, reference: np.ndarray) -> dict:
    x, y, ok, steps, margin = told(mobo, ideal, reference)
    px, py, pok, _, _ = told(peer, ideal, reference)
    own, theirs = front(y, ok), front(py, pok)
    base = hypervolume(y[own])
    # the peer's front points that add hypervolume over the MOBO's front
    adds = np.array([hypervolume(np.vstack([y[own], py[i]])) > base + 1e-12 for i in theirs], dtype=bool)
    points = theirs[adds]
    out = {"seed": seed, "hv": base, "peer_hv": hypervolume(py[theirs]),
           "union_hv": hypervolume(np.vstack([y[own], py[theirs]])), "gap_points": len(points)}
    if not len(points):
        return out
    optimizer = make_optimizer(name, THETA_DIM, seed, n_objectives=y.shape[1])
    optimizer.tell(x, y, ok, steps, margin)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitted = optimizer.fit()
        m = y.shape[1]
        mu, _ = fitted.surrogate.predict(px[points], output=list(range(m)))
        predicted = fitted.warp.inverse(mu)
        if fitted.constrained:
            mu_f, sd_f = fitted.surrogate.predict(px[points], output=m)
            p = norm.cdf(mu_f / np.maximum(sd_f, 1e-12))
        else:
            p = np.ones(len(points))
    distance = np.linalg.norm(px[points][:, None, :] - x[None, :, :], axis=2)
    peer_near = np.linalg.norm(px[points][:, None, :] - px[None, :, :], axis=2).min(axis=0) < NEAR
    out.update({
        "overestimate": np.median(predicted - py[points], axis=0).tolist(),
        "p_finish": float(np.median(p)), "share_kept": float(np.mean(p >= FEASIBLE_PROBABILITY)),
        "visits": int(np.sum(distance.min(axis=0) < NEAR)),
        "visit_crashes": int(np.sum((distance.min(axis=0) < NEAR) & ~ok)),
        "peer_visits": int(peer_near.sum()), "peer_visit_crashes": int(np.sum(peer_near & ~pok)),
        "peer_evaluations": len(py),
    })
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="a benchmark's --out folder (report.json and runs/)")
    ap.add_argument("--peer", required=True)
    ap.add_argument("--mobo", default=DEFAULT, help="a MOBO variant of the report (default: %(default)s)")
    args = ap.parse_args()
    report = json.loads((args.folder / "report.json").read_text())
    ideal, reference = (np.array(report["normalization"][k], dtype=float) for k in ("ideal", "reference"))
    seeds = sorted({r["seed"] for r in report["runs"] if r["optimizer"] == args.mobo})
    runs = args.folder / "runs"
    print(f"| seed | {args.mobo} HV | {args.peer} HV | both fronts' HV | {args.peer}'s points beyond "
          f"{args.mobo}'s front | {args.mobo}'s GPs' overestimate there (median, per objective) | "
          f"its P(finish) there (median; share ≥ {FEASIBLE_PROBABILITY}) | its evaluations within {NEAR} "
          f"(crashed) | {args.peer}'s (crashed) |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for seed in seeds:
        mobo, peer = runs / f"{args.mobo}-seed{seed}.sqlite", runs / f"{args.peer}-seed{seed}.sqlite"
        if not (mobo.exists() and peer.exists()):
            continue
        g = gap(mobo, peer, args.mobo, seed, ideal, reference)
        rows.append(g)
        if not g["gap_points"]:
            print(f"| {seed} | {g['hv']:.4f} | {g['peer_hv']:.4f} | {g['union_hv']:.4f} | 0 | – | – | – | – |")
            continue
        over = " / ".join(f"{v:+.2f}" for v in g["overestimate"])
        print(f"| {seed} | {g['hv']:.4f} | {g['peer_hv']:.4f} | {g['union_hv']:.4f} | {g['gap_points']} | {over} | "
              f"{g['p_finish']:.2f}; {g['share_kept']:.2f} | {g['visits']} ({g['visit_crashes']}) | "
              f"{g['peer_visits']} of {g['peer_evaluations']} ({g['peer_visit_crashes']}) |")
    if rows:
        print(f"\nmedian HV {args.mobo} {statistics.median(r['hv'] for r in rows):.4f}, {args.peer} "
              f"{statistics.median(r['peer_hv'] for r in rows):.4f}, both fronts "
              f"{statistics.median(r['union_hv'] for r in rows):.4f}")


if __name__ == "__main__":
    main()
