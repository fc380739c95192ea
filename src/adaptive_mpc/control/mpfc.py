"""Model predictive path-following control (MPFC, paper eqs. 7-8) with runtime weights.

One CasADi NLP per (vehicle, horizon, sample time, solver), built once and cached. Multiple
shooting over N intervals of the kinematic prediction model; the path parameter s is a state
driven by the virtual input v_s >= 0. The cost is

    sum_k Ts (||e_k, a_lat,k||^2_Q + ||u_k, v_s,k - v_s,des,k||^2_R) + ||e_N, a_lat,N||^2_P

with e = (x - x_r(s), y - y_r(s), psi - psi_r(s)). Weights, the initial state, the desired path
speed per stage and the path data are NLP parameters: set_weights() and a new reference are
parameter updates, never a rebuild. The path enters as a second-order expansion of p(s) about
the warm-start guess s_bar_k of each stage, so the NLP never needs the whole map.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from adaptive_mpc.control.weights import WEIGHT_VECTOR_SIZE, Weights
from adaptive_mpc.path import ReferencePath
from adaptive_mpc.vehicle.models import PRED_INPUTS, PRED_STATES, prediction_dynamics
from adaptive_mpc.vehicle.params import VehicleParams

NX = len(PRED_STATES)
NU = len(PRED_INPUTS)
N_PATH = 5  # x_bar, y_bar, psi_bar, kappa_bar, s_bar per stage
V_S_MAX_MPS = 40.0
V_MAX_MPS = 40.0

SOLVERS = ("rti-gn-qrqp", "sqp-gn-qrqp", "fatrop", "ipopt")
DEFAULT_SOLVER = "rti-gn-qrqp"
GN_SQP_MAX_ITER = 10
GN_SQP_TOL = 1e-6


@dataclass(frozen=True)
class MPFCConfig:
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

    u: np.ndarray  # (a_target, steering_wheel_rate) applied over the next interval
    success: bool
    status: str
    solve_time_s: float
    predicted_states: np.ndarray  # (N+1, 7)
    s: float  # path parameter at the current time
    fallback: bool = False  # True when u comes from the shifted previous plan


@dataclass
class _Layout:
    n: int
    idx_x: np.ndarray = field(init=False)
    idx_u: np.ndarray = field(init=False)

    def __post_init__(self):
        # interleaved [x0, u0, x1, u1, ..., xN]: the stage structure fatrop detects
        stride = NX + NU
        self.idx_x = np.array([[k * stride + i for i in range(NX)] for k in range(self.n + 1)])
        self.idx_u = np.array([[k * stride + NX + i for i in range(NU)] for k in range(self.n)])

    @property
    def size(self) -> int:
        return (self.n + 1) * NX + self.n * NU


def _path_expansion(s, path_p):
    """x_r, y_r, psi_r of the arc through (x_bar, y_bar) at s_bar with curvature kappa_bar, to 2nd order."""
    xb, yb, pb, kb, sb = path_p[0], path_p[1], path_p[2], path_p[3], path_p[4]
    ds = s - sb
    c, sn = ca.cos(pb), ca.sin(pb)
    return xb + c * ds - 0.5 * kb * sn * ds**2, yb + sn * ds + 0.5 * kb * c * ds**2, pb + kb * ds


@functools.lru_cache(maxsize=8)
def _build(vehicle: VehicleParams, cfg: MPFCConfig):
    """The OCP as least-squares residuals r(w, p) and gaps g(w, p) = F(x_k, u_k) - x_{k+1}, and its solver."""
    n, ts = cfg.horizon_steps, cfg.sample_time_s
    f = prediction_dynamics(vehicle)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    k1, _ = f(xs, us)
    k2, _ = f(xs + ts / 2 * k1, us)
    k3, _ = f(xs + ts / 2 * k2, us)
    k4, _ = f(xs + ts * k3, us)
    rk4 = ca.Function("rk4", [xs, us], [xs + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

    lay = _Layout(n)
    w = ca.SX.sym("w", lay.size)
    p_w = ca.SX.sym("weights", WEIGHT_VECTOR_SIZE)
    p_path = ca.SX.sym("path", N_PATH, n + 1)
    p_vdes = ca.SX.sym("v_s_des", n)
    p_heading = ca.SX.sym("heading_offset")  # 0 driving forward, -pi in reverse: the car faces against the path
    p_track = ca.SX.sym("tracking_point")  # the point that follows the path, metres ahead of the model's reference
    q_xy, q_psi, q_a, r_a, r_om, r_v, pf_xy, pf_psi, pf_a = (ca.sqrt(2 * c) for c in ca.vertsplit(p_w))

    def tracking(xk, pk):
        xr, yr, psir = _path_expansion(xk[6], pk)
        _, a_lat = f(xk, ca.DM.zeros(NU))
        px = xk[0] + p_track * ca.cos(xk[2])
        py = xk[1] + p_track * ca.sin(xk[2])
        return px - xr, py - yr, xk[2] - psir - p_heading, a_lat

    # cost = 1/2 ||r||^2 = sum_k Ts (||e, a_lat||^2_Q + ||u, v_s - v_s,des||^2_R) + ||e_N, a_lat,N||^2_P
    res, gaps = [], []
    sq_ts = np.sqrt(ts)
    for k in range(n):
        xk, uk = w[lay.idx_x[k]], w[lay.idx_u[k]]
        ex, ey, epsi, a_lat = tracking(xk, p_path[:, k])
        res += [sq_ts * q_xy * ex, sq_ts * q_xy * ey, sq_ts * q_psi * epsi, sq_ts * q_a * a_lat,
                sq_ts * r_a * uk[0], sq_ts * r_om * uk[1], sq_ts * r_v * (uk[2] - p_vdes[k])]
        gaps.append(rk4(xk, uk) - w[lay.idx_x[k + 1]])
    ex, ey, epsi, a_lat = tracking(w[lay.idx_x[n]], p_path[:, n])
    res += [pf_xy * ex, pf_xy * ey, pf_psi * epsi, pf_a * a_lat]
    r = ca.vertcat(*res)
    g = ca.vertcat(*gaps)
    p_all = ca.vertcat(p_w, ca.vec(p_path), p_vdes, p_heading, p_track)

    backend = _CasadiNLP if cfg.solver in ("ipopt", "fatrop") else _GaussNewtonSQP
    solver = backend(cfg.solver, w, p_all, r, g, lay)

    lbx = np.full(lay.size, -np.inf)
    ubx = np.full(lay.size, np.inf)
    iu = lay.idx_u
    lbx[iu[:, 0]], ubx[iu[:, 0]] = -vehicle.brake_max_mps2, vehicle.accel_max_mps2
    w_max = vehicle.steering_wheel_rate_max_radps
    lbx[iu[:, 1]], ubx[iu[:, 1]] = -w_max, w_max
    lbx[iu[:, 2]], ubx[iu[:, 2]] = 0.0, V_S_MAX_MPS
    ix = lay.idx_x[1:]
    lbx[ix[:, 3]], ubx[ix[:, 3]] = 0.0, V_MAX_MPS
    lbx[ix[:, 4]], ubx[ix[:, 4]] = -vehicle.delta_max_rad, vehicle.delta_max_rad
    return solver, lay, lbx, ubx, rk4


@dataclass
class _Solution:
    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    ok: bool
    status: str


class _CasadiNLP:
    """IPOPT or fatrop on the full NLP, solved to convergence from the warm start.

    Both want the initial state as an equality constraint ahead of the gaps (fatrop's structure
    detection rejects fixed bounds there), so x_0 becomes a parameter and g = [x_0 - x0; gaps].
    """

    def __init__(self, name: str, w, p, r, g, lay: _Layout):
        x0 = ca.SX.sym("x0", NX)
        self._ix0 = lay.idx_x[0]
        g_all = ca.vertcat(w[self._ix0] - x0, -g)  # fatrop detects x_{k+1} - F(x_k, u_k)
        nlp = {"x": w, "p": ca.vertcat(p, x0), "f": 0.5 * ca.dot(r, r), "g": g_all}
        opts: dict = {"print_time": False, "error_on_fail": False, "expand": True}
        if name == "ipopt":
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "max_iter": 100, "tol": 1e-6,
                             "warm_start_init_point": "yes", "mu_init": 1e-3}
        else:
            opts.update({"structure_detection": "auto", "equality": [True] * g_all.numel(), "debug": False,
                         "fatrop": {"print_level": 0, "max_iter": 100}})
        self._solver = ca.nlpsol("mpfc", name, nlp, opts)
        self.ng = g_all.numel()

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> _Solution:
        x0 = lbx[self._ix0]
        lbx, ubx = lbx.copy(), ubx.copy()
        lbx[self._ix0], ubx[self._ix0] = -np.inf, np.inf
        sol = self._solver(x0=w0, p=np.concatenate([p, x0]), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0,
                           lam_x0=lam_x0, lam_g0=lam_g0)
        stats = self._solver.stats()
        return _Solution(np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                         np.asarray(sol["lam_g"]).ravel(), bool(stats.get("success", False)),
                         str(stats.get("return_status", "unknown")))


class _GaussNewtonSQP:
    """SQP with the Gauss-Newton Hessian J_r^T J_r (always PSD), full steps.

    ``rti-*``: one QP per sample, the real-time iteration of Diehl et al. (2005) from the shifted
    solution; ``sqp-*``: iterate to ||dw||_inf < GN_SQP_TOL. The sparse QP goes to CasADi's
    active-set solver qrqp, warm-started with the previous active set (multipliers).
    """

    def __init__(self, name: str, w, p, r, g, lay: _Layout):
        self.max_iter = 1 if name.startswith("rti-") else GN_SQP_MAX_ITER
        jr = ca.jacobian(r, w)
        jg = ca.jacobian(g, w)
        h = ca.mtimes(jr.T, jr)
        self._qp_data = ca.Function("gn_qp", [w, p], [h, ca.mtimes(jr.T, r), jg, g]).expand()
        opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
        self._qp = ca.conic("gn_qp", "qrqp", {"h": h.sparsity(), "a": jg.sparsity()}, opts)
        self.ng = g.numel()

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> _Solution:
        w, lam_x, lam_g = w0.copy(), lam_x0, lam_g0
        for _ in range(self.max_iter):
            h, grad, jg, g = self._qp_data(w, p)
            g = np.asarray(g).ravel()
            sol = self._qp(h=h, g=grad, a=jg, lba=-g, uba=-g, lbx=lbx - w, ubx=ubx - w,
                           lam_x0=lam_x, lam_a0=lam_g)
            stats = self._qp.stats()
            if not stats.get("success", False):
                return _Solution(w, lam_x, lam_g, False, f"QP: {stats.get('return_status', 'failed')}")
            dw = np.asarray(sol["x"]).ravel()
            w = w + dw
            lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_a"]).ravel()
            if np.max(np.abs(dw)) < GN_SQP_TOL:
                break
        return _Solution(w, lam_x, lam_g, True, "ok")


SpeedFn = Callable[[np.ndarray], np.ndarray]


class MPFC:
    """Path-following MPC: ``step(state)`` each sample time, ``set_weights(w)`` any time."""

    def __init__(self, vehicle: VehicleParams, path: ReferencePath, v_des: SpeedFn, weights: Weights,
                 config: MPFCConfig = MPFCConfig()):
        self.vehicle = vehicle
        self.config = config
        self.path = path
        self.v_des = v_des
        self._solver, self._lay, lbx, ubx, self._rk4 = _build(vehicle, config)
        self._lbx, self._ubx = lbx.copy(), ubx.copy()  # own copies: the x_0 entries change every step
        self._ng = self._solver.ng
        self._weights = weights.as_vector()
        self._w: np.ndarray | None = None
        self._lam_x = np.zeros(self._lay.size)
        self._lam_g = np.zeros(self._ng)
        self.gear = 1
        self.tracking_point_m = 0.0

    def set_gear(self, gear: int) -> None:
        """Drive the path forward (+1, v >= 0) or in reverse (-1, v <= 0, the car facing against
        the path's direction of travel); the path parameter s advances in both. Bounds and one
        parameter change, the NLP stays. Call ``reset`` afterwards: the old plan is for the other gear."""
        if gear not in (1, -1):
            raise ValueError(f"gear must be +1 or -1, got {gear!r}")
        self.gear = gear
        iv = self._lay.idx_x[1:, 3]
        self._lbx[iv], self._ubx[iv] = (0.0, V_MAX_MPS) if gear == 1 else (-V_MAX_MPS, 0.0)

    def set_tracking_point(self, offset_m: float) -> None:
        """Make the point ``offset_m`` ahead of the model's reference point follow the path, e.g.
        the rear axle (-l_r) for Reeds-Shepp plans: in reverse the centre's direct sideways
        response to steering opposes its long-term one, the rear axle's does not."""
        self.tracking_point_m = float(offset_m)

    def set_path(self, path: ReferencePath) -> None:
        """Follow another reference from the next step on, e.g. a lane change. The new path must
        share the old one's arc-length parametrization near the current s: the plan is kept."""
        self.path = path

    @property
    def _heading_offset(self) -> float:
        return 0.0 if self.gear == 1 else -np.pi

    @property
    def weights(self) -> np.ndarray:
        return self._weights.copy()

    @property
    def solver_id(self) -> int:
        """Identity of the compiled NLP; unchanged by set_weights()."""
        return id(self._solver)

    def set_weights(self, weights: Weights) -> None:
        """Hot-swap the cost weights: a parameter update of the built NLP."""
        self._weights = weights.as_vector()

    def reset(self, state: np.ndarray, s0: float, init_iterations: int = 20) -> None:
        """Start at path parameter s0: guess the reference driven at the current speed, then iterate
        the OCP at this state until the plan settles (the usual RTI initialization)."""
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

    def _solve(self, w0: np.ndarray, x0: np.ndarray):
        """One solver call from guess w0 at initial state x0; the path is expanded about w0's s."""
        lay = self._lay
        w0 = w0.copy()
        w0[lay.idx_x[0]] = x0
        s_bar = w0[lay.idx_x[:, 6]]
        ps = self.path.sample(s_bar)
        path_p = np.vstack([ps.x, ps.y, ps.psi, ps.kappa, s_bar])
        p = np.concatenate([self._weights, path_p.ravel(order="F"), self.v_des(s_bar[:-1]),
                            [self._heading_offset, self.tracking_point_m]])
        # the measured state enters as fixed bounds on x_0 (overwritten at every call, no copy)
        self._lbx[lay.idx_x[0]] = self._ubx[lay.idx_x[0]] = x0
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
        out[lay.idx_x[:-1].ravel()] = w[lay.idx_x[1:].ravel()]
        out[lay.idx_u[:-1].ravel()] = w[lay.idx_u[1:].ravel()]
        x_last = np.asarray(self._rk4(w[lay.idx_x[-1]], w[lay.idx_u[-1]])).ravel()
        out[lay.idx_x[-1]] = x_last
        return out

    def step(self, state: np.ndarray) -> StepResult:
        """Solve the OCP from ``state`` = (x, y, psi, v, delta, a) and the controller's own s."""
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
