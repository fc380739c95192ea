"""J1..J3 (paper eqs. 13-15), the lateral margin and the per-situation objectives, against values
computed by hand from a hand-made trajectory (not from the functions under test)."""

import warnings

import numpy as np
import pytest

from adaptive_mpc.sim.objectives import (
    lateral_margin,
    objective_signals,
    objectives,
    situation_objectives,
)
from adaptive_mpc.sim.trajectory import PLANT_CHANNELS, Trajectory

# four plant steps, each signal chosen so that its RMS, mean and mean |.| all differ:
#   v_des - v = (1, -1, 3, -5):   mean square (1 + 1 + 9 + 25) / 4 = 9         -> J1 = 3
#                                 (mean -0.5, mean |.| 2.5)
#   e_lat = (0.1, -0.5, 0.3, -0.1): mean square (0.01 + 0.25 + 0.09 + 0.01) / 4 = 0.09 -> J2 = 0.3
#                                 (max e_lat 0.3, max |e_lat| 0.5)
#   (a_lat, a_long) = 3-4-5 triangles scaled: |a| = (0.5, 0.5, 1.5, 2.5)
#                                 mean square (0.25 + 0.25 + 2.25 + 6.25) / 4 = 2.25 -> J3 = 1.5
#                                 (mean |a| 1.25; RMS of a_lat alone, of a_long alone and of
#                                 a_lat + a_long all differ from 1.5)
V_DES = (10.0, 10.0, 12.0, 8.0)
V = (9.0, 11.0, 9.0, 13.0)
E_LAT = (0.1, -0.5, 0.3, -0.1)
A_LAT = (0.3, -0.4, 0.9, -1.5)
A_LONG = (0.4, 0.3, -1.2, -2.0)
A_NORM = (0.5, 0.5, 1.5, 2.5)


def _trajectory(max_steps: int = 10) -> Trajectory:
    """The four steps above in a recorder with room for more (the unused rows stay NaN)."""
    traj = Trajectory(max_steps=max_steps, max_mpc_steps=1, horizon_steps=1)
    block = np.zeros((len(V), len(PLANT_CHANNELS)))
    col = PLANT_CHANNELS.index
    block[:, col("t_s")] = [0.01, 0.02, 0.03, 0.04]
    block[:, col("v_des_mps")] = V_DES
    block[:, col("v_mps")] = V
    block[:, col("e_lat_m")] = E_LAT
    block[:, col("a_lat_mps2")] = A_LAT
    block[:, col("a_long_mps2")] = A_LONG
    # channels the objectives must not read: values that would change every J if they did
    block[:, col("a_target_mps2")] = 7.0
    block[:, col("steering_wheel_rate_radps")] = -6.0
    block[:, col("delta_rad")] = 0.2
    traj.append_plant(block)
    return traj


def test_the_hand_values_are_what_the_comment_says():
    # the test's own arithmetic, so that a typo in the constants cannot hide behind the code
    assert np.subtract(V_DES, V).tolist() == [1.0, -1.0, 3.0, -5.0]
    assert np.allclose(np.sqrt(np.square(A_LAT) + np.square(A_LONG)), A_NORM)


def test_objective_signals_are_the_speed_error_the_lateral_error_and_the_acceleration_magnitude():
    s = objective_signals(_trajectory())
    assert s.shape == (4, 3)  # only the recorded steps, not the NaN rows of the buffer
    assert s[:, 0] == pytest.approx([1.0, -1.0, 3.0, -5.0])  # v_des - v, in that sign
    assert s[:, 1] == pytest.approx(list(E_LAT))
    assert s[:, 2] == pytest.approx(list(A_NORM))  # sqrt(a_lat^2 + a_long^2), not a_lat alone, not a sum


def test_j1_j2_j3_are_the_rms_values_of_eqs_13_to_15():
    j = objectives(_trajectory())
    assert j.shape == (3,)
    assert j[0] == pytest.approx(3.0, rel=1e-12)  # J1 = RMS(v_des - v)
    assert j[1] == pytest.approx(0.3, rel=1e-12)  # J2 = RMS(e_lat)
    assert j[2] == pytest.approx(1.5, rel=1e-12)  # J3 = RMS(sqrt(a_lat^2 + a_long^2))


def test_j3_is_not_the_rms_of_a_lat_only_nor_of_a_sum_nor_a_mean():
    # the wrong formulas give other numbers on this trajectory: the test above tells them apart
    wrong = {
        "a_lat only": np.sqrt(np.mean(np.square(A_LAT))),
        "a_long only": np.sqrt(np.mean(np.square(A_LONG))),
        "a_lat + a_long": np.sqrt(np.mean(np.square(np.add(A_LAT, A_LONG)))),
        "|a_lat| + |a_long|": np.sqrt(np.mean(np.square(np.abs(A_LAT) + np.abs(A_LONG)))),
        "mean |a|": np.mean(A_NORM),
        "mean square": np.mean(np.square(A_NORM)),
    }
    for name, value in wrong.items():
        assert abs(value - 1.5) > 0.1, name
    assert objectives(_trajectory())[2] == pytest.approx(1.5)


def test_one_step_gives_the_absolute_values():
    traj = Trajectory(max_steps=3, max_mpc_steps=1, horizon_steps=1)
    row = np.zeros((1, len(PLANT_CHANNELS)))
    col = PLANT_CHANNELS.index
    row[0, col("v_des_mps")], row[0, col("v_mps")] = 5.0, 7.0
    row[0, col("e_lat_m")] = -0.25
    row[0, col("a_lat_mps2")], row[0, col("a_long_mps2")] = -6.0, 8.0
    traj.append_plant(row)
    assert objectives(traj) == pytest.approx([2.0, 0.25, 10.0])


