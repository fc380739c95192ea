"""What a calibration reports: its progress while it runs (a callback, observers of every
evaluation and iteration) and its summary at the end.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from adaptive_mpc.tuning.archive import Row
from adaptive_mpc.tuning.cost import Cost


@dataclass
class CalibrationSummary:
    """What a finished (or stopped) calibration did: its counts, its cost (``steps_used`` in
    simulation steps, the overhead included), where its files are and its iterations (``history``,
    one dict per iteration as the archive holds it)."""

    scenario: str
    optimizer: str
    seed: int
    evaluations: int
    crashes: int
    hypervolume: float
    steps_used: float
    overhead_share: float
    iterations: int
    pareto_points: int
    table: str
    archive: str
    resumed_evaluations: int = 0
    stopped: bool = False  # ended by request_stop (a signal) before its budget
    stop_reason: str = ""  # why, where it was not a signal (the Ray cluster's head gone)
    pending: int = 0  # asked points not evaluated: a resume evaluates them first
    fallbacks: int = 0  # iterations whose ask fell back after a numerical failure (see history notes)
    #: the re-evaluation stage: its episodes per row, the rows done of the optimizer's table, and those
    #: that crashed there (the table rests on the re-evaluation once every row is done)
    reevaluation_episodes: int = 0
    reevaluated_rows: int = 0
    reevaluation_crashes: int = 0
    history: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


ProgressFn = Callable[[dict], None]


class CalibrationObserver(Protocol):
    """Sees every finished evaluation and every closed iteration, replayed ones of a resumed run first
    (e.g. the rerun recording)."""

    def evaluation(self, row: Row, cost: Cost) -> None: ...

    def iteration(self, k: int, progress: dict, front: np.ndarray) -> None: ...


class Observers:
    """The fan-out to every observer of a run, in the order they were added."""

    def __init__(self, observers: Sequence[CalibrationObserver] = ()):
        self._all = list(observers)

    def add(self, observer: CalibrationObserver) -> None:
        self._all.append(observer)

    def evaluation(self, row: Row, cost: Cost) -> None:
        for o in self._all:
            o.evaluation(row, cost)

    def iteration(self, k: int, progress: dict, front: np.ndarray) -> None:
        for o in self._all:
            o.iteration(k, progress, front)

    def __bool__(self) -> bool:
        return bool(self._all)
