"""A benchmark's runs read back from their archives and compared over simulation steps.

- **HV over steps**, per evaluation in the archive's order (iteration, then batch index; a NSGA-II
  generation is ~8e5 steps, so per-iteration points would hide its progress), on the scenario's
  fixed normalization. Steps count the optimizer's overhead as in the paper: each iteration's ask
  overhead before its evaluations, its tell overhead after them; also without the overhead (the
  paper's footnote). Each run's curve is read on one log-spaced grid of steps common to all runs
  (HV 0 before a run's first feasible point).
- **Tests**: at every grid point, the one-sided Mann–Whitney U (Wilcoxon rank-sum) test of the
  optimizer with the highest median against each other one; it is *significantly best* there when
  every test gives p < ``ALPHA`` and every optimizer still has at least half of its runs there (runs
  with a budget of evaluations end at different steps). The ranges of steps where an optimizer is
  significantly best are the report's table.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.archive import META_DEFAULTS, Archive
from adaptive_mpc.tuning.cost import cumulative_steps
from adaptive_mpc.tuning.indicators import hypervolume, normalize_objectives, pareto_mask

# "the non-parametric one sided Wilcoxon rank sum test is used with a significance level of \SI{5}{\%}"
ALPHA = 0.05
GRID_POINTS = 60


@dataclass
class RunCurve:
    """One run read back from its archive, a value per finished evaluation in archive order."""

    optimizer: str
    seed: int
    steps: np.ndarray  # cumulative simulation steps including the optimizer's overhead
    sim_steps: np.ndarray  # cumulative simulation steps alone
    overhead_steps: np.ndarray  # cumulative overhead steps
    hypervolume: np.ndarray
    front: np.ndarray  # final normalized non-dominated feasible objectives
    crashes: int
    wall_time_s: float  # the evaluations' wall time
    time_model: str | float = "measured"  # the run's CalibrationSettings.time_model
    overhead_s: float = 0.0  # the optimizer's measured overhead (ask + tell) of the closed iterations
    batch_sizes: tuple[int, ...] = ()  # per iteration
    batch_rule: str = "paper"  # the run's CalibrationSettings.batch_rule
    crash_flags: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per finished evaluation: 1.0 crashed

    @property
    def evaluations(self) -> int:
        return len(self.steps)


def read_curve(archive_path: str | Path, ideal, reference) -> RunCurve:
    """The HV-over-steps curve of one archived run (finished evaluations only)."""
    archive = Archive.read(archive_path)
    try:
        meta, rows, iterations = archive.meta(), archive.rows(), {it["iteration"]: it for it in archive.iterations()}
    finally:
        archive.close()
    sim, over = cumulative_steps(rows, iterations)
    hv: list[float] = []
    points: list[np.ndarray] = []
    wall, flags = 0.0, []
    for row in rows:
        if not row.done:
            continue
        r = row.result
        wall += r.wall_time_s
        ok = r.feasible and all(np.isfinite(r.objectives))
        if ok:
            points.append(normalize_objectives(np.array([r.objectives]), ideal, reference)[0])
        flags.append(0.0 if ok else 1.0)
        hv.append(hypervolume(np.array(points)) if points else 0.0)
    y = np.array(points).reshape(-1, len(ideal))
    front = y[pareto_mask(y)] if len(y) else y
    return RunCurve(meta.get("optimizer", "?"), int(meta.get("seed", -1)), sim + over, sim, over, np.array(hv),
                    front, int(sum(flags)), wall, meta.get("time_model", "measured"),
                    sum(it.get("overhead_s") or 0.0 for it in iterations.values()),
                    tuple(it["batch_size"] for _, it in sorted(iterations.items())),
                    meta.get("batch_rule", META_DEFAULTS["batch_rule"]), np.array(flags))


def step_grid(curves: Sequence[RunCurve], n: int = GRID_POINTS, with_overhead: bool = True) -> np.ndarray:
    """n log-spaced step counts from the smallest first evaluation to the largest run's end."""
    ends = [(c.steps if with_overhead else c.sim_steps) for c in curves if c.evaluations]
    if not ends:
        raise ConfigError("no finished evaluation in any run of the benchmark")
    lo, hi = min(e[0] for e in ends), max(e[-1] for e in ends)
    return np.geomspace(max(lo, 1.0), max(hi, lo * 1.0001, 1.0001), n)


