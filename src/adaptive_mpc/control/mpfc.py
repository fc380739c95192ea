"""Model predictive path-following control (MPFC, paper eqs. 7-8) with runtime weights.

The controller of the loop: ``reset`` once per run, ``step`` at each sample time, ``set_weights``
any time. Its OCP (``control.ocp``) and solver (``control.solvers``) are built once per (vehicle,
horizon, sample time, solver) and cached: weights, the initial state, the desired path speed per
stage and the path data are parameters, so set_weights() and a new reference are parameter
updates, never a rebuild. Each step starts from the previous plan shifted by one interval; a
solver failure is reported in the step's result and the shifted plan's input applied instead.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.codegen import FastFunction
from adaptive_mpc.control.ocp import N_PATH, V_MAX_MPS, least_squares_ocp
from adaptive_mpc.control.solvers import DEFAULT_SOLVER, SOLVERS, Solution, make_solver
from adaptive_mpc.control.weights import WEIGHT_VECTOR_SIZE, Weights
from adaptive_mpc.errors import StateError
from adaptive_mpc.reference import ReferencePath
from adaptive_mpc.vehicle.params import VehicleParams

#: SOLVERS' home is control.solvers; the MPFC's users read it here, beside the settings it checks
__all__ = ["MPFC", "SOLVERS", "MPFCSettings", "SpeedFn", "StepResult"]


@dataclass(frozen=True)
class MPFCSettings:
    """What the OCP is built for; one built OCP serves every MPFC of equal settings and vehicle.

    Args:
        sample_time_s: the MPC's sample time Ts [s], > 0; also the prediction's interval.
        horizon_steps: the prediction horizon N in intervals, >= 2.
        solver: one of ``SOLVERS``.

    Raises:
        ValueError: an unknown solver, Ts <= 0 or N < 2.
    """

    sample_time_s: float = 0.1
    horizon_steps: int = 20
    solver: str = DEFAULT_SOLVER

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {', '.join(SOLVERS)}")
        if self.sample_time_s <= 0 or self.horizon_steps < 2:
            raise ValueError("sample_time_s must be > 0 and horizon_steps >= 2")

    @property
    def horizon_s(self) -> float:
        return self.sample_time_s * self.horizon_steps


@dataclass
class StepResult:
    """What one MPC step hands to the plant and the recorder."""

    u: np.ndarray  # (2,): (a_target [m/s^2], steering_wheel_rate [rad/s]) applied over the next interval
    success: bool
    status: str
    solve_time_s: float
    predicted_states: np.ndarray  # (N+1, 7): x, y [m], psi [rad], v [m/s], delta [rad], a [m/s^2], s [m]
    s: float  # path parameter at the current time [m]
    fallback: bool = False  # True when u comes from the shifted previous plan


@functools.lru_cache(maxsize=8)
def _build(vehicle: VehicleParams, cfg: MPFCSettings):
    """The OCP's solver, its layout, its bounds and its one-interval prediction (compiled once)."""
    ocp = least_squares_ocp(vehicle, cfg.horizon_steps, cfg.sample_time_s)
    return make_solver(cfg.solver, ocp), ocp.layout, ocp.lbx, ocp.ubx, FastFunction(ocp.rk4, compile=False)


#: the desired path speed: path parameters s (n,) [m] -> v_s,des (n,) [m/s]
SpeedFn = Callable[[np.ndarray], np.ndarray]


