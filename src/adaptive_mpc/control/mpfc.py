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
import daqp
import numpy as np

from adaptive_mpc.codegen import FastFunction
from adaptive_mpc.control.weights import WEIGHT_VECTOR_SIZE, Weights
from adaptive_mpc.errors import StateError
from adaptive_mpc.reference import ReferencePath
from adaptive_mpc.vehicle.models import PRED_INPUTS, PRED_STATES, prediction_dynamics
from adaptive_mpc.vehicle.params import VehicleParams

NX = len(PRED_STATES)
NU = len(PRED_INPUTS)
N_PATH = 5  # x_bar, y_bar, psi_bar, kappa_bar, s_bar per stage
N_RES_X = 4  # residuals of a stage's state: e_x, e_y, e_psi, a_lat
V_S_MAX_MPS = 40.0
V_MAX_MPS = 40.0

SOLVERS = ("rti-gn-daqp", "rti-gn-qrqp", "sqp-gn-qrqp", "fatrop", "ipopt")
DEFAULT_SOLVER = "rti-gn-daqp"
GN_SQP_MAX_ITER = 10
GN_SQP_TOL = 1e-6
DAQP_PRIMAL_TOL = 1e-9
DAQP_FLAGS = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "nonconvex",
              -6: "overdetermined initial active set"}


