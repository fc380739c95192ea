"""The simulated vehicle: the dynamic single-track model integrated at a fixed plant step."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from adaptive_mpc.codegen import FastFunction
from adaptive_mpc.vehicle.models import PLANT_STATES, plant_step
from adaptive_mpc.vehicle.params import VehicleParams


@functools.lru_cache(maxsize=8)
def _interval_function(p: VehicleParams, dt_s: float, n_steps: int) -> FastFunction:
    """(x0, u) -> (states after each of n_steps plant steps, [a_long; a_lat] at each), one SX call."""
    step = plant_step(p, dt_s)
    x = ca.SX.sym("x", len(PLANT_STATES))
    u = ca.SX.sym("u", 2)
    xs, accs = [], []
    xk = x
    for _ in range(n_steps):
        xk, acc = step(xk, u)
        xs.append(xk)
        accs.append(acc)
    return FastFunction(ca.Function("plant_interval", [x, u], [ca.horzcat(*xs), ca.horzcat(*accs)]))


class Plant:
    """Holds the vehicle state and advances it by whole plant steps under a held input."""

    def __init__(self, params: VehicleParams, dt_s: float, steps_per_interval: int, x0: np.ndarray):
        self.params = params
        self.dt_s = dt_s
        self.steps_per_interval = steps_per_interval
        self._interval = _interval_function(params, dt_s, steps_per_interval)
        self.state = np.asarray(x0, dtype=float).copy()

    def advance(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hold ``u`` for one control interval: (states (n, 8), accelerations (n, 2) [a_long, a_lat])."""
        xs, accs = self._interval(self.state, u)  # column-major (8, n) and (2, n): rows are steps
        n = self.steps_per_interval
        xs = xs.reshape(n, -1).copy()
        self.state = xs[-1].copy()
        return xs, accs.reshape(n, -1).copy()


def straight_driving_state(x: float, y: float, psi: float, v: float) -> np.ndarray:
    """Plant state of a car driving straight at speed v with no slip and no acceleration."""
    return np.array([x, y, psi, v, 0.0, 0.0, 0.0, 0.0])
