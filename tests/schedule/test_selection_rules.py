"""The selection rules on hand-made fronts, with every expected value computed by hand:
the reservation levels and their fallback, the near-tie choice by theta distance, and the augmented
weighted Chebyshev achievement with importance weights (larger = matters more: it multiplies the
deviation, where pymoo's ASF divides by its weights)."""

import numpy as np
import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.schedule.policy import Preference
from adaptive_mpc.schedule.preference import RHO, acceptable, achievement, near_ties, select_row
from adaptive_mpc.schedule.selection import candidate_front, select_live
from adaptive_mpc.schedule.table import ParetoRow, ParetoTable

INF = np.inf

# ---------------------------------------------------------------------------------------------
# (a) reservation levels: rows beyond them are left out, unless no row meets them

#                    J1    J2    J3
RES_FRONT = np.array([
    [0.5, 0.20, 1.0],   # 0
    [1.5, 0.10, 0.8],   # 1: too slow for J1 <= 1
    [0.9, 0.30, 0.5],   # 2
    [0.4, 0.40, 2.0],   # 3: too harsh for J3 <= 1.2
])


@pytest.mark.parametrize("reservation, kept", [
    ((1.0, INF, 1.2), [True, False, True, False]),
    ((0.9, INF, INF), [True, False, True, True]),     # row 2 sits on the level: at most, so kept
    ((1.0, 0.25, 1.2), [True, False, False, False]),  # every level must hold (row 1 meets J2, J3, not J1)
    ((INF, 0.15, INF), [False, True, False, False]),
    ((INF, INF, INF), [True, True, True, True]),      # no level set
])
def test_rows_beyond_any_reservation_level_are_left_out(reservation, kept):
    assert acceptable(RES_FRONT, np.array(reservation)).tolist() == kept


@pytest.mark.parametrize("reservation", [(0.3, INF, INF), (0.45, 0.15, INF), (1.0, 0.15, 0.9)])
def test_when_no_row_meets_the_levels_every_row_is_kept(reservation):
    # (0.3, ...): every J1 is above 0.3; (0.45, 0.15): the row fast enough (3) is not precise enough
    # and the precise one (1) not fast enough; (1.0, 0.15, 0.9): row 1 meets J2 and J3, not J1
    assert acceptable(RES_FRONT, np.array(reservation)).tolist() == [True] * 4


def test_without_reservation_every_row_is_kept():
    assert acceptable(RES_FRONT, None).tolist() == [True] * 4


# the same front as a one-situation table, to see the fallback where the scheduler uses it
def _table(front: np.ndarray, thetas: list[list[float]]) -> ParetoTable:
    names = ("J1", "J2", "J3")
    rows = [ParetoRow(theta=theta, weights=theta_to_weights(theta).as_dict(),
                      objectives=dict(zip(names, map(float, y), strict=True)),
                      situations={"cruise": {"time_share": 1.0, "objectives": dict(zip(names, map(float, y),
                                                                                        strict=True))}},
                      fronts=["run", "cruise"]) for theta, y in zip(thetas, front, strict=True)]
    return ParetoTable(scenario_id="urban", scenario_hash="0" * 64, policy_hash="0" * 64,
                       controller={"sample_time_s": 0.1, "horizon_steps": 20, "solver": "rti-gn-daqp"},
                       vehicle=None, episodes=[], situations=["cruise"], optimizer="hand", seed=0,
                       budget={"evals": len(rows)}, ideal=[0.0, 0.0, 0.0], reference=[3.0, 3.0, 3.0],
                       evaluations=len(rows), crashes=0, hypervolume=0.5, archive="x.sqlite", package_version="0",
                       rows=rows)


RES_THETAS = [[0.0] * 5, [1.0] * 5, [2.0] * 5, [3.0] * 5]


def test_the_candidate_front_applies_the_reservation_and_falls_back_to_every_row():
    table = _table(RES_FRONT, RES_THETAS)
    rows, y = candidate_front(table, "cruise", Preference(importance=[1, 1, 1], reservation={"J1": 1.0, "J3": 1.2}))
    assert rows == [0, 2] and np.array_equal(y, RES_FRONT[[0, 2]])
    rows, _ = candidate_front(table, "cruise", Preference(importance=[1, 1, 1], reservation={"J1": 0.3}))
    assert rows == [0, 1, 2, 3]  # nothing is that fast: the reservation gives way
    rows, _ = candidate_front(table, "cruise", Preference(importance=[1, 1, 1]))
    assert rows == [0, 1, 2, 3]