class MPFC:
    """Path-following MPC: ``reset`` once, ``step(state)`` each sample time, ``set_weights(w)`` any time.

    Args:
        vehicle: the prediction model's parameters (and its input and state bounds).
        path: the reference path; None when the reference comes with the episode (a world's
            ``reset`` sets it): the NLP does not depend on it, only its parameters do.
        v_des: the desired path speed along the path (``SpeedFn``: s (n,) [m] -> v_s,des (n,)
            [m/s]), evaluated at each stage's s.
        weights: the cost weights in force until ``set_weights``.
        config: sample time, horizon and solver; MPFCs of equal ``config`` and ``vehicle`` share
            one built NLP.
    """

    def __init__(self, vehicle: VehicleParams, path: ReferencePath | None, v_des: SpeedFn, weights: Weights,
                 config: MPFCSettings = MPFCSettings()):
        self.vehicle = vehicle
        self.config = config
        self.path = path
        self.v_des = v_des
        self._solver, self._lay, lbx, ubx, self._rk4 = _build(vehicle, config)
        self._lbx, self._ubx = lbx.copy(), ubx.copy()  # own copies: the x_0 entries change every step
        self._ng = self._solver.ng
        n = config.horizon_steps
        # the NLP parameters [weights, path data per stage (N_PATH x (n+1), column-major), v_s,des, heading
        # offset, tracking point], refilled in place at every step
        self._p = np.zeros(WEIGHT_VECTOR_SIZE + N_PATH * (n + 1) + n + 2)
        self._p_path = self._p[WEIGHT_VECTOR_SIZE:WEIGHT_VECTOR_SIZE + N_PATH * (n + 1)].reshape(n + 1, N_PATH)
        self._p_vdes = self._p[WEIGHT_VECTOR_SIZE + N_PATH * (n + 1):-2]
        self._weights = weights.as_vector()
        self._w: np.ndarray | None = None
        self._lam_x = np.zeros(self._lay.size)
        self._lam_g = np.zeros(self._ng)
        self.gear = 1
        self.tracking_point_m = 0.0

    def set_gear(self, gear: int) -> None:
        """Drive the path forward or in reverse; the path parameter s advances in both.

        Bounds and one parameter change, the NLP stays. Call ``reset`` afterwards: the old plan is
        for the other gear.

        Args:
            gear: +1 forward (v >= 0) or -1 in reverse (v <= 0, the car facing against the path's
                direction of travel).

        Raises:
            ValueError: a gear other than +1 or -1.
        """
        if gear not in (1, -1):
            raise ValueError(f"gear must be +1 or -1, got {gear!r}")
        self.gear = gear
        iv = self._lay.idx_x[1:, 3]
        self._lbx[iv], self._ubx[iv] = (0.0, V_MAX_MPS) if gear == 1 else (-V_MAX_MPS, 0.0)

    def set_tracking_point(self, offset_m: float) -> None:
        """Make another point of the car than the model's reference point follow the path.

        E.g. the rear axle (-l_r) for Reeds-Shepp plans: in reverse the centre's direct sideways
        response to steering opposes its long-term one, the rear axle's does not.

        Args:
            offset_m: the point's distance ahead of the model's reference point along the car's
                heading [m] (negative: behind it).
        """
        self.tracking_point_m = float(offset_m)

    def set_path(self, path: ReferencePath) -> None:
        """Follow another reference from the next step on, e.g. a lane change.

        Args:
            path: the new reference; it must share the old one's arc-length parametrization near
                the current s, since the plan (and its s) is kept.
        """
        self.path = path

    @property
    def _heading_offset(self) -> float:
        return 0.0 if self.gear == 1 else -np.pi

    @property
    def weights(self) -> np.ndarray:
        """The weights in force, (9,) in ``Weights.as_vector``'s order (a copy)."""
        return self._weights.copy()

    @property
    def codegen_status(self) -> str:
        """How the QP data are evaluated: compiled (the library), or interpreted and why."""
        fast = getattr(self._solver, "codegen", None)
        return fast.status if fast is not None else f"{self.config.solver}: CasADi's own NLP functions"

    def wait_compiled(self, timeout_s: float = 600.0) -> str:
        """Block until the background compilation of the QP data has ended (for benchmarks).

        Args:
            timeout_s: the longest wait [s].

        Returns:
            ``codegen_status`` after the wait.
        """
        fast = getattr(self._solver, "codegen", None)
        return fast.wait(timeout_s) if fast is not None else self.codegen_status

    @property
    def solver_id(self) -> int:
        """Identity of the compiled NLP; unchanged by set_weights()."""
        return id(self._solver)

    def set_weights(self, weights: Weights) -> None:
        """Hot-swap the cost weights: a parameter update of the built NLP, in force from the next
        solve on (``solver_id`` stays).

        Args:
            weights: the new Q, R and P diagonals.
        """
        self._weights = weights.as_vector()

    def reset(self, state: np.ndarray, s0: float, init_iterations: int = 20) -> None:
        """Start a run at path parameter s0.

        Guesses the reference driven at the current speed, then iterates the OCP at this state
        until the plan settles (the usual RTI initialization); multipliers start at zero.

        Args:
            state: the car's state, (6,) or longer: x, y [m], psi [rad], v [m/s], delta [rad],
                a [m/s^2] (further entries are ignored).
            s0: the path parameter to start at [m].
            init_iterations: the most solver calls of the initialization.

        Raises:
            StateError: the MPFC has no reference path (``set_path`` first).
        """
        if self.path is None:
            raise StateError("the MPFC has no reference path: set_path before reset")
        n, ts = self.config.horizon_steps, self.config.sample_time_s
        lay = self._lay
        w = np.zeros(lay.size)
        speed = max(abs(float(state[3])), 0.1)
        s = s0 + speed * ts * np.arange(n + 1)
        ps = self.path.sample(s)
        psi = ps.psi + self._heading_offset
        d = self.tracking_point_m
        w[lay.idx_x[:, 0]], w[lay.idx_x[:, 1]], w[lay.idx_x[:, 2]] = ps.x - d * np.cos(psi), ps.y - d * np.sin(psi), psi
        w[lay.idx_x[:, 3]] = self.gear * speed
        w[lay.idx_x[:, 6]] = s
        w[lay.idx_u[:, 2]] = speed
        self._lam_x = np.zeros(self._lay.size)
        self._lam_g = np.zeros(self._ng)
        x0 = np.concatenate([np.asarray(state, dtype=float)[:6], [s0]])
        for _ in range(init_iterations):
            sol, ok, _ = self._solve(w, x0)
            if not ok:
                break
            step = np.max(np.abs(sol.w - w))
            w, self._lam_x, self._lam_g = sol.w, sol.lam_x, sol.lam_g
            if step < 1e-6:
                break
        w[lay.idx_x[0]] = x0
        self._w = w

    def _solve(self, w0: np.ndarray, x0: np.ndarray) -> tuple[Solution | None, bool, str]:
        """One solver call from guess w0 at initial state x0; the path is expanded about w0's s."""
        lay = self._lay
        w0 = w0.copy()
        ix0 = lay.idx_x[0]
        w0[ix0] = x0
        s_bar = w0[lay.idx_x[:, 6]]
        ps = self.path.sample(s_bar)
        p, pp = self._p, self._p_path
        p[:WEIGHT_VECTOR_SIZE] = self._weights
        pp[:, 0], pp[:, 1], pp[:, 2], pp[:, 3], pp[:, 4] = ps.x, ps.y, ps.psi, ps.kappa, s_bar
        self._p_vdes[:] = self.v_des(s_bar[:-1])
        p[-2], p[-1] = self._heading_offset, self.tracking_point_m
        # the measured state enters as fixed bounds on x_0 (overwritten at every call, no copy)
        self._lbx[ix0] = self._ubx[ix0] = x0
        try:
            sol = self._solver(w0, p, self._lbx, self._ubx, self._lam_x, self._lam_g)
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN in a function)
            return None, False, f"error: {exc}".splitlines()[0][:120]
        if not sol.ok:
            return sol, False, sol.status
        if not np.all(np.isfinite(sol.w)):
            return sol, False, "non-finite solution"
        return sol, True, sol.status

    def _shift(self, w: np.ndarray) -> np.ndarray:
        """The previous solution moved one interval ahead, the last interval repeated."""
        lay = self._lay
        out = w.copy()
        out[lay.shift_to] = w[lay.shift_from]
        out[lay.idx_x[-1]] = self._rk4(w[lay.idx_x[-1]], w[lay.idx_u[-1]])[0]
        return out

    def step(self, state: np.ndarray) -> StepResult:
        """One MPC step: solve the OCP from ``state`` and the controller's own s.

        Args:
            state: the measured (or estimated) state, (6,) or longer: x, y [m], psi [rad],
                v [m/s], delta [rad], a [m/s^2] (further entries are ignored).

        Returns:
            The input for the next interval, the predicted states and the solver's verdict; on a
            solver failure ``success`` is False and ``u`` comes from the shifted previous plan
            (``fallback``).

        Raises:
            RuntimeError: ``reset`` was not called.
        """
        if self._w is None:
            raise RuntimeError("call reset() before step()")
        lay = self._lay
        w0 = self._w
        s_now = float(w0[lay.idx_x[0, 6]])
        x0 = np.concatenate([np.asarray(state, dtype=float)[:6], [s_now]])
        t0 = time.perf_counter()
        sol, ok, status = self._solve(w0, x0)
        dt = time.perf_counter() - t0
        if ok:
            self._lam_x, self._lam_g = sol.lam_x, sol.lam_g
            u = sol.w[lay.idx_u[0, :2]].copy()
            pred = sol.w[lay.idx_x]
            self._w = self._shift(sol.w)
        else:
            # fall back to the previous plan, shifted: its first input is the one planned for now
            u = w0[lay.idx_u[0, :2]].copy()
            pred = w0[lay.idx_x]
            self._lam_x = np.zeros(self._lay.size)
            self._lam_g = np.zeros(self._ng)
            self._w = self._shift(w0)
        return StepResult(u=u, success=ok, status=status, solve_time_s=dt, predicted_states=pred, s=s_now,
                          fallback=not ok)
