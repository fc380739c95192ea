"""The runtime scheduler driving a controller the project did not write.

A plain CasADi path-following MPC on the kinematic bicycle (its own model, cost, solver and plant,
nothing of ``adaptive_mpc.control``) drives one lap of the urban loop twice: once with the weights
the scheduler picks by situation from the shipped urban table, handed over by a weights callback,
and once with the table's best single row held (the one whose whole-lap score by the table is
best). Both are scored as ``adaptive-mpc run`` scores a leg: per situation the RMS speed error
(J1), lateral error (J2) and acceleration (J3) over its steps, on the scale of the situation's
front in the table (0 = its ideal, 1 = its nadir), weighted by time share.

    python examples/foreign_mpc.py [--seconds S]

The controller's cost has the terms the project's weights name (``q_xy`` lateral error, ``q_psi``
heading error, ``q_a`` lateral acceleration, ``r_a``, ``r_omega``, ``r_v``; ``p_*`` on the last
step); the scheduler's ``Decision`` carries them by name.
"""

from __future__ import annotations

import argparse
import math
import time

import casadi as ca
import numpy as np

from adaptive_mpc import Scheduler, StepContext, UrbanWorld, leg_score, load_scenario

DT = 0.1  # the MPC's sample time [s]
N = 20  # horizon steps
SUBSTEPS = 10  # plant steps per MPC step
WHEELBASE = 2.8  # [m]
DELTA_MAX, RATE_MAX, A_MIN, A_MAX = 0.5, 0.5, -6.0, 3.0  # [rad], [rad/s], [m/s^2]


def bicycle(x, u):
    """Kinematic bicycle at the rear axle: state (x, y, psi, v, delta), inputs (a, delta rate)."""
    return ca.vertcat(x[3] * ca.cos(x[2]), x[3] * ca.sin(x[2]), x[3] * ca.tan(x[4]) / WHEELBASE, u[0], u[1])


