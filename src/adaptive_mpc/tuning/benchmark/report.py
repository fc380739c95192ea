"""The report of a benchmark, from its archives alone: the comparisons with and without the
optimizer's overhead, medians at checkpoints and at evaluation counts, the paper's claims and one
line per run (``viz.benchmark_report`` renders it)."""

from __future__ import annotations

import os
import platform
from dataclasses import asdict
from pathlib import Path

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.tuning.benchmark.analysis import (
    ALPHA,
    GRID_POINTS,
    at_evaluations,
    compare,
    medians_at,
    read_curve,
    step_grid,
    true_hypervolume,
)
from adaptive_mpc.tuning.benchmark.paper import claims
from adaptive_mpc.tuning.benchmark.run import BenchmarkSettings
from adaptive_mpc.tuning.run_files import RunFiles

OPTIMIZER_NOTES = {  # what the paper's figures depend on and a reader should know ran
    "MOPSO": "MOPSO: Coello et al. 2004's settings (adaptive grid, N_pop 100, N_rep 250), not those of the "
             "MATLAB code the paper ran (MOPSO-MC).",
    "MOPSO-MC": "MOPSO-MC: the settings of the MATLAB implementation the paper ran (Martinez-Cagigal): c1 = c2 = 2 "
                "with random factors per dimension, one leader per generation, velocity clamped to 5 % of the "
                "range, 20 grid divisions.",
    "Grid": "Grid: the full factorial of 6 levels per exponent (7776 points) in a seeded random order; its "
            "HV-over-steps curve depends on that order (a lexicographic sweep would cover one corner first).",
}


def analyse(cfg: BenchmarkSettings, grid_points: int = GRID_POINTS) -> dict:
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