def test_live_selection_picks_among_the_reserved_rows_normalized_over_them():
    #            J1   J2   J3
    front = np.array([
        [0.2, 0.5, 1.0],  # A
        [0.5, 0.3, 1.0],  # B
        [2.0, 2.3, 1.0],  # C: beyond J1 <= 1.0
    ])
    table = _table(front, [[0.0] * 5, [1.0] * 5, [2.0] * 5])
    importance = [1.0, 1.2, 0.0]  # w = (1/2.2, 1.2/2.2, 0)
    # over A, B (the reserved rows): A = (0, 1), B = (1, 0) normalized; A's worst is 1.2 / 2.2,
    # B's 1 / 2.2 -> B. Over all three rows (J1 span 1.8, J2 span 2.0): A = (0, 0.1), B = (1/6, 0);
    # A's worst 0.12 / 2.2 < B's (1/6) / 2.2 -> A. The reservation's rows are the front.
    pref = Preference(importance=importance, reservation={"J1": 1.0})
    assert select_live(table, "cruise", pref, tolerance=0.0) == 1
    assert select_row(front, importance) == 0  # the whole front would give A
    # with no row within the levels the reservation gives way: the pick over all rows
    assert select_live(table, "cruise", Preference(importance=importance, reservation={"J1": 0.1}),
                       tolerance=0.0) == 0


def test_with_caution_the_pessimistic_objectives_are_normalized_by_the_means_front():
    # means A = (0.2, 0.5), B = (0.5, 0.3) (J3 equal); B's J1 spreads by SE 0.3, so with caution 1 B
    # counts as (0.8, 0.3). Over the means' front (J1 span 0.3, J2 span 0.2): A = (0, 1), B = (2, 0);
    # importance (1, 1.2, 0): A's worst 1.2 / 2.2, B's 2 / 2.2 -> A. Normalized over the pessimistic
    # values instead (J1 span 0.6) B would be (1, 0), worst 1 / 2.2 -> B
    front = np.array([[0.2, 0.5, 1.0], [0.5, 0.3, 1.0]])
    table = _table(front, [[0.0] * 5, [1.0] * 5])
    rows = []
    for i, row in enumerate(table.rows):
        se = {"J1": 0.3 if i == 1 else 0.0, "J2": 0.0, "J3": 0.0}
        sit = row.situations["cruise"].model_copy(update={"se": se, "episodes": 5})
        rows.append(row.model_copy(update={"situations": {"cruise": sit}}))
    table = table.model_copy(update={"rows": rows})
    pref = Preference(importance=[1.0, 1.2, 0.0])
    assert select_live(table, "cruise", pref, caution=0.0, tolerance=0.0) == 1  # the means alone: B
    assert select_live(table, "cruise", pref, caution=1.0, tolerance=0.0) == 0


# ---------------------------------------------------------------------------------------------
# (b) near ties: among rows within ``tolerance`` of the best achievement, the nearest in theta to
#     the weights in force

# normalized already (each column spans exactly [0, 1]), so the achievement is computed on these values;
# importance (1, 1, 1): w = 1/3 each, rho = 1e-3
TIE_FRONT = np.array([
    [0.0, 0.3, 0.6],   # 0: d = (0, .1, .2):      0.2 + 1e-3 * 0.3        = 0.2003  (the best)
    [0.3, 0.0, 0.62],  # 1: d = (.1, 0, .20667):  0.20667 + 1e-3 * 0.30667 = 0.206973
    [1.0, 1.0, 1.0],   # 2: d = 1/3 each:         1/3 + 1e-3              = 0.334333
    [0.6, 0.6, 0.0],   # 3: d = (.2, .2, 0):      0.2 + 1e-3 * 0.4        = 0.2004  (1e-4 behind the best)
])
TIE_SCORES = np.array([0.2003, 0.62 / 3 + 1e-3 * 0.92 / 3, 1 / 3 + 1e-3, 0.2004])
CURRENT = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
TIE_THETAS = np.array([
    [1.0, 1.0, 1.0, 1.0, 3.5],       # 0: theta - current = (0, 0, 0, 0, 2.5): distance 2.5
    [1.0, 1.0, 1.0, 1.0, 1.2],       # 1: distance 0.2, the nearest of all, but not tied at 1e-4
    [-3.0, -3.0, -3.0, -3.0, -3.0],  # 2: distance sqrt(5 * 16) = 8.94
    [2.0, 2.0, 2.0, 2.0, 1.0],       # 3: (1, 1, 1, 1, 0): distance 2 (the Euclidean one; by the sum of
                                     #    |.| it would be 4, farther than row 0's 2.5)
])


