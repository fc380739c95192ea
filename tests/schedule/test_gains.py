"""The bootstrap interval of the median gain (``schedule.gains.bootstrap_median``; issue 51).

Rule pinned: a percentile bootstrap at confidence c, i.e. the (1 - c)/2 and (1 + c)/2 quantiles of
the resampled medians (the function's docstring; Efron & Tibshirani, ch. 13). The test redraws the
same resamples as the function (``np.random.default_rng(seed).integers(0, n, (resamples, n))``),
takes each resample's median by sorting (a second implementation), and numpy's quantiles of them.
"""

import numpy as np
import pytest

from adaptive_mpc.schedule.gains import bootstrap_median

VALUES = np.random.default_rng(7).normal(0.1, 0.2, 20)  # even n: medians are means of two, many distinct


def _medians(values, resamples, seed):
    v = np.asarray(values, dtype=float)
    n = len(v)
    draws = np.sort(v[np.random.default_rng(seed).integers(0, n, size=(resamples, n))], axis=1)
    return 0.5 * (draws[:, n // 2 - 1] + draws[:, n // 2])


@pytest.mark.parametrize("confidence", [0.9, 0.95])
@pytest.mark.parametrize("seed", [0, 3])
def test_the_interval_is_the_two_sided_percentile_interval_of_the_resampled_medians(confidence, seed):
    meds = _medians(VALUES, 2000, seed)
    lo, hi = np.quantile(meds, [(1 - confidence) / 2, (1 + confidence) / 2])
    # the test can tell the two-sided quantile from a one-sided one (1 - c) on these resamples
    assert np.quantile(meds, 1 - confidence) != lo and np.quantile(meds, confidence) != hi
    med, got_lo, got_hi = bootstrap_median(VALUES, resamples=2000, confidence=confidence, seed=seed)
    assert med == pytest.approx(0.5 * sum(np.sort(VALUES)[9:11]), abs=1e-15)
    assert got_lo == pytest.approx(lo, abs=1e-15) and got_hi == pytest.approx(hi, abs=1e-15)
