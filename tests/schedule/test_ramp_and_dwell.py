"""The scheduler's ramp and dwell at non-default values (issue 51), on hand-made step contexts.

Rules pinned (``schedule.scheduler`` module docstring, items 2 and 4, and ``Scheduler``'s
``ramp_s`` / ``dwell_s`` arguments):

- dwell: a change of situation is taken only once ``t - t_switch >= dwell_s``, counted from the
  last switch;
- ramp: theta moves linearly from the theta in force at the switch step to the new row's, with
  progress ``(t - t_switch) / ramp_s`` clipped to [0, 1].

The rows of the shipped urban table are fixed per situation (``choices``), so the expectations below are computed by hand
from the step times: dt = 0.25 s, ramp_s = 2.5 s (progress 0.1 per step), dwell_s = 1.5 s
(6 steps); all exact in binary.
"""

import numpy as np
import pytest

from adaptive_mpc import Scheduler, StepContext
from tests.conftest import ROOT

DT_S, RAMP_S, DWELL_S = 0.25, 2.5, 1.5
STRAIGHT_ROW, CURVE_ROW = 0, 3
STRAIGHT = {"curvature_preview_max_per_m": 0.0, "speed_limit_kmh": 50.0}
CURVE = {"curvature_preview_max_per_m": 0.05, "speed_limit_kmh": 50.0}
# curve seen from step 2 (t = 0.5 s), straight again from step 10 (t = 2.5 s)
SIGNALS = [STRAIGHT] * 2 + [CURVE] * 8 + [STRAIGHT] * 16


@pytest.fixture(scope="module")
def run():
    s = Scheduler.from_files(ROOT / "calibration", ROOT / "scenarios" / "situations.toml", ramp_s=RAMP_S,
                             dwell_s=DWELL_S, supervise=False,
                             choices={"urban": {"straight": STRAIGHT_ROW, "curve": CURVE_ROW}})
    s.use("urban")
    decisions = [s.update(StepContext(k=k, t_s=k * DT_S, v_mps=10.0, v_des_mps=10.0, e_lat_m=0.0, signals=sig))
                 for k, sig in enumerate(SIGNALS)]
    rows = s.tables["urban"].rows
    return decisions, np.array(rows[STRAIGHT_ROW].theta), np.array(rows[CURVE_ROW].theta)


def test_a_change_is_taken_at_the_first_step_the_dwell_has_passed_since_the_last_switch(run):
    decisions, _, _ = run
    situations = [d.situation for d in decisions]
    # start at t = 0; curve seen at t = 0.5 but held until t - 0 >= 1.5: step 6
    assert situations[:6] == ["straight"] * 6 and all("held for its dwell time" in d.why for d in decisions[2:6])
    # switched to the curve at t = 1.5; straight seen at t = 2.5 but held until t - 1.5 >= 1.5: step 12
    assert situations[6:12] == ["curve"] * 6 and all("held for its dwell time" in d.why for d in decisions[10:12])
    assert situations[12:] == ["straight"] * 14
    assert [k for k, d in enumerate(decisions) if d.switched] == [0, 6, 12]


def test_theta_ramps_linearly_over_ramp_s_from_the_weights_in_force(run):
    decisions, a, b = run
    assert not np.allclose(a, b)
    for k in range(6):  # before the first switch: the start row in full
        np.testing.assert_allclose(decisions[k].theta, a, rtol=0, atol=1e-12)
    # switch at step 6 (t = 1.5): progress (t - 1.5) / 2.5 = 0.1 per step, cut short at step 12
    for k in range(6, 12):
        p = (k * DT_S - 1.5) / RAMP_S
        assert decisions[k].ramp_progress == pytest.approx(p, abs=1e-12)
        np.testing.assert_allclose(decisions[k].theta, a + p * (b - a), rtol=0, atol=1e-12)
    # back to straight at step 12 (t = 3.0) from the theta in force there: 0.6 of the way to b
    m = a + 0.6 * (b - a)
    for k in range(12, 26):
        p = min((k * DT_S - 3.0) / RAMP_S, 1.0)  # in full from step 22 (t = 5.5) on
        assert decisions[k].ramp_progress == pytest.approx(p, abs=1e-12)
        np.testing.assert_allclose(decisions[k].theta, m + p * (a - m), rtol=0, atol=1e-12)
    np.testing.assert_allclose(decisions[21].theta, m + 0.9 * (a - m), rtol=0, atol=1e-12)  # not yet in full