def hv_at(curve: RunCurve, grid: np.ndarray, with_overhead: bool = True) -> np.ndarray:
    """The run's hypervolume at each grid point: that of its last evaluation within the steps (0
    before its first); NaN beyond the run's end (a run that stopped early says nothing there)."""
    steps = curve.steps if with_overhead else curve.sim_steps
    idx = np.searchsorted(steps, grid, side="right") - 1
    out = np.where(idx >= 0, curve.hypervolume[np.clip(idx, 0, None)] if len(steps) else 0.0, 0.0)
    return np.where(grid > (steps[-1] if len(steps) else 0.0) * (1 + 1e-9), np.nan, out)


@dataclass
class Comparison:
    grid: list[float]
    optimizers: list[str]
    median: dict[str, list[float]]
    q25: dict[str, list[float]]
    q75: dict[str, list[float]]
    best: list[str | None]  # highest median at each grid point
    p_values: list[dict[str, float]]  # the best against each other optimizer
    significant: list[str | None]  # the best where every test gives p < ALPHA
    ranges: list[dict] = field(default_factory=list)  # stretches of the grid where one is significantly best
    runs_present: dict[str, list[int]] = field(default_factory=dict)  # per grid point, the runs not yet ended


def compare(curves: Sequence[RunCurve], grid: np.ndarray, with_overhead: bool = True, alpha: float = ALPHA) -> Comparison:
    """Medians, quartiles and one-sided Mann–Whitney U tests of the optimizers' HV at every grid point."""
    from scipy.stats import mannwhitneyu

    names = list(dict.fromkeys(c.optimizer for c in curves))
    hv = {n: np.array([hv_at(c, grid, with_overhead) for c in curves if c.optimizer == n]) for n in names}
    with warnings.catch_warnings():  # beyond every run's end a column is all NaN: its statistics are NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        med = {n: np.nanmedian(v, axis=0) for n, v in hv.items()}
        q25 = {n: np.nanpercentile(v, 25, axis=0) for n, v in hv.items()}
        q75 = {n: np.nanpercentile(v, 75, axis=0) for n, v in hv.items()}
    present = {n: np.isfinite(v).sum(axis=0) for n, v in hv.items()}  # per grid point, the runs not yet ended
    best, pv, sig = [], [], []
    for j in range(len(grid)):
        here = {n: hv[n][:, j][np.isfinite(hv[n][:, j])] for n in names}
        ranked = [n for n in names if len(here[n])]
        top = max(ranked, key=lambda n: (np.median(here[n]), -names.index(n))) if ranked else None
        best.append(top)
        p = {}
        for other in ranked:
            if other != top:
                p[other] = float(mannwhitneyu(here[top], here[other], alternative="greater").pvalue)
        pv.append(p)
        # named only where every optimizer still has most of its runs: beyond the end of one's runs
        # the others would be "best" against a subset, and a few long runs are not the optimizer
        everyone = all(most_runs_present(present[n][j], len(hv[n])) for n in names)
        sig.append(top if everyone and top is not None and p and all(v < alpha for v in p.values()) else None)
    comp = Comparison([float(g) for g in grid], names, {n: _list(v) for n, v in med.items()},
                      {n: _list(v) for n, v in q25.items()}, {n: _list(v) for n, v in q75.items()}, best, pv, sig)
    comp.ranges = significant_ranges(grid, sig)
    comp.runs_present = {n: [int(k) for k in v] for n, v in present.items()}
    return comp


def most_runs_present(present, runs: int):
    """Whether at least half of an optimizer's ``runs`` go on, given how many are ``present`` (per
    grid point, or an array of them): where an optimizer's median and tests speak for it."""
    return 2 * np.asarray(present) >= runs


