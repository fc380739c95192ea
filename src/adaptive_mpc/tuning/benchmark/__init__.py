"""The paper's comparison as a benchmark: many calibrations (optimizer x seed) under one directory,
then hypervolume over simulation steps, medians, quartiles and one-sided tests.

``run`` runs every (optimizer, seed) calibration to its own archive; ``analysis`` reads the archives
back as HV-over-steps curves and compares them; ``paper`` judges the paper's claims on them;
``report`` puts it all into one report dict, which ``adaptive_mpc.viz.benchmark_report`` renders.
"""

from adaptive_mpc.tuning.benchmark.analysis import (ALPHA, Comparison, RunCurve, at_evaluations, compare, hv_at,
                                                     medians_at, read_curve, significant_ranges, step_grid,
                                                     true_hypervolume)
from adaptive_mpc.tuning.benchmark.paper import claims
from adaptive_mpc.tuning.benchmark.report import analyse
from adaptive_mpc.tuning.benchmark.run import (PRESET_BUDGET_STEPS, PRESETS, BenchmarkConfig, resolve_optimizers,
                                                run_benchmark)

__all__ = ["ALPHA", "PRESETS", "PRESET_BUDGET_STEPS", "BenchmarkConfig", "Comparison", "RunCurve", "analyse",
           "at_evaluations", "claims", "compare", "hv_at", "medians_at", "read_curve", "resolve_optimizers",
           "run_benchmark", "significant_ranges", "step_grid", "true_hypervolume"]
