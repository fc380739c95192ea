"""What ``run`` reports, from the library: the baseline driven with the default θ held, the gain
over it, the selection in force per leg, and the world a table belongs to."""

import numpy as np
import pytest

from adaptive_mpc.schedule.mission import MissionSettings
from adaptive_mpc.schedule.mission.runner import gain_over
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.table import shipped_table
from adaptive_mpc.sim.situations import PolicyError

URBAN = 'name = "u"\n[[legs]]\nscenario = "urban"\n'


@pytest.mark.parametrize("score, baseline, gain", [
    (0.25, 1.0, 0.75), (0.5, 0.4, -0.25), (None, 0.4, None), (0.3, None, None), (0.3, 0.0, None)])
def test_the_gain_is_the_share_of_the_baseline_saved(score, baseline, gain):
    assert gain_over(score, baseline) == (pytest.approx(gain) if gain is not None else None)


@pytest.fixture(scope="module")
def urban_mission(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "u.toml"
    path.write_text(URBAN)
    return str(path)


def test_the_baseline_holds_each_legs_default_theta_and_the_report_sets_it_beside(urban_mission):
    prepared = MissionSettings(urban_mission).prepare()
    result, base = prepared.run(), prepared.run_baseline()
    leg = base.legs[0]
    held = np.asarray(prepared.mission.legs[0].scenario.controller.default_theta)
    assert leg.mode == "theta" and leg.switches == [] and result.legs[0].mode == "scheduled"
    alone = prepared.runner.run_leg(prepared.mission.legs[0], fixed=held)  # the default theta, held by hand
    assert leg.score == alone.score and leg.outcome.duration_s == alone.outcome.duration_s
    report = prepared.summary(result, base, ["a warning"])
    assert report["baseline"]["score"] == pytest.approx(base.score)
    assert report["gain_over_baseline"] == pytest.approx(1 - result.score / base.score)
    assert report["warnings"] == ["a warning"] and report["selection_by_leg"] == {"urban": "refined"}
    assert report["score"] == pytest.approx(result.score) and report["switches"] == result.switches
    assert "baseline" not in prepared.summary(result)


def test_the_selection_is_named_per_leg_as_in_force(urban_mission):
    assert MissionSettings(urban_mission).prepare().selection() == {"urban": "refined"}
    assert MissionSettings(urban_mission, refined=False).prepare().selection() == {"urban": "live"}
    assert MissionSettings(urban_mission, fixed_rows=("urban=0",)).prepare().selection() == {"urban": "held"}


def test_a_table_finds_its_world_by_its_rules_not_its_scenario_id():
    policy, _ = load_policy()
    for kind in ("urban", "highway", "parking"):
        table = shipped_table(kind)
        assert policy.world_for_table(table) is policy.for_world(kind)
        own = table.model_copy(update={"scenario_id": "my_town"})
        assert policy.world_for_table(own) is policy.for_world(kind)
    with pytest.raises(PolicyError, match="--policy"):
        policy.world_for_table(shipped_table("urban").model_copy(update={"policy_hash": "0" * 64}))