@dataclass(frozen=True)
class MPFCSettings:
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
        # the shift of a plan by one interval: w[shift_to] = w[shift_from]
        self.shift_to = np.concatenate([self.idx_x[:-1].ravel(), self.idx_u[:-1].ravel()])
        self.shift_from = np.concatenate([self.idx_x[1:].ravel(), self.idx_u[1:].ravel()])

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
def _build(vehicle: VehicleParams, cfg: MPFCSettings):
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
    if cfg.solver in ("ipopt", "fatrop"):
        solver = _CasadiNLP(cfg.solver, w, p_all, r, g, lay)
    elif cfg.solver == "rti-gn-daqp":
        bounded = np.flatnonzero(np.isfinite(lbx) | np.isfinite(ubx))
        solver = _CondensedRTI(w, p_all, r, g, lay, np.setdiff1d(bounded, np.concatenate(
            [lay.idx_u.ravel(), lay.idx_x[0]])))
    else:
        solver = _GaussNewtonSQP(cfg.solver, w, p_all, r, g, lay)
    return solver, lay, lbx, ubx, FastFunction(rk4, compile=False)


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
    active-set solver qrqp, warm-started with the previous active set (multipliers). The QP data
    (H, gradient, gap Jacobian, gaps) are one function, compiled where a C compiler is present.
    """

    def __init__(self, name: str, w, p, r, g, lay: _Layout):
        self.max_iter = 1 if name.startswith("rti-") else GN_SQP_MAX_ITER
        jr = ca.jacobian(r, w)
        jg = ca.jacobian(g, w)
        h = ca.mtimes(jr.T, jr)
        qp_data = ca.Function("mpfc_gn_qp", [w, p], [h, ca.densify(ca.mtimes(jr.T, r)), jg, ca.densify(g)])
        self.codegen = self._qp_data = FastFunction(qp_data)
        opts = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
        conic = ca.conic("mpfc_qp", "qrqp", {"h": h.sparsity(), "a": jg.sparsity()}, opts)
        self._qp = FastFunction(conic, compile=False)
        self._in = {name: i for i, name in enumerate(conic.name_in())}
        self._out = {name: i for i, name in enumerate(conic.name_out())}
        self.ng = g.numel()

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> _Solution:
        w, lam_x, lam_g = w0.copy(), lam_x0, lam_g0
        args, i = self._qp.args, self._in
        for _ in range(self.max_iter):
            h, grad, jg, g = self._qp_data(w, p)
            args[i["h"]][:], args[i["g"]][:], args[i["a"]][:] = h, grad, jg
            np.negative(g, out=args[i["lba"]])
            np.negative(g, out=args[i["uba"]])
            np.subtract(lbx, w, out=args[i["lbx"]])
            np.subtract(ubx, w, out=args[i["ubx"]])
            args[i["lam_x0"]][:], args[i["lam_a0"]][:] = lam_x, lam_g
            res = self._qp()
            stats = self._qp.stats()
            if not stats.get("success", False):
                return _Solution(w, lam_x, lam_g, False, f"QP: {stats.get('return_status', 'failed')}")
            dw = res[self._out["x"]]
            w = w + dw
            lam_x, lam_g = res[self._out["lam_x"]].copy(), res[self._out["lam_a"]].copy()
            if np.max(np.abs(dw)) < GN_SQP_TOL:
                break
        return _Solution(w, lam_x, lam_g, True, "ok")


def _condensed_qp(r, jr, g, jg, lay: _Layout):
    """The condensed QP's Hessian, gradient and the affine map dw = T du + t, as SX expressions.

    With A_k, B_k the gap Jacobians, L_k the state residuals' Jacobian (Q_k = L_k^T L_k) and D_k
    the input residuals' (diagonal) Jacobian: forward, the free response m_{k+1} = A_k m_k + g_k
    and the sensitivities G_{k+1,j} = A_k G_{k,j}, G_{k+1,k} = B_k; backward (Frison and
    Jorgensen 2013), per input block j: W_N = Q_N G_{N,j}, W_k = Q_k G_{k,j} + A_k^T W_{k+1},
    H_ij = B_i^T W_{i+1} (i >= j) + D_j^T D_j on the diagonal, and the gradient
    h_j = B_j^T lambda_{j+1} + D_j^T r_u,j with lambda_N = v_N, lambda_k = v_k + A_k^T lambda_{k+1},
    v_k = L_k^T (r_x,k + L_k m_k). O(N^2 nx^2 nu) operations, half those of forming J_r T and
    J^T J; the smaller code also stays in the instruction cache between MPC steps.
    """
    n = lay.n
    a = [jg[NX * k:NX * (k + 1), lay.idx_x[k].tolist()] for k in range(n)]
    b = [jg[NX * k:NX * (k + 1), lay.idx_u[k].tolist()] for k in range(n)]
    # residuals per stage: N_RES_X of the state (e_x, e_y, e_psi, a_lat), then NU of the inputs;
    # N_RES_X terminal ones
    stride = N_RES_X + NU
    rx = [list(range(stride * k, stride * k + N_RES_X)) for k in range(n + 1)]
    ru = [list(range(stride * k + N_RES_X, stride * (k + 1))) for k in range(n)]
    lx = [jr[rx[k], lay.idx_x[k].tolist()] for k in range(n + 1)]
    du = [jr[ru[k], lay.idx_u[k].tolist()] for k in range(n)]
    if r.numel() != stride * n + N_RES_X or sum(m.nnz() for m in lx + du) != jr.nnz():
        raise ValueError("the residuals are not stage-wise as the condensing assumes")
    q = [ca.mtimes(lk.T, lk) for lk in lx]
    m = [ca.SX(NX, 1)]
    sens: list[dict[int, ca.SX]] = [{}]
    for k in range(n):
        m.append(ca.mtimes(a[k], m[k]) + g[NX * k:NX * (k + 1)])
        nxt = {j: ca.mtimes(a[k], gj) for j, gj in sens[k].items()}
        nxt[k] = b[k]
        sens.append(nxt)
    v = [ca.mtimes(lx[k].T, r[rx[k]] + ca.mtimes(lx[k], m[k])) for k in range(n + 1)]
    grad = [None] * n
    lam = v[n]
    for k in range(n - 1, -1, -1):
        grad[k] = ca.mtimes(b[k].T, lam) + ca.mtimes(du[k].T, r[ru[k]])
        lam = v[k] + ca.mtimes(a[k].T, lam)
    blocks = [[None] * n for _ in range(n)]
    for j in range(n):
        w_k = ca.mtimes(q[n], sens[n][j])
        for i in range(n - 1, j - 1, -1):
            h_ij = ca.mtimes(b[i].T, w_k)
            if i == j:
                h_ij = h_ij + ca.mtimes(du[j].T, du[j])
                h_ij = 0.5 * (h_ij + h_ij.T)  # symmetric to the last bit, as DAQP's factorization expects
            else:
                w_k = ca.mtimes(q[i], sens[i][j]) + ca.mtimes(a[i].T, w_k)
            blocks[i][j], blocks[j][i] = h_ij, h_ij.T
    zero = ca.SX(NX, NU)
    t_rows, t0_rows = [], []
    for k in range(n + 1):
        t_rows.append([sens[k].get(j, zero) for j in range(n)])
        t0_rows.append(m[k])
        if k < n:
            t_rows.append([ca.SX.eye(NU) if j == k else ca.SX(NU, NU) for j in range(n)])
            t0_rows.append(ca.SX(NU, 1))
    return ca.blockcat(blocks), ca.vertcat(*grad), ca.blockcat(t_rows), ca.vertcat(*t0_rows)


def _scatter(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """A dense (C-ordered) array of sparsity ``sp``'s shape and the flat positions of its nonzeros."""
    rows, cols = sp.get_triplet()
    return np.zeros(sp.shape), np.ravel_multi_index((np.array(rows, dtype=int), np.array(cols, dtype=int)), sp.shape)


