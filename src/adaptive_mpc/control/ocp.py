"""The MPFC's optimal control problem (paper eqs. 7-8) as least squares with gaps.

Multiple shooting over N intervals of the kinematic prediction model (RK4); the path parameter s
is a state driven by the virtual input v_s >= 0. The cost is

    sum_k Ts (||e_k, a_lat,k||^2_Q + ||u_k, v_s,k - v_s,des,k||^2_R) + ||e_N, a_lat,N||^2_P

with e = (x - x_r(s), y - y_r(s), psi - psi_r(s)). Weights, the desired path speed per stage and
the path data are parameters, so a new weighting or reference never changes the expressions. The
path enters as a second-order expansion of p(s) about the warm-start guess s_bar_k of each stage,
so the problem never needs the whole map.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from adaptive_mpc.control.weights import WEIGHT_VECTOR_SIZE
from adaptive_mpc.vehicle.models import PRED_INPUTS, PRED_STATES, prediction_dynamics
from adaptive_mpc.vehicle.params import VehicleParams

NX = len(PRED_STATES)
NU = len(PRED_INPUTS)
N_PATH = 5  # x_bar, y_bar, psi_bar, kappa_bar, s_bar per stage
N_RES_X = 4  # residuals of a stage's state: e_x, e_y, e_psi, a_lat
V_S_MAX_MPS = 40.0
V_MAX_MPS = 40.0


@dataclass
class Layout:
    """Where each stage's state and input sit in the decision vector w."""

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


@dataclass(frozen=True)
class OCP:
    """min_w 1/2 ||r(w, p)||^2 s.t. g(w, p) = 0, lbx <= w <= ubx, as CasADi expressions.

    ``p`` = [weights, path data per stage (N_PATH x (n+1), column-major), v_s,des per interval,
    heading offset, tracking point]; ``g`` = F(x_k, u_k) - x_{k+1}, the gaps of the shooting; the
    bounds leave x_0 free (the measured state fixes it at each call).
    """

    w: ca.SX
    p: ca.SX
    r: ca.SX
    g: ca.SX
    layout: Layout
    lbx: np.ndarray
    ubx: np.ndarray
    rk4: ca.Function  # one interval of the prediction model: (x_k, u_k) -> x_{k+1}


def _path_expansion(s, path_p):
    """x_r, y_r, psi_r of the arc through (x_bar, y_bar) at s_bar with curvature kappa_bar, to 2nd order."""
    xb, yb, pb, kb, sb = path_p[0], path_p[1], path_p[2], path_p[3], path_p[4]
    ds = s - sb
    c, sn = ca.cos(pb), ca.sin(pb)
    return xb + c * ds - 0.5 * kb * sn * ds**2, yb + sn * ds + 0.5 * kb * c * ds**2, pb + kb * ds


def least_squares_ocp(vehicle: VehicleParams, horizon_steps: int, sample_time_s: float) -> OCP:
    """The OCP of ``vehicle`` over ``horizon_steps`` intervals of ``sample_time_s`` seconds."""
    n, ts = horizon_steps, sample_time_s
    f = prediction_dynamics(vehicle)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    k1, _ = f(xs, us)
    k2, _ = f(xs + ts / 2 * k1, us)
    k3, _ = f(xs + ts / 2 * k2, us)
    k4, _ = f(xs + ts * k3, us)
    rk4 = ca.Function("rk4", [xs, us], [xs + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

    lay = Layout(n)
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
    lbx, ubx = _bounds(vehicle, lay)
    return OCP(w, p_all, r, g, lay, lbx, ubx, rk4)


def _bounds(vehicle: VehicleParams, lay: Layout) -> tuple[np.ndarray, np.ndarray]:
    """The inputs' and the predicted states' bounds (x_0 free: the measured state fixes it)."""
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
    return lbx, ubx