class PathFollowingMPC:
    """min sum_k q_xy e_lat^2 + q_psi e_psi^2 + q_a a_lat^2 + r_a a^2 + r_omega ddelta^2
    + r_v (v - v_des)^2 (+ the p_* terms on the last state), the errors taken against the path's
    tangent at the points the planned progress reaches; multiple shooting (RK4), IPOPT, warm-started."""

    WEIGHTS = ("q_xy", "q_psi", "q_a", "r_a", "r_omega", "r_v", "p_xy", "p_psi", "p_a")

    def __init__(self):
        X, U = ca.SX.sym("X", 5, N + 1), ca.SX.sym("U", 2, N)
        x0, ref, wv = ca.SX.sym("x0", 5), ca.SX.sym("ref", 4, N + 1), ca.SX.sym("w", len(self.WEIGHTS))
        w = dict(zip(self.WEIGHTS, ca.vertsplit(wv), strict=True))
        cost, gaps = 0, [X[:, 0] - x0]
        for k in range(N + 1):
            xk, r = X[:, k], ref[:, k]
            e_lat = -ca.sin(r[2]) * (xk[0] - r[0]) + ca.cos(r[2]) * (xk[1] - r[1])
            e_psi = ca.atan2(ca.sin(xk[2] - r[2]), ca.cos(xk[2] - r[2]))
            a_lat = xk[3] ** 2 * ca.tan(xk[4]) / WHEELBASE
            if k == N:
                cost += w["p_xy"] * e_lat ** 2 + w["p_psi"] * e_psi ** 2 + w["p_a"] * a_lat ** 2
                break
            uk = U[:, k]
            cost += DT * (w["q_xy"] * e_lat ** 2 + w["q_psi"] * e_psi ** 2 + w["q_a"] * a_lat ** 2
                          + w["r_a"] * uk[0] ** 2 + w["r_omega"] * uk[1] ** 2 + w["r_v"] * (xk[3] - r[3]) ** 2)
            k1 = bicycle(xk, uk)
            k2 = bicycle(xk + DT / 2 * k1, uk)
            k3 = bicycle(xk + DT / 2 * k2, uk)
            k4 = bicycle(xk + DT * k3, uk)
            gaps.append(xk + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4) - X[:, k + 1])
        z = ca.vertcat(ca.vec(X), ca.vec(U))
        nlp = {"x": z, "p": ca.vertcat(x0, ca.vec(ref), wv), "f": cost, "g": ca.vertcat(*gaps)}
        self.solver = ca.nlpsol("mpc", "ipopt", nlp, {"print_time": False, "error_on_fail": False,
                                                      "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 100}})
        nx = 5 * (N + 1)
        lb, ub = np.full(z.shape[0], -np.inf), np.full(z.shape[0], np.inf)
        lb[4:nx:5], ub[4:nx:5] = -DELTA_MAX, DELTA_MAX  # steering angle
        lb[nx::2], ub[nx::2] = A_MIN, A_MAX  # acceleration
        lb[nx + 1::2], ub[nx + 1::2] = -RATE_MAX, RATE_MAX  # steering rate
        self.lbx, self.ubx, self.nx = lb, ub, nx
        self.weights = np.ones(len(self.WEIGHTS))
        self._guess = None

    def set_weights(self, named: dict[str, float]) -> None:
        """The weights callback: the scheduler's named weights, in this controller's order."""
        self.weights = np.array([named[n] for n in self.WEIGHTS], dtype=float)

    def step(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """The first input of the plan from state ``x`` along ``ref``, warm-started from the last plan."""
        if self._guess is None:
            self._guess = np.concatenate([np.tile(x, N + 1), np.zeros(2 * N)])
        sol = self.solver(x0=self._guess, p=np.concatenate([x, ref.ravel(order="F"), self.weights]),
                          lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        z = np.asarray(sol["x"]).ravel()
        X, U = z[:self.nx].reshape(N + 1, 5), z[self.nx:].reshape(N, 2)
        self._guess = np.concatenate([np.vstack([X[1:], X[-1:]]).ravel(), np.vstack([U[1:], U[-1:]]).ravel()])
        return U[0]


def drive(seconds: float, fixed_row: int | None = None) -> dict:
    """One run, the weights by situation from the shipped urban table through the weights callback
    (``fixed_row``: that row in every situation, i.e. held throughout). Returns the situations'
    time shares and objectives, the largest lateral error, the number of weight updates."""
    world = UrbanWorld(load_scenario("urban")[0])  # only the map: the lane centre and the speed plan
    lane, speed = world.lane, world.speed
    mpc = PathFollowingMPC()
    updates = []

    def on_weights(named: dict[str, float]) -> None:  # the scheduler's hand-over to this controller
        updates.append(named)
        mpc.set_weights(named)

    choices = None if fixed_row is None else {"urban": dict.fromkeys(("curve", "straight", "straight_slow"),
                                                                     fixed_row)}
    scheduler = Scheduler.from_files(on_weights=on_weights, choices=choices)  # the shipped tables and policy
    scheduler.use("urban")
    xs, us = ca.MX.sym("x", 5), ca.MX.sym("u", 2)
    f = ca.Function("f", [xs, us], [bicycle(xs, us)])
    h = DT / SUBSTEPS
    p0 = lane.sample(0.0)
    x = np.array([float(p0.x), float(p0.y), float(p0.psi), float(speed(0.0)), 0.0])
    s, log, t0, switches = 0.0, [], time.perf_counter(), 0
    for k in range(int(round(seconds / DT))):
        p = lane.sample(s)
        e_lat = -math.sin(float(p.psi)) * (x[0] - float(p.x)) + math.cos(float(p.psi)) * (x[1] - float(p.y))
        ahead = max(float(x[3]), 1.0) * N * DT  # one horizon's distance
        ctx = StepContext(k=k, t_s=k * DT, v_mps=float(x[3]), v_des_mps=float(speed(s)), e_lat_m=e_lat,
                          signals={"curvature_preview_max_per_m": lane.max_abs_curvature(s, s + ahead),
                                   "speed_limit_kmh": 3.6 * float(speed.limit(s))})
        decision = scheduler.update(ctx)  # the weights in force arrive through on_weights
        switches += decision.switched and k > 0
        s_ref = s + np.cumsum(np.r_[0.0, np.full(N, max(float(x[3]), 1.0) * DT)])
        r = lane.sample(s_ref)
        ref = np.vstack([r.x, r.y, np.unwrap(np.r_[x[2], r.psi])[1:], speed(s_ref)])
        u = mpc.step(x, ref)
        v0 = x[3]
        for _ in range(SUBSTEPS):  # the plant: the same bicycle, integrated finer
            k1 = np.asarray(f(x, u)).ravel()
            k2 = np.asarray(f(x + h / 2 * k1, u)).ravel()
            k3 = np.asarray(f(x + h / 2 * k2, u)).ravel()
            k4 = np.asarray(f(x + h * k3, u)).ravel()
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        a_lat = x[3] ** 2 * math.tan(x[4]) / WHEELBASE
        log.append((decision.situation, float(speed(s)) - x[3], e_lat, math.hypot(a_lat, (x[3] - v0) / DT)))
        s = float(lane.project(x[0], x[1], s)[0])
    measured = {}
    for name in sorted({row[0] for row in log}):
        mine = np.array([row[1:] for row in log if row[0] == name])
        measured[name] = (len(mine) / len(log), np.sqrt(np.mean(mine ** 2, axis=0)))
    return {"measured": measured, "score": leg_score(scheduler.tables["urban"], scheduler.policy.for_world("urban"),
                                                      measured),
            "e_lat_max_m": max(abs(row[2]) for row in log), "s_m": s, "steps": len(log), "switches": switches,
            "weight_updates": len(updates), "wall_s": time.perf_counter() - t0}


def best_fixed_row() -> int:
    """The row of the shipped urban table with the best whole-lap score by the table's own numbers."""
    scheduler = Scheduler.from_files()
    table, world = scheduler.tables["urban"], scheduler.policy.for_world("urban")
    scores = [leg_score(table, world, {n: (sit.time_share, [sit.objectives[j] for j in table.objective_names])
                                       for n, sit in row.situations.items() if sit.objectives is not None})
              for row in table.rows]
    return int(np.argmin(scores))


def main(seconds: float = 84.0) -> dict:
    row = best_fixed_row()
    runs = {"scheduled": drive(seconds), f"row {row} held": drive(seconds, row)}
    for name, r in runs.items():
        print(f"{name:>14}: score {r['score']:.4f} (0 = each situation's ideal, 1 = its nadir; lower is better), "
              f"max |e_lat| {r['e_lat_max_m']:.2f} m, {r['switches']} situation changes, {r['weight_updates']} weight "
              f"updates, {r['steps']} steps in "
              f"{r['wall_s']:.1f} s")
    return runs


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=84.0, help="simulated seconds (a lap is about 84)")
    main(ap.parse_args().seconds)
