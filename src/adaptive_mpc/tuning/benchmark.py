"""The paper's comparison as a benchmark: many calibrations (optimizer x seed) under one directory,
then hypervolume over simulation steps, medians, quartiles and one-sided tests.

Every (optimizer, seed) run is one ``Calibration`` with its own table and archive under
``OUT/runs/``: rerunning the benchmark resumes each run from its archive, so a finished run costs
nothing and a stopped one continues. The analysis reads only the archives:

- **HV over steps**, per evaluation in the archive's order (iteration, then batch index; a NSGA-II
  generation is ~8e5 steps, so per-iteration points would hide its progress), on the scenario's
  fixed normalization. Steps count the optimizer's overhead as in the paper: each iteration's ask
  overhead before its evaluations, its tell overhead after them; also without the overhead (the
  paper's footnote). Each run's curve is read on one log-spaced grid of steps common to all runs
  (HV 0 before a run's first feasible point).
- **Tests**: at every grid point, the one-sided Mann–Whitney U (Wilcoxon rank-sum) test of the
  optimizer with the highest median against each other one; it is *significantly best* there when
  every test gives p < ``ALPHA``. The ranges of steps where an optimizer is significantly best are
  the report's table.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import platform
import signal
import threading
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.tuning.archive import META_DEFAULTS, Archive
from adaptive_mpc.tuning.batch import BATCH_RULES
from adaptive_mpc.tuning.cost import cumulative_steps
from adaptive_mpc.tuning.indicators import hypervolume, normalize_objectives, pareto_mask
from adaptive_mpc.tuning.optimizers import OPTIMIZERS, STARTABLE
from adaptive_mpc.tuning.run_files import RunFiles

ALPHA = 0.05
GRID_POINTS = 60
PRESETS = {
    # the paper's Fig. 2: the five BO variants to 1e7 steps
    "paper-bo": ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP"),
    # the paper's Fig. 4: the best BO variant against the metaheuristics and the baselines to 3.25e7 steps;
    # MOPSO with the settings of the MATLAB implementation the paper ran (MOPSO-MC), not Coello's
    "paper-all": ("TSEMO-A-VDP", "NSGA-II", "MOPSO-MC", "Rand", "Grid"),
    # what a user would pick instead of the default
    "peers": ("TSEMO-A-VDP", "Optuna-TPE", "Optuna-NSGAII", "Rand"),
}
PRESET_BUDGET_STEPS = {"paper-bo": 10_000_000, "paper-all": 32_500_000}


def resolve_optimizers(spec: str) -> tuple[tuple[str, ...], str | None]:
    """'paper-bo', 'paper-all', 'peers' or comma-separated names (a preset may be one of them) ->
    (optimizer names in order, the preset named alone or None)."""
    names: list[str] = []
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    if not parts:
        raise ConfigError("--optimizers needs at least one optimizer or preset")
    for part in parts:
        if part in PRESETS:
            names += [n for n in PRESETS[part] if n not in names]
        elif part in OPTIMIZERS:
            if part not in names:
                names.append(part)
        else:
            raise ConfigError(f"--optimizers: {part!r} is neither an optimizer ({', '.join(OPTIMIZERS)}) nor a "
                              f"preset ({', '.join(PRESETS)})")
    return tuple(names), (parts[0] if len(parts) == 1 and parts[0] in PRESETS else None)


@dataclass(frozen=True)
class BenchmarkConfig:
    scenario: str
    optimizers: tuple[str, ...]
    seeds: tuple[int, ...]
    out: Path
    budget_evals: int | None = None
    budget_steps: int | None = None
    workers: int = 1  # runs in parallel, each evaluating serially
    #: "process" (a process pool on this machine) or "ray": every run a Ray task on a cluster at
    #: ``address`` (a local Ray instance without one); OUT must then be on storage every node sees
    backend: str = "process"
    address: str | None = None
    batch_size: int | None = None
    declared_overhead_s: float | None = None  # tests: batch sizes that do not depend on the machine
    time_model: str | float = "measured"  # CalibrationConfig.time_model of every run
    batch_rule: str = "robust"  # CalibrationConfig.batch_rule of every run
    start_from_default: bool = False  # CalibrationConfig.start_from_default of every run that can take it

    def __post_init__(self):
        if (self.budget_evals is None) == (self.budget_steps is None):
            raise ConfigError("give exactly one budget: --budget-evals or --budget-steps")
        if not self.optimizers:
            raise ConfigError("no optimizer to compare")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct and at least one, got {self.seeds}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in ("process", "ray"):
            raise ConfigError(f"a benchmark runs on the process or the ray backend, not {self.backend!r}")
        if self.batch_rule not in BATCH_RULES:
            raise ConfigError(f"--batch-rule must be one of {', '.join(BATCH_RULES)}, got {self.batch_rule!r}")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("an address is a Ray cluster's: it needs the ray backend")


_progress_queue = None  # a pool worker's queue to the parent's progress display
_current = None  # the calibration a pool worker runs now
_interrupted = threading.Event()  # a pool worker got SIGINT: it stops its run and starts no other


def _init_worker(queue) -> None:
    global _progress_queue
    _progress_queue = queue
    signal.signal(signal.SIGINT, _stop_worker)


def _stop_worker(signum, frame) -> None:
    _interrupted.set()
    if _current is not None:
        _current.request_stop()  # after the evaluation in flight, as calibrate's first Ctrl-C


def _calibrate(args, on_progress: Callable[[dict], None] | None = None) -> dict:
    """One (optimizer, seed) run, resumed from its archive when there is one (a worker's task).
    Progress (evaluations, steps used, HV of the run so far) goes to ``on_progress`` or, in a pool
    worker, to the parent's queue."""
    from adaptive_mpc.tuning.calibrate import Calibration, CalibrationConfig

    global _current
    cfg, optimizer, seed = args
    if _interrupted.is_set():
        return {"optimizer": optimizer, "seed": seed, "skipped": True}
    report = on_progress or (_progress_queue.put if _progress_queue is not None else None)

    def progress(p: dict) -> None:
        if report is not None and "notes" not in p:
            report({"optimizer": optimizer, "seed": seed, "evaluations": p["evaluations"],
                    "steps_used": p["steps_used"], "hypervolume": p["hypervolume"]})

    files = RunFiles.in_benchmark(cfg.out, optimizer, seed)
    c = CalibrationConfig(scenario=cfg.scenario, optimizer=optimizer, seed=seed, budget_evals=cfg.budget_evals,
                          budget_steps=cfg.budget_steps, out=files.table, archive=files.archive,
                          resume=files.archive.exists(),
                          backend="serial", batch_size=cfg.batch_size, declared_overhead_s=cfg.declared_overhead_s,
                          time_model=cfg.time_model, batch_rule=cfg.batch_rule,
                          start_from_default=cfg.start_from_default and optimizer in STARTABLE)
    _current = Calibration(c, progress)
    try:
        summary = _current.run()
    finally:
        _current = None
    plain = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(summary).items()}
    return {"optimizer": optimizer, "seed": seed, "resumed": c.resume, **plain}


