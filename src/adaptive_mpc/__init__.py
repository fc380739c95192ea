"""adaptive-mpc: tune and schedule the cost weights of a path-following MPC for automated vehicles.

The stable names are importable from here; each loads its module on first use (the optimizers'
torch, highway-env's worlds only when they are needed).
"""

import importlib

__version__ = "0.1.0"

_HOMES = {
    "adaptive_mpc.errors": ("AdaptiveMPCError",),
    "adaptive_mpc.control.mpfc": ("MPFC",),
    "adaptive_mpc.control.weights": ("Weights", "theta_to_weights"),
    "adaptive_mpc.scenario": ("load_scenario",),
    "adaptive_mpc.sim.simulation": ("make_simulation",),
    "adaptive_mpc.schedule.table": ("ParetoTable", "load_table", "shipped_table", "shipped_tables_dir"),
    "adaptive_mpc.schedule.policy": ("SituationPolicy", "load_policy"),
    "adaptive_mpc.schedule.decision": ("Decision",),
    "adaptive_mpc.schedule.scheduler": ("Scheduler",),
    "adaptive_mpc.schedule.mission": ("leg_score",),
    "adaptive_mpc.sim.world": ("StepContext",),
    "adaptive_mpc.sim.worlds.urban": ("UrbanWorld",),
    "adaptive_mpc.tuning.calibrate": ("CalibrationSettings", "calibrate"),
}
_MODULE_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_MODULE_OF[name]), name)
