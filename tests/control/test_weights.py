import numpy as np
import pytest

from adaptive_mpc.control.weights import (
    Q_PSI,
    THETA_MAX,
    THETA_MIN,
    ThetaError,
    theta_to_weights,
    validate_theta,
    weights_to_theta,
)


def test_paper_mapping():
    w = theta_to_weights([1, -2, 0.5, 3, -3])
    assert w.q_xy == w.p_xy == pytest.approx(10.0)
    assert w.q_a == w.p_a == pytest.approx(0.01)
    assert w.r_a == pytest.approx(10**0.5)
    assert w.r_omega == pytest.approx(1000.0)
    assert w.r_v == pytest.approx(0.001)
    assert w.q_psi == w.p_psi == Q_PSI
    assert np.allclose(weights_to_theta(w), [1, -2, 0.5, 3, -3])


def test_bounds_are_inclusive():
    assert THETA_MIN == -3 and THETA_MAX == 4
    validate_theta([-3, -3, -3, -3, -3])
    validate_theta([4, 4, 4, 4, 4])


@pytest.mark.parametrize(
    "theta, fragment",
    [
        ([0, 0, 0, 0, 4.0001], "theta[4] (theta5_r_v) = 4.0001 lies outside [-3, 4]"),
        ([-3.5, 0, 0, 0, 0], "theta[0] (theta1_q_xy)"),
        ([0, float("nan"), 0, 0, 0], "theta[1] (theta2_q_a) is nan"),
        ([0, 0, float("inf"), 0, 0], "theta[2] (theta3_r_a) is inf"),
        ([0, 0, 0, 0], "5 entries"),
        ([[0, 0, 0, 0, 0]], "5 entries"),
        (["a", 0, 0, 0, 0], "5 numbers"),
    ],
)
def test_bad_theta_is_refused_with_a_message(theta, fragment):
    with pytest.raises(ThetaError) as exc:
        theta_to_weights(theta)
    assert fragment in str(exc.value)


def test_the_unit_box_maps_onto_the_theta_box_and_back():
    from adaptive_mpc.control.weights import theta_to_unit, unit_to_theta

    x = np.random.default_rng(0).random((10, 5))
    assert np.allclose(theta_to_unit(unit_to_theta(x)), x)
    assert np.allclose(unit_to_theta([0.0] * 5), THETA_MIN) and np.allclose(unit_to_theta([1.0] * 5), THETA_MAX)
