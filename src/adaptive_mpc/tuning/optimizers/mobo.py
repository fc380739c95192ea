"""Multi-objective Bayesian optimization with crash constraints (paper Algorithm 1).

Each ask: the objectives' warp chosen again where due (``warps``), targets for crashed points
(``crash_models``: a constant, virtual data points, and a feasibility model beside them), one GP
per output fitted on all points, then an acquisition picks the batch (``acquisitions``: TSEMO,
EIM, qLogNEHVI). A MOBO holds one of each and calls them in that order; the variants' names map to
their components in ``optimizers.MOBO_SPECS``. The number of objectives m is that of the told
objectives.

The ask never dies of a numerical failure: a VDP model that cannot be built gives crashed points
the constant value for that ask, and an objective model or acquisition that fails (after the
surrogate's own fallbacks) gives space-filling random points (``maximin_points``) for that ask.
``ask_notes`` says what was done, and the calibration archives it with the iteration.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Literal

import numpy as np
from gpytorch.utils.warnings import NumericalWarning

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.indicators import pareto_mask
from adaptive_mpc.tuning.optimizers import MOBOSpec
from adaptive_mpc.tuning.optimizers.acquisitions import ACQUISITIONS, Acquisition, Fitted
from adaptive_mpc.tuning.optimizers.crash_models import CRASH_MODELS
from adaptive_mpc.tuning.optimizers.sampling import maximin_points
from adaptive_mpc.tuning.optimizers.warps import WARPS, NoWarp
from adaptive_mpc.tuning.surrogate import NUMERICAL_ERRORS, GPSurrogate, SurrogateError, single_threaded

N_INIT = 5
#: the Optimizer protocol's batching by a variant's name for it: "1" one point per iteration, "A"
#: the loop's adaptive batch size
BATCHING: dict[str, Literal["fixed", "adaptive"]] = {"1": "fixed", "A": "adaptive"}


class MOBO:
    """The MOBO variant of these components, each by its name in ``acquisitions.ACQUISITIONS``,
    ``crash_models.CRASH_MODELS``, ``BATCHING`` and ``warps.WARPS``; ``start`` (unit-box points)
    opens the initial design of ``n_init`` points, random points the rest."""

    replay = "data"

    def __init__(self, dim: int, seed: int, acquisition: str = "TSEMO", crash: str = "VDP", batch: str = "A",
                 n_init: int = N_INIT, start: np.ndarray | None = None, warp: str = "none"):
        self.name = MOBOSpec(acquisition, batch, crash, warp).name
        self.acquisition = ACQUISITIONS[acquisition]()
        crash_model, feasibility = CRASH_MODELS[crash]
        self.crash_model = crash_model()
        self.feasibility = None if feasibility is None else feasibility()
        self.warp = WARPS[warp]()
        self.batching = BATCHING[batch]
        self._check_composition(crash)
        self.dim, self.n_init = dim, n_init
        self._rng = np.random.default_rng(seed)
        self._x = np.empty((0, dim))
        self._y = np.empty((0, 0))  # (n, m), m from the first tell
        self._ok = np.empty(0, dtype=bool)
        self._steps = np.empty(0)
        self._margin = np.empty(0)
        self._constrained = False  # whether the last model carries the feasibility output
        self._model = GPSurrogate()
        self.ask_notes: list[str] = []
        # points of the unit box that open the initial design (e.g. a known working weighting)
        self._start = np.empty((0, dim)) if start is None else np.atleast_2d(np.asarray(start, dtype=float))

    def _check_composition(self, crash: str) -> None:
        acquisition = self.acquisition
        if acquisition.one_point and self.batching != "fixed":
            raise ConfigError(f"{acquisition.name} proposes one point per iteration (batch size 1)")
        if self.feasibility is not None and not acquisition.reads_feasibility:
            raise ConfigError(f"the feasibility model ({crash}) is offered for "
                              f"{_acquisitions_where(lambda a: a.reads_feasibility)}")
        if not isinstance(self.warp, NoWarp) and not acquisition.reads_warp:
            raise ConfigError(f"the warped objectives (-warp) are offered for "
                              f"{_acquisitions_where(lambda a: a.reads_warp)}")

    @property
    def n_observed(self) -> int:
        return len(self._x)

    def ask(self, n: int) -> np.ndarray:
        self.ask_notes = []
        if self.n_observed < self.n_init:
            design = np.vstack([self._start, self._rng.random((self.n_init - len(self._start), self.dim))])
            return design[self.n_observed :]
        n = 1 if self.batching == "fixed" else n
        with single_threaded(), warnings.catch_warnings():
            # negative posterior variances rounded up to 1e-10, added jitter: gpytorch copes, and says so
            warnings.simplefilter("ignore", NumericalWarning)
            try:
                x = self._acquire(n)
                if not np.all(np.isfinite(x)):
                    raise SurrogateError("the acquisition returned points that are not finite")
            except (SurrogateError, *NUMERICAL_ERRORS) as exc:
                self.ask_notes.append(f"{self.acquisition.name} failed ({exc}); "
                                      f"{n} space-filling random point(s) instead")
                return maximin_points(self._x, n, self.dim, self._rng)
        return np.clip(x, 0.0, 1.0)

    def _acquire(self, n: int) -> np.ndarray:
        return self.acquisition.propose(n, self.fit(), self._rng, self.ask_notes)

    def fit(self) -> Fitted:
        """The models an ask proposes from, fitted on the told points (the warp chosen again where
        due, crashed points' targets from the crash model, the feasibility output where a run
        crashed); what was done goes into ``ask_notes``. Raises what the surrogate raises."""
        finished = self.warp.choose(self._x, self._y, self._ok, self.ask_notes)
        targets = self.crash_model.targets(self._x, self._y, self._ok, self.warp, finished, self.ask_notes)
        front = self._current_front(self.warp.inverse(targets))
        self._constrained = self.feasibility is not None and not self._ok.all()
        if self._constrained:
            targets = np.column_stack([targets, self.feasibility.targets(self._ok, self._steps, self._margin)])
        self._model.fit(self._x, targets)
        self.ask_notes += self._model.notes
        return Fitted(self._model, self._y.shape[1], self._constrained, self.warp, front, self._x)

    def tell(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, steps: np.ndarray | None = None,
             margin: np.ndarray | None = None) -> None:
        y = np.asarray(y, dtype=float)
        self._x = np.vstack([self._x, x])
        self._y = np.vstack([self._y, y]) if len(self._y) else y.copy()
        self._ok = np.concatenate([self._ok, np.asarray(feasible, dtype=bool)])
        unknown = np.full(len(x), np.nan)
        self._steps = np.concatenate([self._steps, unknown if steps is None else np.asarray(steps, dtype=float)])
        self._margin = np.concatenate([self._margin, unknown if margin is None else np.asarray(margin, dtype=float)])

    def _current_front(self, targets: np.ndarray) -> np.ndarray:
        """The feasible runs' front; while there are none, that of the objectives' targets."""
        base = self._y[self._ok] if self._ok.any() else targets
        return base[pareto_mask(base)]


def _acquisitions_where(offered: Callable[[type[Acquisition]], bool]) -> str:
    return " and ".join(name for name, acquisition in ACQUISITIONS.items() if offered(acquisition))
