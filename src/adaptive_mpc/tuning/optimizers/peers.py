"""The peers a user would pick instead of the project's optimizers, each told crashes as its own
documentation says, behind the optional extra ``peers`` (``pip install 'adaptive-mpc[peers]'``).

Optuna, through its ask/tell interface (``study.ask()`` / ``study.tell()``):

- ``Optuna-TPE``: ``TPESampler(multivariate=True)`` (Optuna's multi-objective default is the
  independent TPE; the multivariate one is what its authors recommend). A crash is a failed trial
  (``TrialState.FAIL``), Optuna's convention for a trial that raised: "the sampler ignores failed
  trials" (``optuna.samplers.TPESampler``: only ``COMPLETE`` and ``PRUNED`` trials are read), so
  it learns nothing of where crashes are. Kept for comparison.
- ``Optuna-TPE-pruned``: the same sampler, a crash told as a pruned trial (``TrialState.PRUNED``,
  "a trial that was stopped early", ``optuna.trial.TrialState``). TPE reads pruned trials and
  ranks them after every completed one (``_split_trials``: complete, then pruned, then
  infeasible), so crashed points feed its "bad" density.
- ``Optuna-cTPE``: the same sampler with constraints (c-TPE; Optuna's ``constraints_func``, which
  Optuna 5 replaces by ``Trial.set_constraint``, "a trial is considered feasible when all
  constraint values are zero or less"). The constraint is the negated signed distance to the
  crash boundary of the project's feasibility model (``crash_models.FeasibilityModel``): a
  finished run's margin (feasible, <= -0.05), a crashed run's progress short of a full run
  (violated, in [0.05, 1]). A crashed trial is completed with the hypervolume reference as its
  values, which TPE does not read (an infeasible trial is ranked by its violation alone).
- ``Optuna-NSGAII``: ``NSGAIISampler`` with Optuna's defaults, crashes as failed trials.

Ax (ax-platform's ``Client``, its default generation strategy: the centre of the box, Sobol, then
BoTorch's multi-objective acquisition; a resumed run's strategy the same without the centre, which
the run evaluated first), the objectives minimized with the hypervolume reference as
objective thresholds (``configure_optimization(objective="-y0, -y1, -y2",
outcome_constraints=["y0 <= 1", ...])``: outcome constraints on objectives are thresholds):

- ``Ax``: a crash is a failed trial (``Client.mark_trial_failed``, "FAILED trials may be
  re-suggested"), the way Ax's documentation handles a trial whose evaluation failed.
- ``Ax-constrained``: an outcome constraint ``g >= 0`` on the same signed distance as
  ``Optuna-cTPE``'s; a crashed trial is completed with ``g`` alone ("partial data is still used
  for modeling", ``Client.complete_trial``), so Ax's constraint model learns where crashes are
  and its objective models only the finished runs.

All run through the same archive, executors and cost accounting as every other optimizer (the
peer's ask is the loop's overhead). Points are the unit box [0, 1]^d, objectives the scenario's
normalized ones, minimized. A resumed run tells the archived evaluations as finished trials
(``replay = "data"``): these libraries keep no state beyond their trials. ``start`` points (a
known working weighting) are the first trials, as the MOBO variants open their initial design
with them.
"""

from __future__ import annotations

import logging

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.optimizers.crash_models import FeasibilityModel

OPTUNA_PEERS = ("Optuna-TPE", "Optuna-TPE-pruned", "Optuna-cTPE", "Optuna-NSGAII")
AX_PEERS = ("Ax", "Ax-constrained")
FEASIBILITY = "g"  # the metric (Ax) and constraint (Optuna) of the signed distance to the crash boundary


class _CrashDistance:
    """The signed distance to the crash boundary of every run told so far (``FeasibilityModel``,
    graded: the crashed runs' progress is over the median steps of the finished ones)."""

    def __init__(self):
        self.feasible, self.steps, self.margin = np.empty(0, bool), np.empty(0), np.empty(0)

    def add(self, feasible: np.ndarray, steps, margin) -> np.ndarray:
        """Add q runs; their distances (q,), > 0 where they finished."""
        q = len(feasible)
        steps = np.full(q, np.nan) if steps is None else np.asarray(steps, dtype=float)
        margin = np.full(q, np.nan) if margin is None else np.asarray(margin, dtype=float)
        self.feasible = np.concatenate([self.feasible, feasible])
        self.steps, self.margin = np.concatenate([self.steps, steps]), np.concatenate([self.margin, margin])
        return FeasibilityModel().targets(self.feasible, self.steps, self.margin)[-q:]