def significant_ranges(grid: np.ndarray, significant: Sequence[str | None]) -> list[dict]:
    """Maximal stretches of consecutive grid points where the same optimizer is significantly best."""
    out, start = [], None
    for j, name in enumerate([*significant, None]):
        if start is not None and (name != significant[start] or j == len(significant)):
            out.append({"optimizer": significant[start], "from_steps": float(grid[start]),
                        "to_steps": float(grid[j - 1]), "points": j - start})
            start = None
        if start is None and j < len(significant) and name is not None:
            start = j
    return out


def true_hypervolume(scenario) -> float | None:
    """The hypervolume of the true Pareto front where it is known analytically: DTLZ2 with three
    objectives (the front is the unit sphere's positive octant), an ideal at 0 and a crash region
    that misses the Pareto set (x3..x5 = 0.5). In the normalized space the front is the octant of
    the ellipsoid with semi-axes 1 / r_i (r the reference), and a point of the unit box is
    dominated exactly when it lies outside it: HV = 1 - (pi / 6) / (r1 r2 r3). None otherwise."""
    if getattr(scenario, "problem", None) != "dtlz2":  # a synthetic test problem's
        return None
    ideal, ref = np.array(scenario.calibration.ideal), np.array(scenario.calibration.reference)
    if len(ref) != 3 or np.any(ideal != 0) or np.any(ref < 1):
        return None
    region = scenario.crash_region
    if region is not None:
        c = np.asarray(region.centre, dtype=float)
        gap = np.r_[np.clip(c[:2], 0, 1) - c[:2], 0.5 - c[2:]]  # nearest point of the Pareto set
        if np.linalg.norm(gap) <= region.radius:
            return None
    return float(1.0 - (math.pi / 6.0) / np.prod(ref))


CHECKPOINTS = (1e6, 3e6, 1e7, 3.25e7)  # the paper's budgets of Figs. 2 and 4 among them


def medians_at(curves: Sequence[RunCurve], checkpoints: Sequence[float] = CHECKPOINTS) -> dict:
    """Each optimizer's median HV at the checkpoints (steps incl. overhead) that some run reached."""
    reached = [s for s in checkpoints if any(c.evaluations and c.steps[-1] >= s for c in curves)]
    out = {}
    for n in dict.fromkeys(c.optimizer for c in curves):
        if not reached:
            out[n] = {}
            continue
        v = np.array([hv_at(c, np.array(reached)) for c in curves if c.optimizer == n]).reshape(-1, len(reached))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out[n] = {f"{s:.3g}": (None if not np.isfinite(m) else float(m)) for s, m in zip(reached, np.nanmedian(v, 0))}
    return out


EVAL_COUNTS = (25, 50, 100, 300, 1000)


def at_evaluations(curves: Sequence[RunCurve], counts: Sequence[int] = EVAL_COUNTS) -> dict:
    """Per optimizer at each evaluation count that all its runs reached: median HV, median crash
    share, and the one-sided Mann–Whitney U p-value of "its HV exceeds each other optimizer's"
    (both with every run at that count)."""
    from scipy.stats import mannwhitneyu

    names = list(dict.fromkeys(c.optimizer for c in curves))
    hv = {n: {} for n in names}
    crash = {n: {} for n in names}
    for n in names:
        runs = [c for c in curves if c.optimizer == n]
        for k in counts:
            if runs and all(c.evaluations >= k for c in runs):
                hv[n][k] = np.array([c.hypervolume[k - 1] for c in runs])
                crash[n][k] = float(np.median([c.crash_flags[:k].mean() for c in runs]))
    out = {"counts": [k for k in counts if any(k in hv[n] for n in names)], "optimizers": {}}
    for n in names:
        out["optimizers"][n] = {str(k): {"median_hv": float(np.median(v)), "median_crash_share": crash[n][k],
                                         "p_greater": {m: float(mannwhitneyu(v, hv[m][k], alternative="greater").pvalue)
                                                       for m in names if m != n and k in hv[m]}}
                                for k, v in hv[n].items()}
    return out


def _list(v: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(float(x)) else float(x) for x in v]

