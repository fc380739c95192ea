"""The peers a user would pick instead of the paper's optimizers: Optuna's samplers through its
ask/tell interface (``study.ask()`` / ``study.tell()``), behind the optional extra ``peers``
(``pip install 'adaptive-mpc[peers]'``).

- ``Optuna-TPE``: ``TPESampler(multivariate=True)`` (Optuna's multi-objective default is the
  independent TPE; the multivariate one is what its authors recommend and what a user would try);
- ``Optuna-NSGAII``: ``NSGAIISampler`` with Optuna's defaults.

They run through the same archive, executors and cost accounting as every other optimizer. A
crashed evaluation is a failed trial (``TrialState.FAIL``), Optuna's own convention: its samplers
learn from completed trials only. Points are the unit box [0, 1]^d, objectives the scenario's
normalized ones, minimized. A resumed run tells the archived evaluations as finished trials
(``replay = "data"``): Optuna's samplers keep no other state. ``start`` points (a known working
weighting) are enqueued as the first trials (``study.enqueue_trial``), as the MOBO variants open
their initial design with them.
"""

from __future__ import annotations

import numpy as np

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.optimizers import PEERS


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
        if name == "Optuna-TPE":
            sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True)
        elif name == "Optuna-NSGAII":
            sampler = optuna.samplers.NSGAIISampler(seed=seed)
        else:
            raise ConfigError(f"unknown peer {name!r}; choose one of {', '.join(PEERS)}")
        self.name, self.dim = name, dim
        self._optuna = optuna
        self.study = optuna.create_study(directions=["minimize"] * n_objectives, sampler=sampler)
        self._names = [f"x{i}" for i in range(dim)]
        self._distributions = {n: optuna.distributions.FloatDistribution(0.0, 1.0) for n in self._names}
        self._pending: list = []
        # enqueued at the first ask of a run that has told nothing yet (a resumed run evaluated them)
        self._start = np.empty((0, dim)) if start is None else np.atleast_2d(np.asarray(start, dtype=float))

    def ask(self, n: int) -> np.ndarray:
        if len(self._start) and not self.study.trials:
            for row in self._start:
                self.study.enqueue_trial(dict(zip(self._names, (float(v) for v in row), strict=True)))
        self._start = self._start[:0]
        trials = [self.study.ask(self._distributions) for _ in range(n)]
        self._pending.extend(trials)
        return np.array([[t.params[k] for k in self._names] for t in trials]).reshape(len(trials), self.dim)

    def tell(self, x, y, feasible, steps=None, margin=None) -> None:
        state = self._optuna.trial.TrialState
        for xi, yi, ok in zip(np.atleast_2d(x), np.atleast_2d(y), np.asarray(feasible, dtype=bool), strict=True):
            ok = bool(ok) and bool(np.all(np.isfinite(yi)))
            values = [float(v) for v in yi] if ok else None
            trial = self._take_pending(xi)
            if trial is not None:
                self.study.tell(trial, values, state=state.COMPLETE if ok else state.FAIL)
            else:  # an evaluation of a resumed run: the study learns it as a finished trial
                self.study.add_trial(self._optuna.trial.create_trial(
                    params=dict(zip(self._names, (float(v) for v in xi), strict=True)),
                    distributions=self._distributions, values=values, state=state.COMPLETE if ok else state.FAIL))

    def _take_pending(self, xi: np.ndarray):
        for i, trial in enumerate(self._pending):
            if np.allclose([trial.params[k] for k in self._names], xi, rtol=0, atol=1e-12):
                return self._pending.pop(i)
        return None
