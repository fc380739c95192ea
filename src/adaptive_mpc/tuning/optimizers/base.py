"""The ask/tell contract every optimizer meets; optimizers never call a simulation.

Points live in the unit box [0, 1]^d (theta = -3 + 7 x), objectives are normalized by the
scenario (the hypervolume reference maps to 1) and NaN where the run crashed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, Protocol

import numpy as np

#: the paper's objectives J1..J3 (``indicators.HV_REFERENCE``): the number an optimizer is made for
#: where the problem does not say
N_OBJECTIVES = 3


class Optimizer(Protocol):
    name: str
    #: "adaptive": the loop sizes each batch by the paper's S_k; "fixed": ask(n) gets the loop's
    #: fixed batch size; "population": the optimizer returns its own generation whatever n is
    batching: Literal["adaptive", "fixed", "population"]
    #: how a resumed run rebuilds the state: "data" tells all archived evaluations at once;
    #: "asks" replays ask/tell per iteration (the optimizer must be deterministic given its seed)
    replay: Literal["data", "asks"]
    #: what the last ask had to fall back on after a numerical failure (empty when nothing)
    ask_notes: Sequence[str]

    def ask(self, n: int) -> np.ndarray:
        """The next batch of points, shape (q, d)."""
        ...

    def tell(self, x: np.ndarray, y: np.ndarray, feasible: np.ndarray, steps: np.ndarray | None = None,
             margin: np.ndarray | None = None) -> None:
        """Results of evaluated points: y (q, m) normalized objectives, NaN rows where not feasible;
        ``steps`` (q,) the simulation steps each run took, which for a crashed run says how far it
        got; ``margin`` (q,) how far each finished run stayed from crashing, in [0, 1]
        (``EvaluationResult.margin``; NaN or None: not known)."""
        ...