def test_the_tie_fronts_achievements_are_the_hand_values():
    assert achievement(TIE_FRONT, (1, 1, 1)) == pytest.approx(TIE_SCORES, abs=1e-12)
    assert np.linalg.norm(TIE_THETAS - CURRENT, axis=1) == pytest.approx([2.5, 0.2, np.sqrt(80.0), 2.0])


def test_the_nearest_tied_row_is_taken_not_the_best():
    # 1.01e-4: rows 0 and 3 tie; row 3 is nearer (2 < 2.5), row 1 nearer still but not tied
    assert near_ties(TIE_FRONT, (1, 1, 1), tolerance=1.01e-4).tolist() == [0, 3]
    assert select_row(TIE_FRONT, (1, 1, 1), thetas=TIE_THETAS, current_theta=CURRENT, tolerance=1.01e-4) == 3


def test_just_outside_the_tolerance_the_best_is_taken():
    # row 3 is 1e-4 behind: with 0.99e-4 it is no tie, and the best row 0 is taken although farther
    assert near_ties(TIE_FRONT, (1, 1, 1), tolerance=0.99e-4).tolist() == [0]
    assert select_row(TIE_FRONT, (1, 1, 1), thetas=TIE_THETAS, current_theta=CURRENT, tolerance=0.99e-4) == 0


def test_a_wider_tolerance_takes_in_the_nearest_row():
    # 0.007: row 1 (0.00667 behind) joins the ties and is the nearest of them (0.2)
    assert near_ties(TIE_FRONT, (1, 1, 1), tolerance=0.007).tolist() == [0, 1, 3]
    assert select_row(TIE_FRONT, (1, 1, 1), thetas=TIE_THETAS, current_theta=CURRENT, tolerance=0.007) == 1


def test_without_the_weights_in_force_the_best_is_taken():
    assert select_row(TIE_FRONT, (1, 1, 1), tolerance=0.007) == 0
    assert select_row(TIE_FRONT, (1, 1, 1), thetas=TIE_THETAS, tolerance=0.007) == 0


def test_exact_ties_count_even_at_zero_tolerance():
    y = np.vstack([TIE_FRONT, TIE_FRONT[0]])  # row 4 equals the best row 0
    thetas = np.vstack([TIE_THETAS, [1.0, 1.0, 1.0, 1.0, 1.5]])  # distance 0.5 < 2.5
    assert select_row(y, (1, 1, 1), thetas=thetas, current_theta=CURRENT, tolerance=0.0) == 4


def test_rows_equal_but_for_round_off_tie_at_zero_tolerance():
    # aspiration (0.1, 0, 0), w = 1/3 each: row 0 deviates by (0.3 - 0.1, 0.1, 0.1), row 1 by
    # (0.2 - 0.1, 0.2, 0.1), both max 0.2 / 3 and sum 0.4 / 3 exactly, but 0.3 - 0.1 is
    # 0.19999999999999998 in floating point: row 0 comes out ~1e-17 better. The 1e-12 floor of the
    # tolerance makes them a tie, and the nearer row 1 is taken
    y = np.array([[0.3, 0.1, 0.1], [0.2, 0.2, 0.1]])
    aspiration = (0.1, 0.0, 0.0)
    s = achievement(y, (1, 1, 1), aspiration)
    assert s == pytest.approx([0.2 / 3 + 1e-3 * 0.4 / 3] * 2, abs=1e-15) and s[0] < s[1]
    thetas = np.array([[0.0] * 5, [1.0] * 5])
    unit = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # a front that leaves y as it is
    assert select_row(y, (1, 1, 1), aspiration, thetas, np.full(5, 0.9), tolerance=0.0, front=unit) == 1


