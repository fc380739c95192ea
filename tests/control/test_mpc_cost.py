"""The MPFC's cost (paper eq. 7) evaluated on a hand-chosen plan, against the sum written out here:

    C = sum_{k<N} Ts (q_x e_x^2 + q_y e_y^2 + q_psi e_psi^2 + q_a a_lat^2
                      + r_a a_target^2 + r_omega omega^2 + r_v (v_s - v_s,des,k)^2)
        + p_x e_x,N^2 + p_y e_y,N^2 + p_psi e_psi,N^2 + p_a a_lat,N^2

(the integral over the horizon by the rectangle rule on the N intervals of Ts). The OCP exposes it
as 1/2 ||r(w, p)||^2, what every solver minimizes; the test evaluates that expression numerically.
"""

import casadi as ca
import numpy as np
import pytest

from adaptive_mpc.control.ocp import N_PATH, least_squares_ocp
from adaptive_mpc.control.weights import WEIGHT_VECTOR_SIZE, Weights, theta_to_weights
from adaptive_mpc.vehicle.params import VehicleParams

VEHICLE = VehicleParams()
N = 2
TS = 0.2

# the plan, node by node: state (x, y, psi, v, delta, a, s) and the path data (x_bar, y_bar, psi_bar,
# kappa_bar, s_bar) with s_bar = s, as the MPFC expands the path about its guess: the reference is then
# (x_bar, y_bar, psi_bar) and the errors are e = (x - x_bar, y - y_bar, psi - psi_bar)
STATES = np.array([
    [1.0, 2.0, 0.35, 10.0, 0.04, 0.5, 3.0],
    [3.1, 2.4, 0.20, 8.0, -0.03, -0.2, 5.0],
    [5.0, 3.0, 0.15, 6.0, 0.02, 0.1, 7.0],   # terminal node
])
PATH = np.array([
    [0.7, 2.2, 0.30, 0.05, 3.0],
    [3.5, 2.3, 0.40, -0.02, 5.0],
    [4.4, 3.8, 0.45, 0.01, 7.0],
])
# the errors this plan has, written out: e_x, e_y, e_psi per node
E = np.array([
    [0.3, -0.2, 0.05],
    [-0.4, 0.1, -0.2],
    [0.6, -0.8, -0.3],
])
INPUTS = np.array([  # (a_target, steering-wheel rate, v_s) per interval
    [1.5, -0.7, 9.0],
    [-2.0, 0.4, 7.5],
])
V_S_DES = np.array([11.0, 7.0])  # v_s - v_s,des = -2.0, 0.5


def a_lat(v: float, delta: float) -> float:
    """Lateral acceleration of the kinematic single-track model, written out: v * yaw rate with
    yaw rate = v cos(beta) tan(delta) / L and beta = atan(l_r tan(delta) / L)."""
    wheelbase = VEHICLE.l_f_m + VEHICLE.l_r_m
    beta = np.arctan(VEHICLE.l_r_m * np.tan(delta) / wheelbase)
    return v * v * np.cos(beta) * np.tan(delta) / wheelbase


A_LAT = np.array([a_lat(v, d) for v, d in zip(STATES[:, 3], STATES[:, 4], strict=True)])


def hand_cost(wt: Weights, e: np.ndarray = E) -> float:
    """The paper's cost of the plan above, term by term (``e``: the errors e_x, e_y, e_psi per node)."""
    stage = 0.0
    for k in range(N):
        ex, ey, epsi = e[k]
        a_t, om, vs = INPUTS[k]
        stage += TS * (wt.q_xy * ex**2 + wt.q_xy * ey**2 + wt.q_psi * epsi**2 + wt.q_a * A_LAT[k]**2
                       + wt.r_a * a_t**2 + wt.r_omega * om**2 + wt.r_v * (vs - V_S_DES[k])**2)
    ex, ey, epsi = e[N]
    terminal = wt.p_xy * ex**2 + wt.p_xy * ey**2 + wt.p_psi * epsi**2 + wt.p_a * A_LAT[N]**2
    return stage + terminal


@pytest.fixture(scope="module")
def ocp():
    return least_squares_ocp(VEHICLE, N, TS)


@pytest.fixture(scope="module")
def cost_fn(ocp):
    """(w, p) -> (1/2 ||r||^2, its gradient in the nine weights)."""
    cost = 0.5 * ca.dot(ocp.r, ocp.r)
    return ca.Function("cost", [ocp.w, ocp.p], [cost, ca.gradient(cost, ocp.p[:WEIGHT_VECTOR_SIZE])])


