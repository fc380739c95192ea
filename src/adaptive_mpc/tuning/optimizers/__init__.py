"""Optimizers by the names of the paper's results section (plus those beyond it: qLogNEHVI, the VDPF and -warp variants)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.optimizers.base import N_OBJECTIVES, Optimizer


class MOBOSpec(NamedTuple):
    """A MOBO variant by its components, each by its name in its registry (``acquisitions.ACQUISITIONS``,
    ``mobo.BATCHING``, ``crash_models.CRASH_MODELS``, ``warps.WARPS``)."""

    acquisition: str  # "TSEMO", "EIM" or "qLogNEHVI"
    batch: str  # "1": one point per iteration; "A": the adaptive batch size
    crash: str  # "C": a constant, "VDP": virtual data points, "VDPF": VDP and a feasibility model
    warp: str = "none"  # "auto": each objective's GP models it or its log, by marginal likelihood

    @property
    def name(self) -> str:
        return "-".join((self.acquisition, self.batch, self.crash, *(("warp",) if self.warp == "auto" else ())))


MOBO_SPECS = {spec.name: spec for spec in (
    MOBOSpec("TSEMO", "1", "C"), MOBOSpec("TSEMO", "A", "C"), MOBOSpec("TSEMO", "1", "VDP"),
    MOBOSpec("TSEMO", "A", "VDP"), MOBOSpec("EIM", "1", "VDP"), MOBOSpec("qLogNEHVI", "A", "VDP"),
    # beyond the paper: VDP plus a feasibility model of where crashes are
    MOBOSpec("TSEMO", "1", "VDPF"), MOBOSpec("TSEMO", "A", "VDPF"), MOBOSpec("qLogNEHVI", "A", "VDPF"),
    # and TSEMO-VDPF whose GPs model each objective or its logarithm, by marginal likelihood
    MOBOSpec("TSEMO", "A", "VDPF", "auto"),
)}
MOBO_VARIANTS = tuple(MOBO_SPECS)
DEFAULT = "TSEMO-A-VDPF-warp"  # calibrate's: the measured best on the urban loop at 100 and 300 evaluations
#: what a user would pick instead (the `peers` extra), each told crashes as its documentation says
PEERS = ("Optuna-TPE", "Optuna-TPE-pruned", "Optuna-cTPE", "Optuna-NSGAII", "Ax", "Ax-constrained")
OPTIMIZERS = ("Rand", "Grid", "NSGA-II", "MOPSO", "MOPSO-MC", *MOBO_VARIANTS, *PEERS)
STARTABLE = (*MOBO_VARIANTS, *PEERS)  # those whose first points can be given (e.g. the default theta)


def make_optimizer(name: str, dim: int, seed: int, levels: int = 6, start=None,
                   n_objectives: int = N_OBJECTIVES) -> Optimizer:
    """The optimizer ``name`` over the unit box [0, 1]^dim for ``n_objectives`` objectives;
    ``start`` (unit-box points) opens a MOBO variant's initial design."""
    if start is not None and name not in STARTABLE:
        raise ConfigError(f"a start point opens the initial design of the MOBO variants and the peers "
                          f"({', '.join(STARTABLE)}), not {name}'s")
    if name == "Rand":
        from adaptive_mpc.tuning.optimizers.sampling import RandomSearch

        return RandomSearch(dim, seed)
    if name == "Grid":
        from adaptive_mpc.tuning.optimizers.sampling import GridSearch

        return GridSearch(dim, seed, levels)
    if name == "NSGA-II":
        from adaptive_mpc.tuning.optimizers.nsga2 import NSGAII

        return NSGAII(dim, seed, n_objectives=n_objectives)
    if name in PEERS:
        from adaptive_mpc.tuning.optimizers.peers import AX_PEERS, AxPeer, OptunaPeer

        return (AxPeer if name in AX_PEERS else OptunaPeer)(name, dim, seed, n_objectives, start)
    if name == "MOPSO":
        from adaptive_mpc.tuning.optimizers.mopso import MOPSO

        return MOPSO(dim, seed)
    if name == "MOPSO-MC":
        from adaptive_mpc.tuning.optimizers.mopso import MOPSOMartinezCagigal

        return MOPSOMartinezCagigal(dim, seed)
    if name in MOBO_SPECS:
        from adaptive_mpc.tuning.optimizers.mobo import MOBO

        return MOBO(dim, seed, **MOBO_SPECS[name]._asdict(), start=start)
    raise ConfigError(f"unknown optimizer {name!r}; choose one of {', '.join(OPTIMIZERS)}")


def optimizer_settings(name: str, levels: int, start=None) -> dict:
    """What the archive records of an optimizer beyond its name (resuming needs the same)."""
    settings = {"levels": levels} if name == "Grid" else {}
    if start is not None:
        settings["start"] = [[float(v) for v in row] for row in np.atleast_2d(start)]
    return settings