def run_benchmark(cfg: BenchmarkConfig, on_run: Callable[[dict], None] | None = None,
                  on_progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Every (optimizer, seed) run of ``cfg``, ``workers`` at a time; returns their summaries.
    ``on_run`` sees each finished run's summary, ``on_progress`` each run's progress (optimizer,
    seed, evaluations, steps_used, hypervolume; not on Ray). A KeyboardInterrupt stops every run
    after its evaluations in flight (what is finished stays archived) and starts no further run."""
    tasks = [(cfg, opt, seed) for opt in cfg.optimizers for seed in cfg.seeds]
    results = []
    if cfg.backend == "ray":
        return _run_on_ray(cfg, tasks, on_run)
    if cfg.workers == 1:
        for t in tasks:
            results.append(_calibrate(t, on_progress))
            if results[-1]["stopped"]:  # Ctrl-C: the run kept what it finished; start no other
                raise KeyboardInterrupt
            if on_run:
                on_run(results[-1])
        return results
    # spawned, not forked: a fork of a process with Ray's or torch's threads can die abruptly
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    listener = threading.Thread(target=_forward, args=(queue, on_progress), daemon=True)
    listener.start()
    pool = ProcessPoolExecutor(max_workers=min(cfg.workers, len(tasks)), mp_context=ctx, initializer=_init_worker,
                               initargs=(queue,))
    try:
        for r in pool.map(_calibrate, tasks):
            if r.get("skipped") or r["stopped"]:  # a worker's Ctrl-C can come before the parent's
                raise KeyboardInterrupt
            results.append(r)
            if on_run:
                on_run(r)
    except KeyboardInterrupt:
        pool.shutdown(wait=True, cancel_futures=True)  # the runs in flight got the signal too and stop
        raise
    finally:
        pool.shutdown(wait=True)
        queue.put(None)
        listener.join()
    return results


def _forward(queue, on_progress) -> None:
    """The parent's end of the workers' progress queue, until the None that closes it."""
    while (item := queue.get()) is not None:
        if on_progress is not None:
            on_progress(item)


def _run_on_ray(cfg: BenchmarkConfig, tasks: list, on_run) -> list[dict]:
    """Every run as one Ray task (one CPU each), reported as they finish."""
    from adaptive_mpc.tuning.executors import start_ray

    ray = start_ray(cfg.address, cfg.workers)
    remote = ray.remote(num_cpus=1)(_calibrate)
    pending = {remote.remote(t): t for t in tasks}
    results = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            pending.pop(ref)
            results.append(ray.get(ref))
            if on_run:
                on_run(results[-1])
    order = {(opt, seed): i for i, (_, opt, seed) in enumerate(tasks)}
    return sorted(results, key=lambda r: order[r["optimizer"], r["seed"]])


# -- analysis ------------------------------------------------------------------------------------------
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
    time_model: str | float = "measured"  # the run's CalibrationConfig.time_model
    overhead_s: float = 0.0  # the optimizer's measured overhead (ask + tell) of the closed iterations
    batch_sizes: tuple[int, ...] = ()  # per iteration
    batch_rule: str = "paper"  # the run's CalibrationConfig.batch_rule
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
        sig.append(top if top is not None and p and all(v < alpha for v in p.values()) else None)
    comp = Comparison([float(g) for g in grid], names, {n: _list(v) for n, v in med.items()},
                      {n: _list(v) for n, v in q25.items()}, {n: _list(v) for n, v in q75.items()}, best, pv, sig)
    comp.ranges = significant_ranges(grid, sig)
    return comp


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
    if getattr(scenario, "kind", None) != "synthetic" or scenario.problem != "dtlz2":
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


OPTIMIZER_NOTES = {  # what the paper's figures depend on and a reader should know ran
    "MOPSO": "MOPSO: Coello et al. 2004's settings (adaptive grid, N_pop 100, N_rep 250), not those of the "
             "MATLAB code the paper ran (MOPSO-MC).",
    "MOPSO-MC": "MOPSO-MC: the settings of the MATLAB implementation the paper ran (Martinez-Cagigal): c1 = c2 = 2 "
                "with random factors per dimension, one leader per generation, velocity clamped to 5 % of the "
                "range, 20 grid divisions.",
    "Grid": "Grid: the full factorial of 6 levels per exponent (7776 points) in a seeded random order; its "
            "HV-over-steps curve depends on that order (a lexicographic sweep would cover one corner first).",
}
PAPER_STEPS_PER_EVAL = 8.4e3  # the paper counts its budgets in laps of ~8.4e3 steps
CHECKPOINTS = (1e6, 3e6, 1e7, 3.25e7)
PAPER = ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP", "NSGA-II", "MOPSO", "MOPSO-MC", "Rand",
         "Grid")


def _greater(curves: Sequence[RunCurve], a: str, b: str, steps: float) -> float | None:
    """One-sided Mann–Whitney U p-value of "a's HV exceeds b's" at ``steps`` (None without data)."""
    from scipy.stats import mannwhitneyu

    grid = np.array([steps])
    va = np.array([hv_at(c, grid)[0] for c in curves if c.optimizer == a])
    vb = np.array([hv_at(c, grid)[0] for c in curves if c.optimizer == b])
    va, vb = va[np.isfinite(va)], vb[np.isfinite(vb)]
    if not len(va) or not len(vb):
        return None
    return float(mannwhitneyu(va, vb, alternative="greater").pvalue)


def _common_end(curves: Sequence[RunCurve], names: Sequence[str]) -> float:
    """The largest step count every run of ``names`` reached."""
    ends = [c.steps[-1] for c in curves if c.optimizer in names and c.evaluations]
    return float(min(ends)) if ends else 0.0


def claims(curves: Sequence[RunCurve], alpha: float = ALPHA) -> list[dict]:
    """The paper's claims, each held / not held / not tested here, with the p-values behind it
    (one-sided Mann–Whitney U at the step count named; the paper's budgets in evaluations are
    converted with its 8.4e3 steps per lap)."""
    have = {c.optimizer for c in curves}
    out = []

    def verdict(pairs: list[tuple[str, str]], steps: float) -> tuple[str, dict]:
        ps = {f"{a} > {b}": _greater(curves, a, b, steps) for a, b in pairs}
        if not pairs or any(v is None for v in ps.values()):
            return "not tested", ps
        return ("held" if all(v < alpha for v in ps.values()) else "not held"), ps

    def best_at(names: list[str], steps: float, who: str, label: str, text: str) -> None:
        others = [n for n in names if n != who]
        if who not in have or not others:
            out.append({"claim": label, "text": text, "status": "not tested", "at_steps": steps, "p_values": {}})
            return
        reach = _common_end(curves, names)
        if reach < steps * (1 - 1e-9):  # the runs end before the budget the claim is about
            out.append({"claim": label, "text": text + f" (the runs end at {reach:.3g} steps)", "status": "not tested",
                        "at_steps": steps, "p_values": {}})
            return
        status, ps = verdict([(who, o) for o in others], steps)
        out.append({"claim": label, "text": text, "status": status, "at_steps": steps, "p_values": ps})

    paper = [n for n in PAPER if n in have]
    best_at(paper, 294 * PAPER_STEPS_PER_EVAL, "TSEMO-A-VDP", "1", "TSEMO-A-VDP is best at small budgets (~294 laps)")
    for label, text, pairs in (("2", "VDP beats the constant crash value C",
                                [("TSEMO-1-VDP", "TSEMO-1-C"), ("TSEMO-A-VDP", "TSEMO-A-C")]),
                               ("3", "adaptive batching beats one point per iteration",
                                [("TSEMO-A-VDP", "TSEMO-1-VDP"), ("TSEMO-A-C", "TSEMO-1-C")]),
                               ("4", "EIM is worse than TSEMO", [("TSEMO-1-VDP", "EIM-1-VDP")])):
        pairs = [(a, b) for a, b in pairs if a in have and b in have]
        steps = _common_end(curves, [n for pair in pairs for n in pair])
        status, ps = verdict(pairs, steps)
        out.append({"claim": label, "text": text, "status": status, "at_steps": steps, "p_values": ps})
    best_at(paper, 950 * PAPER_STEPS_PER_EVAL, "NSGA-II", "5", "NSGA-II is best at medium budgets (~950 laps)")
    end = _common_end(curves, paper)
    if end >= 1430 * PAPER_STEPS_PER_EVAL:
        best_at(paper, end, "Rand", "6", "random search is best beyond ~1430 laps")
    else:
        out.append({"claim": "6", "text": "random search is best beyond ~1430 laps", "status": "not tested",
                    "at_steps": end, "p_values": {}})
    pairs = [(n, "Grid") for n in sorted(have - {"Grid"})] if "Grid" in have else []
    status, ps = verdict(pairs, _common_end(curves, list(have)))
    out.append({"claim": "7", "text": "everything beats Grid", "status": status,
                "at_steps": _common_end(curves, list(have)), "p_values": ps})
    peers = sorted(have - set(PAPER))
    if peers and paper:
        end = _common_end(curves, list(have))
        top = max(paper, key=lambda n: np.nanmedian([hv_at(c, np.array([end]))[0] for c in curves if c.optimizer == n]))
        for peer in peers:
            ps = {f"{peer} > {top}": _greater(curves, peer, top, end), f"{top} > {peer}": _greater(curves, top, peer, end)}
            status = ("peer better" if ps[f"{peer} > {top}"] < alpha else
                      "peer worse" if ps[f"{top} > {peer}"] < alpha else "no significant difference")
            out.append({"claim": "8", "text": f"{peer} against the best of the paper's optimizers ({top})",
                        "status": status, "at_steps": end, "p_values": ps})
    else:
        out.append({"claim": "8", "text": "the peers against the best of the paper's optimizers", "status": "not tested",
                    "at_steps": 0.0, "p_values": {}})
    return out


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


def analyse(cfg: BenchmarkConfig, grid_points: int = GRID_POINTS) -> dict:
    """The report of a finished (or partly finished) benchmark, from its archives alone."""
    scenario, _ = load_scenario(cfg.scenario)
    ideal, reference = np.array(scenario.calibration.ideal), np.array(scenario.calibration.reference)
    curves = []
    for opt in cfg.optimizers:
        for seed in cfg.seeds:
            path = RunFiles.in_benchmark(cfg.out, opt, seed).archive
            if path.exists():
                curves.append(read_curve(path, ideal, reference))
    if not curves:
        raise ConfigError(f"no run archive under {Path(cfg.out) / 'runs'}: run the benchmark first")
    models = list(dict.fromkeys(c.time_model for c in curves))
    rules = list(dict.fromkeys(c.batch_rule for c in curves))
    report = {"scenario": scenario.id, "optimizers": list(cfg.optimizers), "seeds": list(cfg.seeds),
              "budget": {"evals": cfg.budget_evals, "steps": cfg.budget_steps}, "alpha": ALPHA,
              "test": "one-sided Mann-Whitney U (Wilcoxon rank-sum) of the highest median against each other",
              "time_model": models[0] if len(models) == 1 else models,
              "batch_rule": rules[0] if len(rules) == 1 else rules, "normalization": {"ideal": ideal.tolist(), "reference": reference.tolist()}}
    for key, with_overhead in (("with_overhead", True), ("without_overhead", False)):
        grid = step_grid(curves, grid_points, with_overhead)
        report[key] = asdict(compare(curves, grid, with_overhead))
    report["true_hypervolume"] = true_hypervolume(scenario)
    report["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}
    report["medians_at_steps"] = medians_at(curves)
    report["at_evaluations"] = at_evaluations(curves)
    report["claims"] = claims(curves)
    report["runs"] = [{"optimizer": c.optimizer, "seed": c.seed, "evaluations": c.evaluations, "crashes": c.crashes,
                       "steps": float(c.steps[-1]) if c.evaluations else 0.0,
                       "overhead_share": float(c.overhead_steps[-1] / c.steps[-1]) if c.evaluations else 0.0,
                       "hypervolume": float(c.hypervolume[-1]) if c.evaluations else 0.0,
                       "sim_wall_time_s": c.wall_time_s, "overhead_wall_time_s": c.overhead_s,
                       "cpu_time_s": c.wall_time_s + c.overhead_s, "iterations": len(c.batch_sizes),
                       "median_batch": float(np.median(c.batch_sizes)) if c.batch_sizes else 0.0,
                       "max_batch": max(c.batch_sizes, default=0)} for c in curves]
    report["notes"] = [OPTIMIZER_NOTES[n] for n in cfg.optimizers if n in OPTIMIZER_NOTES]
    report["_curves"] = curves  # for the figures; not written
    return report
