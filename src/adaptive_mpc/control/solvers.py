"""The MPFC's solvers: one call of ``solver(w0, p, lbx, ubx, lam_x0, lam_g0)`` from the warm start.

``rti-gn-daqp`` (the default) condenses the Gauss-Newton QP and solves it with DAQP, one QP per
sample (the real-time iteration); ``rti-gn-qrqp`` and ``sqp-gn-qrqp`` solve the sparse QP with
CasADi's qrqp once or to convergence; ``fatrop`` and ``ipopt`` solve the full NLP. Each returns a
``Solution``; a failure is a ``Solution`` with ``ok`` False, never an exception.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import daqp
import numpy as np

from adaptive_mpc.codegen import FastFunction
from adaptive_mpc.control.ocp import N_RES_X, NU, NX, OCP, Layout

SOLVERS = ("rti-gn-daqp", "rti-gn-qrqp", "sqp-gn-qrqp", "fatrop", "ipopt")
DEFAULT_SOLVER = "rti-gn-daqp"
GN_SQP_MAX_ITER = 10
GN_SQP_TOL = 1e-6
DAQP_PRIMAL_TOL = 1e-9
DAQP_FLAGS = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "nonconvex",
              -6: "overdetermined initial active set"}


def make_solver(name: str, ocp: OCP):
    """The solver ``name`` (one of ``SOLVERS``) of ``ocp``; its ``ng`` is the number of its multipliers
    of constraints, its ``codegen`` (where it has one) the compiled function of its QP data."""
    if name in ("ipopt", "fatrop"):
        return _CasadiNLP(name, ocp)
    if name == "rti-gn-daqp":
        lay = ocp.layout
        bounded = np.flatnonzero(np.isfinite(ocp.lbx) | np.isfinite(ocp.ubx))
        return _CondensedRTI(ocp, np.setdiff1d(bounded, np.concatenate([lay.idx_u.ravel(), lay.idx_x[0]])))
    return _GaussNewtonSQP(name, ocp)


@dataclass
class Solution:
    """A solver call's plan w, the multipliers to warm-start the next call with, and its verdict."""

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

    def __init__(self, name: str, ocp: OCP):
        w, p, r, g, lay = ocp.w, ocp.p, ocp.r, ocp.g, ocp.layout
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

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> Solution:
        x0 = lbx[self._ix0]
        lbx, ubx = lbx.copy(), ubx.copy()
        lbx[self._ix0], ubx[self._ix0] = -np.inf, np.inf
        sol = self._solver(x0=w0, p=np.concatenate([p, x0]), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0,
                           lam_x0=lam_x0, lam_g0=lam_g0)
        stats = self._solver.stats()
        return Solution(np.asarray(sol["x"]).ravel(), np.asarray(sol["lam_x"]).ravel(),
                        np.asarray(sol["lam_g"]).ravel(), bool(stats.get("success", False)),
                        str(stats.get("return_status", "unknown")))


class _GaussNewtonSQP:
    """SQP with the Gauss-Newton Hessian J_r^T J_r (always PSD), full steps.

    ``rti-*``: one QP per sample, the real-time iteration of Diehl et al. (2005) from the shifted
    solution; ``sqp-*``: iterate to ||dw||_inf < GN_SQP_TOL. The sparse QP goes to CasADi's
    active-set solver qrqp, warm-started with the previous active set (multipliers). The QP data
    (H, gradient, gap Jacobian, gaps) are one function, compiled where a C compiler is present.
    """

    def __init__(self, name: str, ocp: OCP):
        w, p, r, g = ocp.w, ocp.p, ocp.r, ocp.g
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

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> Solution:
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
                return Solution(w, lam_x, lam_g, False, f"QP: {stats.get('return_status', 'failed')}")
            dw = res[self._out["x"]]
            w = w + dw
            lam_x, lam_g = res[self._out["lam_x"]].copy(), res[self._out["lam_a"]].copy()
            if np.max(np.abs(dw)) < GN_SQP_TOL:
                break
        return Solution(w, lam_x, lam_g, True, "ok")


def _condensed_qp(r, jr, g, jg, lay: Layout):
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

    def __init__(self, ocp: OCP, bounded_rows: np.ndarray):
        w, p, r, g, lay = ocp.w, ocp.p, ocp.r, ocp.g, ocp.layout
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

    def __call__(self, w0, p, lbx, ubx, lam_x0, lam_g0) -> Solution:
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
            return Solution(w0, lam_x0, lam_g0, False, f"QP: DAQP exit flag {flag} ({DAQP_FLAGS.get(flag, '?')})")
        self._t_dense.reshape(-1)[self._t_at] = t_mat
        # DAQP starts from an empty active set, so no multipliers are kept for the next step
        return Solution(w0 + self._t_dense @ du + t_vec, lam_x0, lam_g0, True, "ok")
