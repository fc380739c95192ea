"""Objectives J1..J3 (paper eqs. 13-15) and the evaluation result with its crash reason."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np

from adaptive_mpc.sim.trajectory import Trajectory

OBJECTIVE_NAMES = ("J1", "J2", "J3")
OBJECTIVE_UNITS = ("m/s", "m", "m/s^2")


class Reason(StrEnum):
    """Why a run is infeasible (l(theta) = 0); ``OK`` for a feasible run."""

    OK = "ok"
    LATERAL_ERROR = "lateral_error"
    LAP_NOT_COMPLETED = "lap_not_completed"
    COLLISION = "collision"
    OFF_ROAD = "off_road"
    SOLVER_FAILURE = "solver_failure"
    NAN_STATE = "nan_state"
    TIMEOUT = "timeout"
    POSE_ERROR = "pose_error"  # parking: at rest outside the spot's tolerance
    EXCEPTION = "exception"
    CRASH_REGION = "crash_region"  # synthetic problems only


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def objectives(traj: Trajectory) -> np.ndarray:
    """J1 = RMS(v_des - v), J2 = RMS(e_lat), J3 = RMS(sqrt(a_lat^2 + a_long^2)) over all plant steps."""
    return np.array(
        [
            rms(traj["v_des_mps"] - traj["v_mps"]),
            rms(traj["e_lat_m"]),
            rms(np.hypot(traj["a_lat_mps2"], traj["a_long_mps2"])),
        ]
    )


@dataclass(frozen=True)
class EvaluationResult:
    """One evaluation theta -> objectives; a crashed run carries NaN objectives, as in the paper."""

    theta: tuple[float, ...]
    objectives: tuple[float, float, float]
    feasible: bool
    reason: str
    steps: int
    wall_time_s: float
    solve_time_ms_median: float
    solve_time_ms_p99: float
    detail: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["objectives"] = dict(zip(OBJECTIVE_NAMES, self.objectives)) if self.feasible else None
        return d
