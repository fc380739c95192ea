"""The recorder: per plant step signals and per MPC step solver data of one closed-loop run."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from adaptive_mpc.control.weights import THETA_DIM, WEIGHT_VECTOR_SIZE, Weights, weights_to_theta

PLANT_CHANNELS = (
    "t_s", "x_m", "y_m", "psi_rad", "v_mps", "v_des_mps", "e_lat_m", "s_m",
    "a_lat_mps2", "a_long_mps2", "a_target_mps2", "steering_wheel_rate_radps", "delta_rad", "mpc_step",
)
MPC_CHANNELS = ("t_s", "s_path_m", "solve_time_s", "success", "fallback")


@dataclass
class Trajectory:
    """Preallocated signal buffers; ``n`` plant steps and ``n_mpc`` MPC steps are valid."""

    max_steps: int
    max_mpc_steps: int
    horizon_steps: int
    plant: np.ndarray = field(init=False)
    mpc: np.ndarray = field(init=False)
    predictions: np.ndarray = field(init=False)
    weights: np.ndarray = field(init=False)
    mpc_status: list[str] = field(default_factory=list)
    n: int = 0
    n_mpc: int = 0

    def __post_init__(self):
        self.plant = np.full((self.max_steps, len(PLANT_CHANNELS)), np.nan)
        self.mpc = np.full((self.max_mpc_steps, len(MPC_CHANNELS)), np.nan)
        self.predictions = np.full((self.max_mpc_steps, self.horizon_steps + 1, 7), np.nan)
        self.weights = np.full((self.max_mpc_steps, WEIGHT_VECTOR_SIZE), np.nan)

    def __getitem__(self, name: str) -> np.ndarray:
        """A plant-rate signal by name, e.g. ``traj["v_mps"]``."""
        return self.plant[: self.n, PLANT_CHANNELS.index(name)]

    def mpc_signal(self, name: str) -> np.ndarray:
        return self.mpc[: self.n_mpc, MPC_CHANNELS.index(name)]

    def append_mpc(self, t_s, s_path_m, solve_time_s, success, fallback, status, predicted, weights):
        """One MPC step, with the weight vector that was in force for it."""
        k = self.n_mpc
        self.mpc[k] = (t_s, s_path_m, solve_time_s, success, fallback)
        self.predictions[k] = predicted
        self.weights[k] = weights
        self.mpc_status.append(status)
        self.n_mpc += 1

    @property
    def weights_timeline(self) -> np.ndarray:
        """(n_mpc, 9) weights in force at each MPC step (``Weights.as_vector`` layout)."""
        return self.weights[: self.n_mpc]

    @property
    def theta_timeline(self) -> np.ndarray:
        """(n_mpc, 5) theta of the weights in force at each MPC step."""
        rows = [weights_to_theta(Weights.from_vector(w)) for w in self.weights_timeline]
        return np.array(rows).reshape(-1, THETA_DIM)

    @property
    def duration_s(self) -> float:
        """Simulated time up to the last recorded plant row."""
        return float(self.plant[self.n - 1, 0]) if self.n else 0.0

    def append_plant(self, block: np.ndarray) -> None:
        m = len(block)
        self.plant[self.n : self.n + m] = block
        self.n += m