def test_live_selection_breaks_near_ties_towards_the_weights_in_force():
    table = _table(TIE_FRONT, TIE_THETAS.tolist())
    pref = Preference(importance=[1, 1, 1])
    assert select_live(table, "cruise", pref, current_theta=CURRENT, tolerance=1.01e-4) == 3
    assert select_live(table, "cruise", pref, current_theta=CURRENT, tolerance=0.99e-4) == 0
    assert select_live(table, "cruise", pref, current_theta=None, tolerance=1.01e-4) == 0


# ---------------------------------------------------------------------------------------------
# (c) the augmented weighted Chebyshev achievement, by hand

ACH_Y = np.array([
    [0.2, 0.6, 0.4],
    [0.5, 0.1, 0.9],
    [0.3, 0.3, 0.3],
])
# importance (1, 3, 1) -> w = (0.2, 0.6, 0.2); d = w * y
#   row 0: d = (0.04, 0.36, 0.08): 0.36 + 1e-3 * 0.48 = 0.36048
#   row 1: d = (0.10, 0.06, 0.18): 0.18 + 1e-3 * 0.34 = 0.18034
#   row 2: d = (0.06, 0.18, 0.06): 0.18 + 1e-3 * 0.30 = 0.18030
ACH = [0.36048, 0.18034, 0.18030]
UNIT = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # a front of ideal 0 and nadir 1: ACH_Y as it is


def test_the_achievement_multiplies_the_deviation_by_the_normalized_importance():
    assert RHO == 1e-3
    assert achievement(ACH_Y, (1, 3, 1)) == pytest.approx(ACH, abs=1e-12)
    assert achievement(ACH_Y, (2, 6, 2)) == pytest.approx(ACH, abs=1e-12)  # only the ratios count


def test_the_augmentation_breaks_a_tie_of_the_max_term():
    # rows 1 and 2 have the same worst term (0.18); the smaller sum (0.30 < 0.34) makes row 2 the pick.
    # Without rho row 1 would be taken (the first of equals)
    assert select_row(ACH_Y, (1, 3, 1), front=UNIT) == 2


def test_importance_is_larger_is_more_not_pymoos_division():
    # pymoo's ASF, y / w: row 0 (1, 1, 2) -> 2, row 1 (2.5, 0.17, 4.5) -> 4.5, row 2 (1.5, 0.5, 1.5) -> 1.5:
    # it would rank row 0 before row 1; the achievement ranks row 1 before row 0
    a = achievement(ACH_Y, (1, 3, 1))
    assert a[1] < a[0]
    # more importance on J2 picks the row with the best J2, more on J1 the row with the best J1
    assert select_row(ACH_Y, (0.1, 10, 0.1), front=UNIT) == 1
    assert select_row(ACH_Y, (10, 0.1, 0.1), front=UNIT) == 0


def test_the_aspiration_point_shifts_the_deviation():
    # z = (0.1, 0.1, 0.1), w = (0.2, 0.6, 0.2):
    #   row 0: d = (0.02, 0.30, 0.06): 0.30 + 1e-3 * 0.38 = 0.30038
    #   row 1: d = (0.08, 0.00, 0.16): 0.16 + 1e-3 * 0.24 = 0.16024
    #   row 2: d = (0.04, 0.12, 0.04): 0.12 + 1e-3 * 0.20 = 0.12020
    assert achievement(ACH_Y, (1, 3, 1), aspiration=(0.1, 0.1, 0.1)) == pytest.approx(
        [0.30038, 0.16024, 0.12020], abs=1e-12)


def test_an_objective_of_no_importance_does_not_enter():
    # importance (1, 0, 1) -> w = (0.5, 0, 0.5):
    #   row 0: d = (0.10, 0, 0.20): 0.20 + 1e-3 * 0.30 = 0.2003
    #   row 1: d = (0.25, 0, 0.45): 0.45 + 1e-3 * 0.70 = 0.4507
    #   row 2: d = (0.15, 0, 0.15): 0.15 + 1e-3 * 0.30 = 0.1503
    assert achievement(ACH_Y, (1, 0, 1)) == pytest.approx([0.2003, 0.4507, 0.1503], abs=1e-12)
