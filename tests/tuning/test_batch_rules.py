"""The batch-size rules where their rounding binds (``tuning.batch``; issue 51).

Rules pinned, as ``tuning/batch.py``'s docstring and docs/concepts/calibration.md ("Batch size")
state them, with every expectation worked out by hand:

- the paper's rule (section IV-A-1): S_k = ceil(t_o / (p_o,des t_sim)), at least 1;
- the robust rule: the paper's S_k against a full evaluation's time, at most twice the previous
  batch and at most a quarter of the observations, rounded down (at least one point).
"""

import pytest

from adaptive_mpc.tuning.batch import adaptive_batch_size, robust_batch_size


@pytest.mark.parametrize("overhead_s, sim_s, want", [
    (0.5, 1.0, 3),    # 0.5 / 0.2 = 2.5 -> 3
    (1.0, 0.3, 17),   # 1 / 0.06 = 16.67 -> 17
    (0.05, 1.0, 1),   # 0.25 -> 1
])
def test_the_paper_rule_rounds_up(overhead_s, sim_s, want):
    assert adaptive_batch_size(overhead_s, sim_s) == want


@pytest.mark.parametrize("previous, observations, want", [
    # the paper's ratio is ceil(40 / (0.2 * 1)) = 200 in every case: the caps bind
    (100, 10, 2),    # n / 4 = 2.5 -> 2 (not 3)
    (100, 41, 10),   # 10.25 -> 10
    (100, 7, 1),     # 1.75 -> 1 (not 2)
    (100, 3, 1),     # 0.75 -> 0, at least one point
    (3, 30, 6),      # twice the previous batch (6) under 7.5 -> 7
    (4, 30, 7),      # 8 over 7.5 -> 7: the quarter binds, rounded down
])
def test_the_robust_rule_caps_at_twice_the_previous_batch_and_a_quarter_of_the_data_rounded_down(
        previous, observations, want):
    assert robust_batch_size(40.0, 1.0, previous_batch=previous, observations=observations) == want


def test_the_robust_rule_keeps_the_paper_ratio_where_it_is_the_smallest():
    # ceil(0.5 / (0.2 * 1)) = 3 under 2 * 8 = 16 and 1000 / 4 = 250
    assert robust_batch_size(0.5, 1.0, previous_batch=8, observations=1000) == 3
