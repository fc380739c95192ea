"""What the scheduler puts in force at one step (``Scheduler.update`` returns it): the weights and why."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adaptive_mpc.control.weights import Weights


@dataclass(frozen=True)
class Decision:
    """What the scheduler put in force for one step, and why (``Scheduler.update`` returns one).

    Args:
        theta: (5,) the theta in force at this step (log10 of the weights; in [-3, 4]).
        weights: the MPFC cost weights of ``theta`` (``theta_to_weights``).
        situation: the situation in force (after hysteresis and dwell), a name of the policy.
        row: the index of the table row being ramped to or in force (-1: none yet).
        ramp_progress: 0 at a switch, 1 once the row's theta is in force.
        why: what happened at this step, for a reader ("" where nothing did).
        switched: a new situation (and its row) was taken at this step, the start included.
        supervisor: the anomaly the supervisor holds the safe row for ("" when it does not).
        intervention: the supervisor took the safe row at this step.
    """

    theta: np.ndarray
    weights: Weights
    situation: str
    row: int
    ramp_progress: float
    why: str
    switched: bool = False
    supervisor: str = ""
    intervention: bool = False

    @property
    def named_weights(self) -> dict[str, float]:
        """The weights in force by name: what a foreign controller applies.

        Returns:
            {name: weight} for ``q_xy``, ``q_psi``, ``q_a``, ``r_a``, ``r_omega``, ``r_v``,
            ``p_xy``, ``p_psi``, ``p_a`` (the diagonals of Q, R and P, dimensionless, > 0).
        """
        return self.weights.as_dict()

    def to_dict(self) -> dict:
        """The decision as plain data.

        Returns:
            A JSON-ready dict: ``theta`` (a list of 5), ``weights`` (``named_weights``) and the
            other fields by name.
        """
        return {"theta": [float(v) for v in self.theta], "weights": self.named_weights, "situation": self.situation,
                "row": self.row, "ramp_progress": self.ramp_progress, "why": self.why, "switched": self.switched,
                "supervisor": self.supervisor, "intervention": self.intervention}
