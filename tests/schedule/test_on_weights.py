"""When the scheduler's ``on_weights`` callback fires, and with what: the behaviour that the
``Scheduler`` docstring and docs/concepts/scheduling.md describe, recorded call by call."""

import numpy as np
import pytest

from adaptive_mpc import Scheduler, StepContext, theta_to_weights

DT_S = 0.25  # a sample time that is exact in binary, so the ramp's steps are exact too
STRAIGHT = {"curvature_preview_max_per_m": 0.0, "speed_limit_kmh": 50.0}
CURVE = {"curvature_preview_max_per_m": 0.05, "speed_limit_kmh": 50.0}
NAMES = {"q_xy", "q_psi", "q_a", "r_a", "r_omega", "r_v", "p_xy", "p_psi", "p_a"}


class _Controller:
    """Stands in for the project's MPFC in the step context: counts ``set_weights``."""

    def __init__(self):
        self.calls = 0

    def set_weights(self, weights):
        self.calls += 1


def _drive(scheduler, signals_by_step, mpfc=None):
    """Decisions of ``update`` over steps with these signals; the curve from step 8 on."""
    scheduler.use("urban")
    return [scheduler.update(StepContext(k=k, t_s=k * DT_S, v_mps=10.0, v_des_mps=10.0, e_lat_m=0.0,
                                         signals=signals, mpfc=mpfc))
            for k, signals in enumerate(signals_by_step)]


def _steps(n=24, curve_from=8):
    return [STRAIGHT if k < curve_from else CURVE for k in range(n)]


def test_on_weights_fires_at_the_start_and_at_every_ramp_step_after_a_switch_and_never_otherwise():
    calls = []  # (the step it fired in, its argument)
    mpfc = _Controller()
    s = Scheduler.from_files(on_weights=lambda named: calls.append((ctx.k, named)), ramp_s=1.0, dwell_s=0.0)
    s.use("urban")
    decisions = []
    for k, signals in enumerate(_steps()):
        ctx = StepContext(k=k, t_s=k * DT_S, v_mps=10.0, v_des_mps=10.0, e_lat_m=0.0, signals=signals, mpfc=mpfc)
        decisions.append(s.update(ctx))
    assert decisions[0].situation == "straight" and decisions[8].situation == "curve" and decisions[8].switched
    straight, curve = decisions[0].row, decisions[8].row
    assert straight != curve
    # the start (in full), then one call per step of the 1 s ramp after the switch step: 4 at 0.25 s
    assert [k for k, _ in calls] == [0, 9, 10, 11, 12]
    assert mpfc.calls == 0  # with on_weights, the step context's controller is left alone
    for k, named in calls:
        assert set(named) == NAMES and named == decisions[k].named_weights
    rows = s.tables["urban"].rows
    assert calls[0][1] == theta_to_weights(rows[straight].theta).as_dict()
    assert calls[-1][1] == pytest.approx(theta_to_weights(rows[curve].theta).as_dict(), rel=1e-12)
    thetas = [decisions[k].theta for k, _ in calls[1:]]
    start, end = np.array(rows[straight].theta), np.array(rows[curve].theta)
    for a, theta in zip((0.25, 0.5, 0.75, 1.0), thetas, strict=True):  # linear in theta (log10 weights)
        assert np.allclose(theta, start + a * (end - start))
    assert calls[1][1] is not calls[2][1]  # a new dict each time


def test_with_instant_it_fires_once_per_switch_at_the_switch_step():
    calls = []
    s = Scheduler.from_files(on_weights=calls.append, instant=True, dwell_s=0.0)
    decisions = _drive(s, _steps())
    assert len(calls) == 2 and calls[1] == decisions[8].named_weights


def test_a_change_held_for_its_dwell_time_hands_nothing_over():
    calls = []
    s = Scheduler.from_files(on_weights=calls.append, dwell_s=100.0)
    decisions = _drive(s, _steps())
    assert len(calls) == 1 and all(d.situation == "straight" for d in decisions)
    assert "held for its dwell time" in decisions[8].why


def test_use_starts_afresh_and_hands_the_start_row_over_in_full():
    calls = []
    s = Scheduler.from_files(on_weights=calls.append, dwell_s=0.0)
    _drive(s, _steps(12))  # ends half way through the ramp to the curve row
    n = len(calls)
    d = _drive(s, [STRAIGHT])[0]  # use("urban") again: a start
    assert d.switched and d.ramp_progress == 0 and len(calls) == n + 1 and calls[-1] == d.named_weights


def test_without_on_weights_the_controller_gets_set_weights_at_every_step():
    mpfc = _Controller()
    s = Scheduler.from_files(dwell_s=0.0)
    _drive(s, _steps(), mpfc=mpfc)
    assert mpfc.calls == 24


def test_a_severe_anomaly_hands_the_safe_rows_weights_over_once():
    from adaptive_mpc import load_scenario

    calls = []
    s = Scheduler.from_files(on_weights=calls.append)
    s.check_scenario(*load_scenario("urban"))  # the crash limit of lateral error: 1.5 m
    s.use("urban")
    decisions = [s.update(StepContext(k=k, t_s=k * DT_S, v_mps=10.0, v_des_mps=10.0, signals=STRAIGHT,
                                      e_lat_m=0.0 if k < 2 else 1.3))  # beyond 0.85 of the limit: severe
                 for k in range(8)]
    assert decisions[2].intervention and decisions[2].row == s.safe_rows["urban"]
    assert len(calls) == 2 and calls[1] == decisions[2].named_weights  # the start, then the safe row at once
    assert all(not d.intervention for d in decisions[3:])  # held, nothing more handed over
