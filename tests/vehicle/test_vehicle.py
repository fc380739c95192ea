import numpy as np
import pytest

from adaptive_mpc.vehicle.models import plant_dynamics, prediction_dynamics
from adaptive_mpc.vehicle.params import BMW_320I
from adaptive_mpc.vehicle.plant import Plant, straight_driving_state

DT = 0.01


def _drive(plant: Plant, u_fn, seconds: float):
    xs, accs = [], []
    for _ in range(int(round(seconds / (DT * plant.steps_per_interval)))):
        x, a = plant.advance(u_fn(plant.state))
        xs.append(x)
        accs.append(a)
    return np.vstack(xs), np.vstack(accs)


@pytest.mark.parametrize("v_mps, delta_rad", [(8.0, 0.12), (13.9, 0.04), (20.0, 0.02)])
def test_steady_cornering_lateral_acceleration_is_v2_over_r(v_mps, delta_rad):
    plant = Plant(BMW_320I, DT, 10, straight_driving_state(0, 0, 0, v_mps))
    plant.state[6] = delta_rad  # steering held: no steering-wheel rate
    # hold the speed against cornering drag with a proportional speed controller
    xs, accs = _drive(plant, lambda x: np.array([2.0 * (v_mps - x[3]) + 0.3, 0.0]), 25.0)
    tail = slice(-500, None)  # the last 5 s are steady
    v = xs[tail, 3]
    yaw_rate = xs[tail, 5]
    radius = v / yaw_rate
    a_lat = accs[tail, 1]
    assert np.ptp(v) < 0.05 and np.ptp(yaw_rate) < 1e-3, "not in steady state"
    assert np.allclose(a_lat, v**2 / radius, rtol=0.01)
    # at these lateral accelerations the neutral-steer car turns on about the Ackermann radius
    assert np.mean(radius) == pytest.approx(BMW_320I.wheelbase_m / np.tan(delta_rad), rel=0.1)


def test_straight_line_acceleration_follows_the_actuator_lag():
    a_cmd = 2.0
    plant = Plant(BMW_320I, DT, 10, straight_driving_state(0, 0, 0, 10.0))
    xs, accs = _drive(plant, lambda x: np.array([a_cmd, 0.0]), 2.0)
    t = DT * np.arange(1, len(xs) + 1)
    tau = BMW_320I.accel_time_constant_s
    expected = a_cmd * (1 - np.exp(-t / tau))
    assert np.max(np.abs(xs[:, 7] - expected)) < 1e-3  # RK4 at 10 ms on a 0.3 s lag
    assert np.allclose(accs[:, 0], xs[:, 7], atol=1e-6)  # no slip, no steering: v_dot = a
    v_expected = 10 + a_cmd * (t - tau * (1 - np.exp(-t / tau)))
    assert np.max(np.abs(xs[:, 3] - v_expected)) < 1e-3
    assert np.all(np.abs(xs[:, 1]) < 1e-9)  # stays on the line


def test_brakes_stop_the_car_without_reversing():
    plant = Plant(BMW_320I, DT, 10, straight_driving_state(0, 0, 0, 3.0))
    xs, _ = _drive(plant, lambda x: np.array([-8.0, 0.0]), 3.0)
    assert xs[-1, 3] == 0.0
    assert np.all(xs[:, 3] >= 0.0)
    assert np.all(np.diff(xs[:, 0]) >= 0.0)


def test_steering_rate_and_angle_are_limited():
    plant = Plant(BMW_320I, DT, 10, straight_driving_state(0, 0, 0, 5.0))
    xs, _ = _drive(plant, lambda x: np.array([0.0, 100.0]), 0.5)
    assert xs[-1, 6] == pytest.approx(0.5 * BMW_320I.delta_rate_max_radps, rel=1e-6)
    xs, _ = _drive(plant, lambda x: np.array([0.0, 100.0]), 3.0)
    assert xs[-1, 6] == pytest.approx(BMW_320I.delta_max_rad)


def test_prediction_model_matches_plant_in_steady_cornering():
    """The kinematic prediction model and the dynamic plant agree where the MPC relies on it."""
    v_mps, delta = 10.0, 0.08
    plant = Plant(BMW_320I, DT, 10, straight_driving_state(0, 0, 0, v_mps))
    plant.state[6] = delta
    _drive(plant, lambda x: np.array([2.0 * (v_mps - x[3]) + 0.3, 0.0]), 20.0)
    x = plant.state
    _, acc = plant_dynamics(BMW_320I)(x, [0.0, 0.0])
    xdot_pred, a_lat_pred = prediction_dynamics(BMW_320I)([0, 0, 0, x[3], delta, 0, 0], [0, 0, x[3]])
    assert float(xdot_pred[2]) == pytest.approx(x[5], rel=0.05)  # yaw rate
    assert float(a_lat_pred) == pytest.approx(float(acc[1]), rel=0.05)
