"""A selection never changes without a word: a refined schedule made for other preferences and a
margin that no row keeps are warned about, and the run's report says what was in force per leg."""

import json
import warnings
from pathlib import Path

import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.scheduler import Scheduler
from adaptive_mpc.schedule.selection import waived_margins
from adaptive_mpc.schedule.table import shipped_table
from adaptive_mpc.sim.situations import policy_path

SHORT = """name = "short"
[[legs]]
scenario = "urban"
"""


@pytest.fixture(scope="module")
def edited_policy(tmp_path_factory) -> Path:
    """The shipped policy with one urban preference changed (its comfort weight)."""
    text = policy_path().read_text()
    old = "straight = { importance = [0.25, 0.15, 0.6]"
    assert old in text
    path = tmp_path_factory.mktemp("policy") / "situations.toml"
    path.write_text(text.replace(old, "straight = { importance = [0.3, 0.1, 0.6]"))
    return path


def _warnings_of(make) -> tuple[object, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        made = make()
    return made, [str(w.message) for w in caught]


def test_a_schedule_for_other_preferences_is_named_live_and_warned(edited_policy):
    scheduler, said = _warnings_of(lambda: Scheduler.from_files(None, edited_policy))
    assert scheduler.selection["urban"] == "live" and scheduler.selection["highway"] == "refined"
    scheduler.use("urban")
    said += scheduler.warnings
    assert any("urban table's refined schedule was made for other urban preferences" in s for s in said)
    shipped = Scheduler.from_files()
    shipped.use("urban")
    assert shipped.selection["urban"] == "refined" and not any("urban" in s for s in shipped.warnings)


def test_asking_for_live_selection_is_not_warned_about():
    scheduler = Scheduler.from_files(refined=False)
    scheduler.use("urban")
    assert scheduler.selection == dict.fromkeys(scheduler.tables, "live")
    assert not any("refined schedule" in s for s in scheduler.warnings)


def test_a_margin_no_row_keeps_is_found_and_warned():
    policy, _ = load_policy()
    table = shipped_table("parking")
    waived = waived_margins(table, policy.for_world("parking"))
    assert waived and all(best is not None and best < 0.5 for best in waived.values())
    assert waived_margins(shipped_table("highway"), policy.for_world("highway")) == {}  # its rows keep it
    scheduler = Scheduler.from_files()
    scheduler.use("parking")
    assert any("parking: no row keeps the min_margin" in s and "waived" in s for s in scheduler.warnings)


def test_run_json_reports_the_selection_in_force_per_leg(tmp_path, edited_policy):
    mission = tmp_path / "short.toml"
    mission.write_text(SHORT)
    res = CliRunner().invoke(app, ["run", "--mission", str(mission), "--policy", str(edited_policy), "--json",
                                   "--no-progress", "--no-rerun", "--baseline", "none"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["selection"] == "live" and out["selection_by_leg"] == {"urban": "live"}
    assert any("refined schedule was made for other urban preferences" in w for w in out["warnings"])
    res = CliRunner().invoke(app, ["run", "--mission", str(mission), "--json", "--no-progress", "--no-rerun",
                                   "--baseline", "none", "--fixed-row", "urban=0"])
    assert json.loads(res.stdout)["selection_by_leg"] == {"urban": "held"}