def _finished(y: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    y = np.atleast_2d(y)
    return np.asarray(feasible, dtype=bool) & np.all(np.isfinite(y), axis=1)


def _as_rows(x) -> np.ndarray:
    return np.atleast_2d(np.asarray(x, dtype=float))


class OptunaPeer:
    batching = "fixed"
    replay = "data"
    ask_notes = ()

    def __init__(self, name: str, dim: int, seed: int, n_objectives: int, start: np.ndarray | None = None):
        try:
            import optuna
        except ImportError:
            raise ConfigError(f"{name} needs Optuna: pip install 'adaptive-mpc[peers]'") from None
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        if name in ("Optuna-TPE", "Optuna-TPE-pruned", "Optuna-cTPE"):
            sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True)
        elif name == "Optuna-NSGAII":
            sampler = optuna.samplers.NSGAIISampler(seed=seed)
        else:
            raise ConfigError(f"unknown peer {name!r}; choose one of {', '.join(OPTUNA_PEERS)}")
        self.name, self.dim, self.n_objectives = name, dim, n_objectives
        self._optuna = optuna
        self.study = optuna.create_study(directions=["minimize"] * n_objectives, sampler=sampler)
        self._names = [f"x{i}" for i in range(dim)]
        self._distributions = {n: optuna.distributions.FloatDistribution(0.0, 1.0) for n in self._names}
        self._pending: list = []
        self._distance = _CrashDistance()
        # enqueued at the first ask of a run that has told nothing yet (a resumed run evaluated them)
        self._start = np.empty((0, dim)) if start is None else _as_rows(start)

    def ask(self, n: int) -> np.ndarray:
        if len(self._start) and not self.study.trials:
            for row in self._start:
                self.study.enqueue_trial(self._params(row))
        self._start = self._start[:0]
        trials = [self.study.ask(self._distributions) for _ in range(n)]
        self._pending.extend(trials)
        return np.array([[t.params[k] for k in self._names] for t in trials]).reshape(len(trials), self.dim)

    def tell(self, x, y, feasible, steps=None, margin=None) -> None:
        x, y = _as_rows(x), _as_rows(y)
        ok = _finished(y, feasible)
        distance = self._distance.add(ok, steps, margin)
        for xi, yi, oki, gi in zip(x, y, ok, distance, strict=True):
            state, values, constraints = self._told(yi, bool(oki), float(gi))
            trial = self._take_pending(xi)
            if trial is not None:
                for key, value in constraints.items():
                    trial.set_constraint(key, value)
                self.study.tell(trial, values, state=state)
            else:  # an evaluation of a resumed run: the study learns it as a finished trial
                self.study.add_trial(self._optuna.trial.create_trial(
                    params=self._params(xi), distributions=self._distributions, values=values, state=state,
                    constraints=constraints or None))

    def _told(self, yi: np.ndarray, ok: bool, g: float):
        """(state, values, constraints) of one run as this peer tells it."""
        state = self._optuna.trial.TrialState
        if ok:
            values = [float(v) for v in yi]
            return state.COMPLETE, values, ({FEASIBILITY: -g} if self.name == "Optuna-cTPE" else {})
        if self.name == "Optuna-TPE-pruned":
            return state.PRUNED, None, {}
        if self.name == "Optuna-cTPE":  # the reference point as values; TPE ranks it by the violation
            return state.COMPLETE, [1.0] * self.n_objectives, {FEASIBILITY: -g}
        return state.FAIL, None, {}

    def _params(self, row) -> dict:
        return dict(zip(self._names, (float(v) for v in row), strict=True))

    def _take_pending(self, xi: np.ndarray):
        for i, trial in enumerate(self._pending):
            if np.allclose([trial.params[k] for k in self._names], xi, rtol=0, atol=1e-12):
                return self._pending.pop(i)
        return None


