"""The paper's comparison as a benchmark: many calibrations (optimizer x seed) under one directory,
then hypervolume over simulation steps, medians, quartiles and one-sided tests.

``run`` runs every (optimizer, seed) calibration to its own archive; ``analysis`` reads the archives
back as HV-over-steps curves and compares them; ``paper`` judges the paper's claims on them;
``report`` puts it all into one report dict, which ``adaptive_mpc.viz.benchmark_report`` renders.
The names below load their module on first use, so that reading the presets (the command line's
defaults) does not import the analysis.
"""

import importlib

_HOMES = {
    "analysis": ("ALPHA", "Comparison", "RunCurve", "at_evaluations", "compare", "hv_at", "medians_at", "read_curve",
                 "significant_ranges", "step_grid", "true_hypervolume"),
    "paper": ("claims",),
    "report": ("analyse",),
    "run": ("PRESET_BUDGET_STEPS", "PRESETS", "BenchmarkSettings", "describe_plan", "plan", "resolve_optimizers",
            "run_benchmark"),
}
_MODULE_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
