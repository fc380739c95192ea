"""Virtual data points on the paper's gamma grid (``tuning.crash.virtual_data_points``; issue 51).

Rule pinned: the paper's Algorithm 2 (section IV-A-3, "Virtual data points (VDP)"): a crashed
point's virtual objectives are min(mu + gamma sigma, worst successful value) per objective, with
gamma = 3 at first and gamma = gamma + 0.5 while any virtual point dominates a point of the
current Pareto front. The GP is replaced by a stub with fixed mu and sigma, so every value is
worked out by hand.
"""

import numpy as np
import pytest

from adaptive_mpc.tuning.crash import virtual_data_points


class _Fixed:
    """A surrogate whose prediction at every crashed point is the given mu and sigma."""

    def __init__(self, mu, sd):
        self.mu, self.sd = np.atleast_2d(mu), np.atleast_2d(sd)

    def fit(self, x, y):
        pass

    def predict(self, x, output=None):
        return self.mu, self.sd


# two successful runs, both on the front; the worst successful value is 0.8 in each objective
X = np.array([[0.1], [0.9], [0.5]])
OK = np.array([True, True, False])


def _y(first):
    return np.array([[first, 0.8], [0.8, 0.2], [np.nan, np.nan]])


@pytest.mark.parametrize("first, gamma", [
    # v = (0.0625 gamma, min(1 + 0.25 gamma, 0.8) = 0.8) dominates (first, 0.8) while 0.0625 gamma < first:
    (0.15, 3.0),   # 0.1875 >= 0.15 at once: gamma stays 3
    (0.2, 3.5),    # 3 -> 0.1875 < 0.2 dominates; 3.5 -> 0.21875 does not
    (0.27, 4.5),   # 3, 3.5, 4 (0.25) dominate; 4.5 -> 0.28125 does not
])
def test_gamma_climbs_from_3_in_steps_of_one_half_until_nothing_dominates_the_front(first, gamma):
    targets, got = virtual_data_points(X, _y(first), OK, _Fixed([0.0, 1.0], [0.0625, 0.25]))
    assert got == gamma
    np.testing.assert_array_equal(targets[2], [0.0625 * gamma, 0.8])  # the second one bounded by the worst
    np.testing.assert_array_equal(targets[:2], _y(first)[:2])  # the successful runs as observed