@pytest.mark.parametrize("e_lat_max, expected", [
    (1.5, 1.0 - 0.5 / 1.5),  # max |e_lat| = 0.5 comes from the negative step (max e_lat is only 0.3)
    (1.0, 0.5),
    (0.5, 0.0),  # touched the limit
    (0.4, 0.0),  # beyond it: 1 - 1.25 clipped to 0
])
def test_the_lateral_margin_is_one_minus_the_largest_absolute_error_over_the_limit_clipped(e_lat_max, expected):
    assert lateral_margin(objective_signals(_trajectory()), e_lat_max) == pytest.approx(expected, abs=1e-12)


def test_the_lateral_margin_is_one_on_the_path_and_nan_without_steps():
    on_path = np.array([[1.0, 0.0, 2.0], [-1.0, 0.0, 3.0]])  # speed and acceleration do not enter
    assert lateral_margin(on_path, 1.5) == 1.0
    assert np.isnan(lateral_margin(np.zeros((0, 3)), 1.5))


# five labelled steps of (v_des - v, e_lat, |a|) and the RMS of each situation's steps by hand
SIGNALS = np.array([
    [1.0, 0.5, 2.0],    # cruise
    [7.0, 0.1, 0.2],    # turn
    [1.0, -0.7, 1.4],   # turn
    [-1.0, 0.5, 2.0],   # cruise
    [5.0, -2.5, 10.0],  # cruise
])
LABELS = np.array(["cruise", "turn", "turn", "cruise", "cruise"])
NAMES = ("cruise", "turn", "stop")
# cruise: J1 sqrt((1 + 1 + 25) / 3) = 3, J2 sqrt((0.25 + 0.25 + 6.25) / 3) = 1.5, J3 sqrt((4 + 4 + 100) / 3) = 6
# turn:   J1 sqrt((49 + 1) / 2) = 5,     J2 sqrt((0.01 + 0.49) / 2) = 0.5,       J3 sqrt((0.04 + 1.96) / 2) = 1
CRUISE = (3.0, 1.5, 6.0)
TURN = (5.0, 0.5, 1.0)


def test_situation_objectives_are_the_rms_over_each_situations_labelled_steps():
    out = situation_objectives(SIGNALS, LABELS, NAMES)
    assert set(out) == set(NAMES)
    assert out["cruise"].time_share == pytest.approx(3 / 5)
    assert out["turn"].time_share == pytest.approx(2 / 5)
    assert out["cruise"].objectives == pytest.approx(CRUISE, rel=1e-12)
    assert out["turn"].objectives == pytest.approx(TURN, rel=1e-12)
    # a situation that never occurred: no share, no objectives
    assert out["stop"].time_share == 0.0
    assert all(np.isnan(out["stop"].objectives))


def test_time_share_weighted_mean_squares_recombine_to_the_whole_runs():
    out = situation_objectives(SIGNALS, LABELS, NAMES)
    whole_ms = np.mean(np.square(SIGNALS), axis=0)  # J1^2 = (1 + 49 + 1 + 1 + 25) / 5 = 77 / 5
    assert whole_ms[0] == pytest.approx(77 / 5)
    recombined = 3 / 5 * np.square(CRUISE) + 2 / 5 * np.square(TURN)
    assert recombined == pytest.approx(whole_ms)
    assert sum(s.time_share * np.square(s.objectives) for s in out.values() if s.time_share) \
        == pytest.approx(whole_ms)


def test_a_crashed_run_carries_no_situation_objectives_but_keeps_the_shares():
    out = situation_objectives(SIGNALS, LABELS, NAMES, feasible=False)
    assert out["cruise"].time_share == pytest.approx(3 / 5)
    for name in NAMES:
        assert all(np.isnan(out[name].objectives))
        assert all(np.isnan(out[name].se))


def test_the_standard_error_is_over_each_episodes_own_rms():
    # episode A = rows 0-1 (cruise, turn), episode B = rows 2-4 (turn, cruise, cruise)
    out = situation_objectives(SIGNALS, LABELS, NAMES, episode_rows=[2, 3])
    # cruise J1: episode A RMS(1) = 1, episode B RMS(-1, 5) = sqrt(13); for two values the standard
    # error std(ddof=1) / sqrt(2) is |a - b| / 2
    cruise, turn = out["cruise"], out["turn"]
    assert cruise.episodes == 2 and turn.episodes == 2 and out["stop"].episodes == 0
    assert cruise.se[0] == pytest.approx((np.sqrt(13.0) - 1.0) / 2)
    # cruise J3: A RMS(2) = 2, B RMS(2, 10) = sqrt(52)
    assert cruise.se[2] == pytest.approx((np.sqrt(52.0) - 2.0) / 2)
    # turn J1: A 7, B 1 -> 3; J2: A 0.1, B 0.7 -> 0.3; J3: A 0.2, B 1.4 -> 0.6
    assert turn.se == pytest.approx((3.0, 0.3, 0.6))
    # the pooled objectives do not change with the episode split
    assert cruise.objectives == pytest.approx(CRUISE) and turn.objectives == pytest.approx(TURN)
    assert all(np.isnan(out["stop"].se))  # never occurred


def test_a_situation_in_one_episode_only_has_no_standard_error():
    labels = np.array(["cruise", "cruise", "turn", "turn", "turn"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no statistic is taken over a single episode (numpy would warn)
        out = situation_objectives(SIGNALS, labels, ("cruise", "turn"), episode_rows=[2, 3])
    assert out["cruise"].episodes == 1 and all(np.isnan(out["cruise"].se))
    # cruise = rows 0, 1: J1 sqrt((1 + 49) / 2) = 5
    assert out["cruise"].objectives[0] == pytest.approx(5.0)
