"""Selection of one Pareto row by importance weights (augmented weighted Chebyshev)."""

import numpy as np
import pytest

from adaptive_mpc.schedule.preference import achievement, normalize_by_front, select_row

# a hand-made front in (J1, J2, J3): three extremes, a balanced row, a weakly dominated copy
FRONT = np.array([
    [0.10, 1.00, 1.00],  # best J1
    [1.00, 0.10, 1.00],  # best J2
    [1.00, 1.00, 0.10],  # best J3
    [0.40, 0.40, 0.40],  # balanced
    [0.40, 0.40, 0.45],  # weakly dominated by the balanced row
])


@pytest.mark.parametrize("importance, expected", [((1, 0, 0), 0), ((0, 1, 0), 1), ((0, 0, 1), 2),
                                                  ((1, 1, 1), 3)])
def test_extreme_preferences_pick_the_extremes_and_equal_ones_a_balanced_row(importance, expected):
    assert select_row(FRONT, importance) == expected


def test_a_weakly_dominated_row_is_never_chosen():
    rng = np.random.default_rng(0)
    for _ in range(500):
        w = rng.random(3)
        assert select_row(FRONT, w) != 4


def test_importance_is_larger_is_more_not_pymoos_division():
    # more importance on J2 moves the choice toward the row with the better J2
    y = np.array([[0.2, 0.8, 0.5], [0.8, 0.2, 0.5]])
    assert select_row(y, (1.0, 3.0, 1.0)) == 1 and select_row(y, (3.0, 1.0, 1.0)) == 0


def test_ties_go_to_the_row_closest_in_theta_to_the_one_in_force():
    y = np.array([[0.0, 1.0, 0.5], [1.0, 0.0, 0.5], [0.0, 1.0, 0.5]])  # rows 0 and 2 are equal
    thetas = np.array([[0.0] * 5, [1.0] * 5, [3.0] * 5])
    assert select_row(y, (1, 0, 0), thetas=thetas, current_theta=np.full(5, 2.9)) == 2
    assert select_row(y, (1, 0, 0), thetas=thetas, current_theta=np.full(5, 0.1)) == 0


def test_normalization_uses_the_fronts_own_ideal_and_nadir():
    y = np.array([[1.89, 0.1, 10.0], [1.96, 0.3, 10.0]])
    n = normalize_by_front(y)
    assert np.allclose(n, [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])


def test_bad_importance_is_refused():
    with pytest.raises(ValueError, match="importance"):
        achievement(normalize_by_front(FRONT), (0, 0, 0))
    with pytest.raises(ValueError, match="importance"):
        achievement(normalize_by_front(FRONT), (1, float("nan"), 0))


def test_reservation_levels_leave_out_rows_beyond_them_unless_none_meets_them():
    from adaptive_mpc.schedule.preference import acceptable

    front = np.array([[3.0, 0.01, 0.1], [0.8, 0.05, 0.5], [0.2, 0.10, 0.9]])
    assert acceptable(front, np.array([1.0, np.inf, np.inf])).tolist() == [False, True, True]
    assert acceptable(front, np.array([0.1, np.inf, np.inf])).all()  # nothing meets it: all rows stay
    assert acceptable(front, None).all()
    comfort = [0.1, 0.1, 0.8]
    assert select_row(front, comfort) == 0  # the crawling row is the most comfortable
    ok = acceptable(front, np.array([1.0, np.inf, np.inf]))
    assert np.flatnonzero(ok)[select_row(front[ok], comfort)] == 1  # within 1 m/s: the next most comfortable


def test_the_situation_score_is_0_at_the_ideal_and_1_at_the_nadir_and_keeps_the_order():
    from adaptive_mpc.schedule.preference import achievement, situation_score

    y = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.2, 0.9, 0.1], [0.5, 0.5, 0.5], [1.5, 1.2, 2.0]])
    for importance, aspiration in (([0.2, 0.6, 0.2], None), ([1, 1, 1], None), ([0.1, 0.8, 0.1], [0.1, -0.2, 0.3])):
        s = situation_score(y, importance, aspiration)
        assert s[0] == pytest.approx(0.0, abs=1e-12) and s[1] == pytest.approx(1.0)
        assert s[4] > 1.0  # beyond the nadir in every objective
        assert np.array_equal(np.argsort(s), np.argsort(achievement(y, importance, aspiration)))