class AxPeer:
    """Ax's ``Client`` behind the ask/tell contract; where Ax's ask raises (its model fit or the
    acquisition's optimizer failed), random points in its place, said in ``ask_notes``."""

    batching = "fixed"
    replay = "data"

    def __init__(self, name: str, dim: int, seed: int, n_objectives: int, start: np.ndarray | None = None):
        if name not in AX_PEERS:
            raise ConfigError(f"unknown peer {name!r}; choose one of {', '.join(AX_PEERS)}")
        try:
            from ax.api.client import Client
            from ax.api.configs import RangeParameterConfig
            from ax.utils.common.logger import set_ax_logger_levels
        except ImportError:
            raise ConfigError(f"{name} needs Ax: pip install 'adaptive-mpc[peers]'") from None
        set_ax_logger_levels(logging.ERROR)  # Ax logs every trial at INFO and every partial one at WARNING
        self.name, self.dim, self.n_objectives = name, dim, n_objectives
        self.ask_notes: list[str] = []
        self._names = [f"x{i}" for i in range(dim)]
        self._metrics = [f"y{j}" for j in range(n_objectives)]
        self.client = Client(random_seed=seed)
        self.client.configure_experiment(parameters=[
            RangeParameterConfig(name=n, parameter_type="float", bounds=(0.0, 1.0)) for n in self._names])
        thresholds = [f"{m} <= 1.0" for m in self._metrics]  # the hypervolume reference
        constraints = [f"{FEASIBILITY} >= 0.0"] if name == "Ax-constrained" else []
        self.client.configure_optimization(objective=", ".join(f"-{m}" for m in self._metrics),
                                           outcome_constraints=thresholds + constraints)
        self._pending: dict[int, np.ndarray] = {}
        self._rng = np.random.default_rng(seed)
        self._told_any = False
        self._strategy_set = False  # the generation strategy chosen (by a resume), or left to Ax
        self._distance = _CrashDistance()
        self._start = np.empty((0, dim)) if start is None else _as_rows(start)

    def ask(self, n: int) -> np.ndarray:
        rows: list[np.ndarray] = []
        if len(self._start) and not self._told_any:
            for row in self._start[:n]:
                index = self.client.attach_trial(self._params(row))
                self._pending[index] = np.asarray(row, dtype=float)
                rows.append(self._pending[index])
            self._start = self._start[n:]
        else:
            self._start = self._start[:0]
        self.ask_notes = []
        if len(rows) < n:
            try:
                self._strategy_set = True  # Ax's default, where no resume chose it
                asked = self.client.get_next_trials(max_trials=n - len(rows))
            except Exception as exc:  # noqa: BLE001 - the library's model or optimizer failed: go on
                # Ax may have left a trial of the failed ask half made; random points in its place
                self.ask_notes.append(f"Ax's ask failed ({type(exc).__name__}: {exc}); random points instead")
                asked = {self.client.attach_trial(self._params(row)): self._params(row)
                         for row in self._rng.random((n - len(rows), self.dim))}
            for index, params in asked.items():
                self._pending[index] = np.array([float(params[k]) for k in self._names])
                rows.append(self._pending[index])
        return np.array(rows).reshape(len(rows), self.dim)

    def tell(self, x, y, feasible, steps=None, margin=None) -> None:
        x, y = _as_rows(x), _as_rows(y)
        ok = _finished(y, feasible)
        distance = self._distance.add(ok, steps, margin)
        self._told_any = True
        for xi, yi, oki, gi in zip(x, y, ok, distance, strict=True):
            index = self._take_pending(xi)
            if index is None:  # an evaluation of a resumed run
                self._resuming()
                index = self.client.attach_trial(self._params(xi))
            data = {m: float(v) for m, v in zip(self._metrics, yi, strict=True)} if oki else {}
            if self.name == "Ax-constrained":
                data[FEASIBILITY] = float(gi)
            if data:
                self.client.complete_trial(index, raw_data=data)
            else:
                self.client.mark_trial_failed(index, failed_reason="crashed")

    def _resuming(self) -> None:
        """Before the first archived trial of a resumed run: Ax's default strategy but for its
        opening centre of the box, which the run evaluated first (the default would ask for it
        again, find it a duplicate and ask a random point in its place)."""
        if not self._strategy_set:
            self.client.configure_generation_strategy(initialize_with_center=False)
            self._strategy_set = True

    def _params(self, row) -> dict:
        return dict(zip(self._names, (float(v) for v in row), strict=True))

    def _take_pending(self, xi: np.ndarray) -> int | None:
        for index, row in self._pending.items():
            if np.allclose(row, xi, rtol=0, atol=1e-12):
                del self._pending[index]
                return index
        return None