class _CondensedRTI:
    """Gauss-Newton real-time iteration on the condensed QP, solved by DAQP (Arnström et al. 2022).

    The linearized gaps give dx_{k+1} = A_k dx_k + B_k du_k + g_k with dx_0 = 0 (the guess's x_0
    is the measured state), so the step is affine in the inputs: dw = T du + t. The QP in du
    (nu N unknowns) is min 1/2 ||J du + r_c||^2 with J = J_r T and r_c = r + J_r t, the input
    bounds as simple bounds and the state bounds as rows of T. Its Hessian J^T J is positive
    definite (every input carries a positive weight), as DAQP's dual active-set method needs.
    Building (H, gradient, constraint rows, T, t) is one CasADi function (``_condensed_qp``),
    compiled where a C compiler is present; DAQP solves the dense QP to DAQP_PRIMAL_TOL.
    """

    def __init__(self, w, p, r, g, lay: _Layout, bounded_rows: np.ndarray):
        hess, grad, t_mat, t_vec = _condensed_qp(r, ca.jacobian(r, w), g, ca.jacobian(g, w), lay)
        rows = bounded_rows.tolist()
        # the sparse outputs stay sparse (densified, gcc took 7x longer) and are scattered here
        cond = ca.Function("mpfc_condensed_qp", [w, p], [ca.densify(hess), ca.densify(grad), t_mat[rows, :],
                                                         ca.densify(t_vec[rows]), t_mat, ca.densify(t_vec)])
        self.codegen = self._cond = FastFunction(cond)
        self._a_dense, self._a_at = _scatter(cond.sparsity_out(2))
        self._t_dense, self._t_at = _scatter(cond.sparsity_out(4))
        self._rows = bounded_rows
        self._iu = lay.idx_u.ravel()
        n_u = NU * lay.n
        self._n_u = n_u
        self._upper = np.empty(n_u + len(rows))
        self._lower = np.empty(n_u + len(rows))
        self._sense = np.zeros(n_u + len(rows), dtype=np.intc)
        self.ng = len(rows)
        self.max_iter = 1

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> _Solution:
        h, grad, a, a0, t_mat, t_vec = self._cond(w0, p)
        n_u, rows, iu = self._n_u, self._rows, self._iu
        w_u, w_rows = w0[iu], w0[rows] + a0
        np.subtract(lbx[iu], w_u, out=self._lower[:n_u])
        np.subtract(ubx[iu], w_u, out=self._upper[:n_u])
        np.subtract(lbx[rows], w_rows, out=self._lower[n_u:])
        np.subtract(ubx[rows], w_rows, out=self._upper[n_u:])
        # into a flat view of the dense array: the .flat iterator's assignment is ~8x slower
        self._a_dense.reshape(-1)[self._a_at] = a
        du, _, flag, _ = daqp.solve(h.reshape(n_u, n_u), grad, self._a_dense, self._upper, self._lower,
                                    self._sense, primal_tol=DAQP_PRIMAL_TOL)
        if flag < 1:
            return _Solution(w0, lam_x0, lam_g0, False, f"QP: DAQP exit flag {flag} ({DAQP_FLAGS.get(flag, '?')})")
        self._t_dense.reshape(-1)[self._t_at] = t_mat
        # DAQP starts from an empty active set, so no multipliers are kept for the next step
        return _Solution(w0 + self._t_dense @ du + t_vec, lam_x0, lam_g0, True, "ok")


SpeedFn = Callable[[np.ndarray], np.ndarray]


class MPFC:
    """Path-following MPC: ``step(state)`` each sample time, ``set_weights(w)`` any time.

    ``path`` may be None when the reference comes with the episode (a world's ``reset`` sets it):
    the NLP does not depend on it, only its parameters do.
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
    def codegen_status(self) -> str:
        """How the QP data are evaluated: compiled (the library), or interpreted and why."""
        fast = getattr(self._solver, "codegen", None)
        return fast.status if fast is not None else f"{self.config.solver}: CasADi's own NLP functions"

    def wait_compiled(self, timeout_s: float = 600.0) -> str:
        """Block until the background compilation of the QP data has ended (for benchmarks); the status."""
        fast = getattr(self._solver, "codegen", None)
        return fast.wait(timeout_s) if fast is not None else self.codegen_status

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

    def _solve(self, w0: np.ndarray, x0: np.ndarray):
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
