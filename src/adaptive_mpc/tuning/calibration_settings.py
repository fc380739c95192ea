"""A calibration's settings: what ``calibrate`` and ``adaptive-mpc calibrate`` are asked to do.

Every check that needs no file, executor or worker is made here, when the settings are made, so a
wrong option fails before anything is created.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import DEFAULT_SCENARIO, MAX_SEED
from adaptive_mpc.tuning.batch import BATCH_RULES, P_OVERHEAD_DESIRED
from adaptive_mpc.tuning.cost import TIME_MODELS
from adaptive_mpc.tuning.executors import BACKENDS
from adaptive_mpc.tuning.optimizers import DEFAULT, OPTIMIZERS
from adaptive_mpc.tuning.optimizers.sampling import MAX_GRID_LEVELS

#: what a calibration asked for on the command line runs when it is given no budget
DEFAULT_BUDGET_EVALS = 200
#: episodes per row in the re-evaluation stage of a world with episodes (highway, parking)
DEFAULT_REEVALUATE_EPISODES = 10
MAX_REEVALUATE_EPISODES = 1000


@dataclass
class CalibrationSettings:
    """A calibration's settings; their defaults are the command line's (``adaptive-mpc calibrate``).

    Exactly one budget is given: ``budget_evals`` or ``budget_steps``.

    Args:
        scenario: a scenario's name or the path of its .toml file.
        optimizer: one of ``tuning.optimizers.OPTIMIZERS``.
        seed: the optimizer's random seed, in [0, 2^32 - 1].
        budget_evals: stop after this many evaluations (>= 1).
        budget_steps: stop after this many simulation steps, the optimizer's overhead converted to
            steps included (the paper's measure, >= 1).
        out: the Pareto table's path (.json); None: ``runs/<scenario>/`` (``RunFiles``).
        archive: the SQLite archive's path; None: beside the table.
        resume: continue the run stored in the archive (its pending points first).
        backend: where evaluations run: "process" (one worker per core), "serial" or "ray".
        workers: the number of workers (>= 1); None: one per core.
        address: the Ray cluster's address (``backend`` "ray" only).
        levels: Grid: levels per dimension, in [2, ``MAX_GRID_LEVELS``].
        batch_size: Rand and Grid: points per iteration (>= 1); None: 4 per worker.
        overhead_share: p_o,des of the adaptive batch size, the desired ratio of optimizer
            overhead to simulation time per iteration, in (0, 1].
        batch_rule: the adaptive variants' batch size: "robust" (against a full evaluation's time,
            bounded growth, at most a quarter of the data; see tuning/batch.py) or "paper" (the
            paper's rule as written).
        declared_overhead_s: count every iteration's optimizer overhead (ask + tell) as this many
            seconds (>= 0) instead of the measured time, so that batch sizes and cost do not depend
            on the machine or its load (tests); None: measured.
        start_from_default: MOBO variants: open the initial design with the scenario's
            controller.default_theta (a known working weighting) instead of drawing all of it at
            random; helps where most of the box crashes.
        time_model: what one evaluation costs in time, for the adaptive batch size and the
            overhead -> steps conversion: "measured" (its wall time), "paper" (the paper's RSim:
            20 s per 8.4e3 steps, so that overhead weighs as it did there) or a number of seconds
            (> 0) per evaluation.
        reevaluate_episodes: the re-evaluation stage: every row of the table driven again on
            episode seeds 0..N-1 (one evaluation each), the table then resting on those; None:
            ``DEFAULT_REEVALUATE_EPISODES`` where the world has episodes, none where it has no
            randomness; 0: no re-evaluation; at most ``MAX_REEVALUATE_EPISODES``.
        perturb: ``--perturb``: calibrate on a perturbed car (standard names or .toml files,
            comma-separated; ``sim.perturbation``); the MPFC keeps the nominal model. None: the
            nominal car.

    Raises:
        ConfigError: no budget or two, a value out of its range, an unknown optimizer, backend,
            batch rule or time model, or an address without the Ray backend.
    """

    scenario: str = DEFAULT_SCENARIO
    optimizer: str = DEFAULT
    seed: int = 0
    budget_evals: int | None = None
    budget_steps: int | None = None
    out: Path | None = None
    archive: Path | None = None
    resume: bool = False
    backend: str = "process"
    workers: int | None = None
    address: str | None = None
    levels: int = 6
    batch_size: int | None = None
    overhead_share: float = P_OVERHEAD_DESIRED
    batch_rule: str = "robust"
    declared_overhead_s: float | None = None
    start_from_default: bool = False
    time_model: str | float = "measured"
    reevaluate_episodes: int | None = None
    perturb: str | None = None

    def __post_init__(self):
        if (self.budget_evals is None) == (self.budget_steps is None):
            raise ConfigError("give exactly one budget: in evaluations or in simulation steps")
        for name in ("budget_evals", "budget_steps", "batch_size", "workers"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"{name} must be a whole number >= 1, got {value!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"unknown optimizer {self.optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("--address is the address of a Ray cluster: it needs --backend ray")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be a whole number in [0, {MAX_SEED}], got {self.seed!r}")
        if not 2 <= self.levels <= MAX_GRID_LEVELS:
            raise ConfigError(f"levels must lie in [2, {MAX_GRID_LEVELS}], got {self.levels}")
        if not (math.isfinite(self.overhead_share) and 0.0 < self.overhead_share <= 1.0):
            raise ConfigError(f"overhead_share must lie in (0, 1], got {self.overhead_share}")
        if self.batch_rule not in BATCH_RULES:
            raise ConfigError(f"batch_rule must be one of {', '.join(BATCH_RULES)}, got {self.batch_rule!r}")
        tm = self.time_model
        if not (tm in TIME_MODELS or (isinstance(tm, float | int) and not isinstance(tm, bool) and math.isfinite(tm)
                                      and tm > 0)):
            raise ConfigError(f"time_model must be {' or '.join(TIME_MODELS)} or a number of seconds > 0, got {tm!r}")
        r = self.reevaluate_episodes
        if r is not None and (isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= MAX_REEVALUATE_EPISODES):
            raise ConfigError(f"reevaluate_episodes must be a whole number in [0, {MAX_REEVALUATE_EPISODES}], got {r!r}")
        if self.declared_overhead_s is not None and not (math.isfinite(self.declared_overhead_s)
                                                         and self.declared_overhead_s >= 0):
            raise ConfigError(f"declared_overhead_s must be a finite number >= 0, got {self.declared_overhead_s}")

    @classmethod
    def asked(cls, **options) -> CalibrationSettings:
        """The settings of a command line: ``DEFAULT_BUDGET_EVALS`` evaluations when no budget is given.

        Args:
            **options: the fields given, by name (a budget of None counts as not given).

        Returns:
            The settings.

        Raises:
            ConfigError: as the constructor.
        """
        if options.get("budget_evals") is None and options.get("budget_steps") is None:
            options["budget_evals"] = DEFAULT_BUDGET_EVALS
        return cls(**options)

    def changed(self) -> dict:
        """The settings that differ from their defaults (e.g. for the command line that continues
        this calibration).

        Returns:
            Their values by field name.
        """
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) != f.default}
