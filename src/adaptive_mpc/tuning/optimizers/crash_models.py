"""What a MOBO's GPs learn from crashed runs (paper section IV-A-3; the math in ``tuning.crash``).

- ``C``: a crashed run takes a constant, the scenario's reference point (``constant_crash_value``);
- ``VDP``: the paper's virtual data points (``virtual_data_points``);
- ``VDPF``, beyond the paper: VDP for the objectives plus a **feasibility model**, a GP on what each
  run tells about crashing (``FeasibilityModel.targets``, a signed distance to the crash
  boundary: for a finished run how far it stayed from crashing, its margin; for a crashed run how
  far it got, its steps over a full run's, minus 1). VDP makes a crashed point look bad in
  objective space; the feasibility model says where crashes are and where the crash boundary
  runs, and the acquisition keeps its candidates away from there.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from adaptive_mpc.tuning.crash import constant_crash_value, virtual_data_points
from adaptive_mpc.tuning.optimizers.warps import FinishedRunsGP, Warp
from adaptive_mpc.tuning.surrogate import NUMERICAL_ERRORS, GPSurrogate, SurrogateError

MAX_CRASH_PROGRESS = 0.95  # a crashed run's feasibility target stays <= -0.05, however late it crashed
MIN_MARGIN = 0.05  # and a finished run's >= 0.05, however close it came


class CrashModel(Protocol):
    def targets(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, warp: Warp,
                finished: FinishedRunsGP | None, notes: list[str]) -> np.ndarray:
        """The objectives' training targets (n, m) in ``warp``'s units: w(y) where feasible, a
        stand-in where crashed. ``finished``: a GP of the finished runs that the warp fitted, to
        predict from; a fallback taken goes into ``notes``."""
        ...


class ConstantCrashValue:
    """w(1, ..., 1) for a crashed run: the reference point, the worst performance that still counts."""

    def targets(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, warp: Warp,
                finished: FinishedRunsGP | None, notes: list[str]) -> np.ndarray:
        return warp.forward(constant_crash_value(y, feasible))


class VirtualDataPoints:
    """mu + gamma sigma of a GP of the finished runs' w(y) for a crashed run, gamma raised until no
    virtual point dominates the front; the constant value where no such GP can be built."""

    def __init__(self):
        self.finished_model = GPSurrogate()  # keeps its hyperparameters from ask to ask

    def targets(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, warp: Warp,
                finished: FinishedRunsGP | None, notes: list[str]) -> np.ndarray:
        surrogate, outputs = finished if finished is not None else (self.finished_model, None)
        try:
            targets, _ = virtual_data_points(x, warp.forward(y), feasible, surrogate, outputs)
        except (SurrogateError, *NUMERICAL_ERRORS) as exc:
            notes.append(f"virtual data points failed ({exc}); crashed runs take the constant value")
            return warp.forward(constant_crash_value(y, feasible))
        finally:
            notes.extend(surrogate.notes)
        return targets


class FeasibilityModel:
    """The targets of a GP of feasibility, g(x) >= 0 where a run finishes."""

    def __init__(self, graded: bool = True):
        #: whether the targets read how far a crashed run got and how far a finished run stayed from
        #: crashing (False: only whether it crashed, -1 or +1)
        self.graded = graded

    def targets(self, feasible: np.ndarray, steps: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """A signed distance to the crash boundary in [-1, 1] per run (n,): for a finished run its
        margin (``EvaluationResult.margin``) in [0.05, 1]; for a crashed run its progress minus 1 in
        [-1, -0.05], the progress being its steps over a full run's (the median steps of the
        finished runs). Where that is not known (NaN margin or steps, no finished run yet, or
        ``graded`` off) a finished run is +1 and a crashed run -1."""
        g = np.where(feasible, 1.0, -1.0)
        if not self.graded:
            return g
        margin = np.clip(margin, MIN_MARGIN, 1.0)
        g = np.where(feasible & np.isfinite(margin), margin, g)
        crashed = ~feasible
        finished = steps[feasible]
        finished = finished[np.isfinite(finished)]
        full = float(np.median(finished)) if len(finished) else np.nan
        if np.isfinite(full) and full > 0:
            progress = np.clip(steps[crashed] / full, 0.0, MAX_CRASH_PROGRESS)
            g[crashed] = np.where(np.isfinite(progress), progress - 1.0, -1.0)
        return g


#: the crash models by a MOBO variant's name for them: how the objectives' GPs see a crashed run,
#: and the feasibility model beside them (None: none)
CRASH_MODELS: dict[str, tuple[type[CrashModel], type[FeasibilityModel] | None]] = {
    "C": (ConstantCrashValue, None),
    "VDP": (VirtualDataPoints, None),
    "VDPF": (VirtualDataPoints, FeasibilityModel),
}