def plan(ocp, states=STATES, inputs=INPUTS) -> np.ndarray:
    w = np.zeros(ocp.layout.size)
    for k in range(N + 1):
        w[ocp.layout.idx_x[k]] = states[k]
    for k in range(N):
        w[ocp.layout.idx_u[k]] = inputs[k]
    return w


def params(weights: Weights, path=PATH, heading_offset=0.0, tracking_point=0.0) -> np.ndarray:
    # [weights (as_vector, what the MPFC writes), path data per stage column-major, v_s,des, heading, tracking]
    p = np.concatenate([weights.as_vector(), np.asarray(path).ravel(), V_S_DES, [heading_offset, tracking_point]])
    assert p.size == WEIGHT_VECTOR_SIZE + N_PATH * (N + 1) + N + 2
    return p


# every weight a different power of ten, and the terminal ones different from the stage ones: a weight
# on the wrong term, a stage weight at the terminal node or the reverse changes the cost by orders
DISTINCT = Weights(q_xy=1.0, q_psi=10.0, q_a=100.0, r_a=1e3, r_omega=0.1, r_v=0.01,
                   p_xy=1e-3, p_psi=1e4, p_a=1e-4)


def test_the_plans_errors_are_what_the_table_says():
    assert np.allclose(STATES[:, :3] - PATH[:, :3], E)
    assert np.all(np.abs(A_LAT) > 0.1)  # every node's lateral acceleration enters
    assert len(set(np.round(A_LAT, 6))) == N + 1


def test_the_cost_is_the_papers_sum_of_stage_and_terminal_terms(ocp, cost_fn):
    c, _ = cost_fn(plan(ocp), params(DISTINCT))
    assert float(c) == pytest.approx(hand_cost(DISTINCT), rel=1e-10)


@pytest.mark.parametrize("name, expected", [
    # d C / d weight: what each weight multiplies, by hand from the plan
    ("q_xy", TS * ((0.3**2 + 0.2**2) + (0.4**2 + 0.1**2))),
    ("q_psi", TS * (0.05**2 + 0.2**2)),
    ("q_a", TS * (A_LAT[0] ** 2 + A_LAT[1] ** 2)),
    ("r_a", TS * (1.5**2 + 2.0**2)),
    ("r_omega", TS * (0.7**2 + 0.4**2)),
    ("r_v", TS * (2.0**2 + 0.5**2)),
    ("p_xy", 0.6**2 + 0.8**2),  # terminal: no Ts
    ("p_psi", 0.3**2),
    ("p_a", A_LAT[2] ** 2),
])
def test_each_weight_multiplies_its_own_squared_term(ocp, cost_fn, name, expected):
    _, grad = cost_fn(plan(ocp), params(DISTINCT))
    grad = dict(zip(DISTINCT.as_dict(), np.asarray(grad).ravel(), strict=True))
    assert grad[name] == pytest.approx(expected, rel=1e-10)


def test_the_cost_is_linear_in_the_weights_and_quadratic_in_the_errors(ocp, cost_fn):
    c1, _ = cost_fn(plan(ocp), params(DISTINCT))
    c10, _ = cost_fn(plan(ocp), params(Weights.from_vector(10 * DISTINCT.as_vector())))
    assert float(c10) == pytest.approx(10 * float(c1), rel=1e-10)
    # double every error, every input deviation and every lateral acceleration (v scaled by sqrt 2)
    states = STATES.copy()
    states[:, :3] = PATH[:, :3] + 2 * E
    states[:, 3] *= np.sqrt(2.0)
    inputs = INPUTS.copy()
    inputs[:, :2] *= 2
    inputs[:, 2] = V_S_DES + 2 * (INPUTS[:, 2] - V_S_DES)
    c2, _ = cost_fn(plan(ocp, states, inputs), params(DISTINCT))
    assert float(c2) == pytest.approx(4 * float(c1), rel=1e-10)


def test_a_plan_on_the_path_at_the_desired_speed_without_inputs_costs_nothing(ocp, cost_fn):
    states = STATES.copy()
    states[:, :3] = PATH[:, :3]
    states[:, 4] = 0.0  # straight wheels: no lateral acceleration
    inputs = np.column_stack([np.zeros(N), np.zeros(N), V_S_DES])
    c, _ = cost_fn(plan(ocp, states, inputs), params(DISTINCT))
    assert float(c) == pytest.approx(0.0, abs=1e-18)


