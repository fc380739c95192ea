"""The runtime supervisor under injected faults in the urban closed loop: a row that crashes the
car switched in at a curve, failed solves, a non-finite measurement, a frozen localization. It
catches each within 0.2 s, the run finishes, and where nothing trips it nothing changes."""

import numpy as np
import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.scheduler import Scheduler
from adaptive_mpc.schedule.supervisor import Supervisor, safe_row
from adaptive_mpc.schedule.table import load_table, shipped_tables_dir
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.simulation import make_simulation

CRASHING = [-3.0, 4.0, 4.0, 4.0, 4.0]  # lateral_error at t = 23.9 s when held from the start
REACTION_S = 0.2


@pytest.fixture(scope="module")
def urban():
    scenario, digest = load_scenario("urban")
    table = load_table(shipped_tables_dir() / "urban.json")
    bad = table.rows[0].model_copy(update={"theta": CRASHING, "weights": theta_to_weights(CRASHING).as_dict()})
    table = table.model_copy(update={"rows": [*table.rows, bad], "schedule": None})
    return make_simulation(scenario), scenario, digest, table


def _scheduler(urban, supervise=True, choices=None):
    _, scenario, digest, table = urban

    s = Scheduler({"urban": table}, load_policy()[0], supervise=supervise, choices=choices)
    s.check_scenario(scenario, digest, allow_stale=True)
    s.use("urban")
    return s


def _drive(urban, scheduler, inject=None):
    sim = urban[0]
    decisions = []
    hooks = ([inject] if inject is not None else []) + [lambda ctx: decisions.append(scheduler.update(ctx))]
    out = sim.run(sim.default_theta, hooks=hooks)
    return out, decisions


def test_a_crashing_row_switched_in_at_a_curve_is_caught(urban):
    bad = len(urban[3].rows) - 1
    out, _ = _drive(urban, _scheduler(urban, supervise=False, choices={"urban": {"curve": bad}}))
    assert out.reason == Reason.LATERAL_ERROR  # the fault: unsupervised, the car leaves the lane
    s = _scheduler(urban, choices={"urban": {"curve": bad}})
    out, decisions = _drive(urban, s)
    assert out.reason == Reason.OK, out.detail
    first = s.interventions[0]
    assert first["from_row"] == bad and first["row"] == safe_row(urban[3])
    assert "lateral error" in first["reason"] or "the plan leaves the lane" in first["reason"]
    # the fault is in force once the ramp has brought the bad row's weights in full (1 s after the
    # switch at the curve entry); the supervisor reacts to the plan that then leaves the lane
    switched = next(k for k, d in enumerate(decisions) if d.row == bad)
    in_force = 0.1 * switched + s.ramp_s
    assert first["t_s"] - in_force <= REACTION_S + 1e-9
    assert any(d.intervention and d.row == safe_row(urban[3]) for d in decisions)
    assert np.abs(out.trajectory["e_lat_m"]).max() < s.supervisor.e_lat_max_m


def test_failed_solves_are_caught_and_the_run_goes_on(urban, monkeypatch):
    sim = urban[0]
    real = sim.mpfc.step
    window = range(200, 206)  # six failed solves, 0.6 s
    calls = {"k": -1}

    def failing(state):
        from dataclasses import replace

        calls["k"] += 1
        res = real(state)
        return replace(res, success=False, status="injected") if calls["k"] in window else res

    monkeypatch.setattr(sim.mpfc, "step", failing)
    s = _scheduler(urban)
    out, _ = _drive(urban, s)
    assert out.reason == Reason.OK
    hit = [i for i in s.interventions if "failed MPC solves" in i["reason"]]
    assert hit and hit[0]["severe"] and hit[0]["t_s"] - 0.1 * window[0] <= REACTION_S + 1e-9


def test_a_non_finite_measurement_is_caught_at_once(urban):
    def inject(ctx):
        if ctx.k == 150:
            ctx.state = ctx.state.copy()
            ctx.state[0] = np.nan

    s = _scheduler(urban)
    out, decisions = _drive(urban, s, inject)
    assert out.reason == Reason.OK
    assert s.interventions[0]["reason"] == "non-finite state" and s.interventions[0]["t_s"] == pytest.approx(15.0)
    assert decisions[150].ramp_progress == 1.0  # severe: the safe row's weights at once


def test_a_frozen_localization_is_caught(urban):
    frozen = {}

    def inject(ctx):
        if 300 <= ctx.k < 305:  # 0.5 s of the same pose and speed
            frozen.setdefault("state", ctx.state.copy())
            ctx.state = frozen["state"].copy()

    s = _scheduler(urban)
    out, _ = _drive(urban, s, inject)
    assert out.reason == Reason.OK
    hit = s.interventions[0]
    assert "frozen" in hit["reason"] and hit["t_s"] - 30.0 <= REACTION_S + 1e-9


def test_where_nothing_trips_it_the_supervisor_changes_nothing(urban):
    a, da = _drive(urban, _scheduler(urban))
    b, db = _drive(urban, _scheduler(urban, supervise=False))
    assert not any(d.supervisor for d in da) and [d.row for d in da] == [d.row for d in db]
    assert np.array_equal(a.trajectory["e_lat_m"], b.trajectory["e_lat_m"])


def test_limits_are_checked():
    with pytest.raises(ValueError):
        Supervisor(warn_share=0.9, severe_share=0.5)


def test_interventions_reach_run_json_the_recording_and_review(urban, tmp_path):
    import json

    from typer.testing import CliRunner

    from adaptive_mpc.cli import app

    table = urban[3]
    shipped = load_table(shipped_tables_dir() / "urban.json")
    schedule = shipped.schedule.model_copy(update={"rows": {**shipped.schedule.rows, "curve": len(table.rows) - 1}})
    (tmp_path / "tables").mkdir()
    table.model_copy(update={"schedule": schedule}).save(tmp_path / "tables" / "urban.json")
    (tmp_path / "urb.toml").write_text('name = "urb"\n[[legs]]\nscenario = "urban"\n')
    rrd = tmp_path / "urb.rrd"
    cli = CliRunner()
    res = cli.invoke(app, ["run", "--mission", str(tmp_path / "urb.toml"), "--tables", str(tmp_path / "tables"),
                           "--rerun", str(rrd), "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["crashes"] == 0 and out["supervisor"]["interventions"] >= 1
    assert out["legs"][0]["supervisor"]["interventions"] == out["supervisor"]["interventions"]
    res = cli.invoke(app, ["review", str(rrd), "--json", "--no-open"])
    assert res.exit_code == 0, res.output
    seen = json.loads(res.stdout)["supervisor"]
    assert seen["interventions"] == out["supervisor"]["interventions"] and seen["per_leg"] == {"urban": seen["interventions"]}
    assert "the plan leaves the lane" in seen["reasons"] or "lateral error" in seen["reasons"]