def test_the_terminal_node_carries_no_ts_and_only_p(ocp, cost_fn):
    # errors at the terminal node only: the cost is exactly the terminal term with P
    states = STATES.copy()
    states[:N, :3] = PATH[:N, :3]
    states[:N, 4] = 0.0
    inputs = np.column_stack([np.zeros(N), np.zeros(N), V_S_DES])
    c, _ = cost_fn(plan(ocp, states, inputs), params(DISTINCT))
    expected = 1e-3 * (0.6**2 + 0.8**2) + 1e4 * 0.3**2 + 1e-4 * A_LAT[2] ** 2
    assert float(c) == pytest.approx(expected, rel=1e-10)
    # and errors at the stages only: Ts times the stage terms with Q and R
    states = STATES.copy()
    states[N, :3], states[N, 4] = PATH[N, :3], 0.0
    c, _ = cost_fn(plan(ocp, states), params(DISTINCT))
    wt = DISTINCT
    expected = TS * sum(wt.q_xy * (E[k, 0] ** 2 + E[k, 1] ** 2) + wt.q_psi * E[k, 2] ** 2 + wt.q_a * A_LAT[k] ** 2
                        + wt.r_a * INPUTS[k, 0] ** 2 + wt.r_omega * INPUTS[k, 1] ** 2
                        + wt.r_v * (INPUTS[k, 2] - V_S_DES[k]) ** 2 for k in range(N))
    assert float(c) == pytest.approx(expected, rel=1e-10)


def test_theta_sets_the_weights_by_the_papers_exponents(ocp, cost_fn):
    # q_x = q_y = p_x = p_y = 10^t1, q_a = p_a = 10^t2, r_a = 10^t3, r_omega = 10^t4, r_v = 10^t5,
    # q_psi = p_psi fixed (1): every exponent different, so a weight from the wrong entry shows
    theta = (1.0, -1.0, 2.0, -2.0, 3.0)
    wt = theta_to_weights(theta)
    assert wt.as_dict() == pytest.approx({
        "q_xy": 10.0, "q_psi": 1.0, "q_a": 0.1, "r_a": 100.0, "r_omega": 0.01, "r_v": 1000.0,
        "p_xy": 10.0, "p_psi": 1.0, "p_a": 0.1})
    c, _ = cost_fn(plan(ocp), params(wt))
    by_hand = (TS * ((10.0 * (0.3**2 + 0.2**2) + 1.0 * 0.05**2 + 0.1 * A_LAT[0] ** 2
                      + 100.0 * 1.5**2 + 0.01 * 0.7**2 + 1000.0 * 2.0**2)
                     + (10.0 * (0.4**2 + 0.1**2) + 1.0 * 0.2**2 + 0.1 * A_LAT[1] ** 2
                        + 100.0 * 2.0**2 + 0.01 * 0.4**2 + 1000.0 * 0.5**2))
               + 10.0 * (0.6**2 + 0.8**2) + 1.0 * 0.3**2 + 0.1 * A_LAT[2] ** 2)
    assert float(c) == pytest.approx(by_hand, rel=1e-10)


def test_the_tracking_point_and_the_heading_offset_enter_the_errors(ocp, cost_fn):
    # the point that follows the path sits d = 0.5 m ahead along the heading: e_x + d cos(psi),
    # e_y + d sin(psi); a heading offset h (reverse driving: -pi) gives e_psi = psi - psi_r - h
    d, h = 0.5, -0.1
    psi = STATES[:, 2]
    e = np.column_stack([E[:, 0] + d * np.cos(psi), E[:, 1] + d * np.sin(psi), E[:, 2] - h])
    c, _ = cost_fn(plan(ocp), params(DISTINCT, heading_offset=h, tracking_point=d))
    assert float(c) == pytest.approx(hand_cost(DISTINCT, e), rel=1e-10)


def test_off_the_expansion_point_the_reference_follows_the_arc_to_second_order(ocp, cost_fn):
    # the path about s_bar: x_r = x_bar + cos(psi_bar) ds - kappa sin(psi_bar) ds^2 / 2,
    # y_r = y_bar + sin(psi_bar) ds + kappa cos(psi_bar) ds^2 / 2, psi_r = psi_bar + kappa ds (ds = s - s_bar)
    s = STATES[:, 6]
    path = np.array([
        [0.0, 0.0, 0.0, 0.5, s[0] - 1.0],        # ds = 1, heading 0: (1, 0.25), psi_r 0.5
        [0.0, 0.0, np.pi / 2, 0.2, s[1] - 2.0],  # ds = 2, heading pi/2: (-0.4, 2), psi_r pi/2 + 0.4
        [1.0, 1.0, 0.0, -0.4, s[2] + 0.5],       # ds = -0.5: (0.5, 0.95), psi_r 0.2
    ])
    ref = np.array([[1.0, 0.25, 0.5], [-0.4, 2.0, np.pi / 2 + 0.4], [0.5, 0.95, 0.2]])
    c, _ = cost_fn(plan(ocp), params(DISTINCT, path=path))
    assert float(c) == pytest.approx(hand_cost(DISTINCT, STATES[:, :3] - ref), rel=1e-10)
