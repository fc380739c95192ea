"""The registry of scenario kinds: every entry is what the rest of the project reads of it, and
the shipped tables and archives carry their own world's situation digest (the recorded migration)."""

import importlib.util
import json
import shutil
import sqlite3
import typing

import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.registry import KINDS, KindError, closed_loop_kinds, scenario_episodes, scenario_kind, world_kind
from adaptive_mpc.sim.situations import load_situations
from tests.conftest import ROOT


def _tool():
    spec = importlib.util.spec_from_file_location("migrate_policy_digest", ROOT / "tools" / "migrate_policy_digest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("kind", list(KINDS))
def test_an_entry_is_keyed_by_its_scenario_models_kind(kind):
    entry = KINDS[kind]
    assert entry.name == kind
    assert typing.get_args(entry.scenario.model_fields["kind"].annotation) == (kind,)
    assert (entry.world is None) == (entry.evaluator is not None)  # a closed loop, or a stand-in for one


def test_the_policy_has_a_section_for_every_world_and_nothing_else():
    assert tuple(load_situations()) == closed_loop_kinds()


def test_a_test_problem_has_no_world():
    assert scenario_kind("synthetic").world is None
    with pytest.raises(KindError, match="no closed loop"):
        world_kind("synthetic")
    with pytest.raises(KindError, match="unknown scenario kind 'tram'"):
        scenario_kind("tram")


def test_episodes_come_from_the_calibration_or_the_worlds_seed():
    urban, highway = load_scenario("urban")[0], load_scenario("highway")[0]
    assert scenario_episodes(urban) == ()
    assert scenario_episodes(highway) == tuple(highway.calibration.episodes or (highway.highway.seed,))
    assert scenario_episodes(highway.model_copy(update={"calibration": highway.calibration.model_copy(
        update={"episodes": None})})) == (highway.highway.seed,)


@pytest.mark.parametrize("kind", closed_loop_kinds())
def test_the_migration_gives_the_shipped_digest_and_refuses_any_other(tmp_path, kind):
    tool = _tool()
    old = tool.all_worlds_digest()
    table, archive = tmp_path / f"{kind}.json", tmp_path / f"{kind}.sqlite"
    shipped = (ROOT / "calibration" / f"{kind}.json").read_text()
    new = json.loads(shipped)["policy_hash"]
    assert new == load_situations()[kind].detection_digest() != old
    table.write_text(shipped.replace(new, old))
    shutil.copy(ROOT / "calibration" / f"{kind}.sqlite", archive)
    with sqlite3.connect(archive) as conn:
        conn.execute("UPDATE meta SET value = ? WHERE key = 'policy_hash'", (json.dumps(old),))
    assert tool.migrate(table, kind) and tool.migrate(archive, kind)
    assert table.read_text() == shipped
    with sqlite3.connect(archive) as conn:
        assert json.loads(conn.execute("SELECT value FROM meta WHERE key = 'policy_hash'").fetchone()[0]) == new
    assert not tool.migrate(table, kind)  # already migrated
    table.write_text(shipped.replace(new, "0" * 64))
    with pytest.raises(ValueError, match="not the all-worlds digest"):
        tool.migrate(table, kind)


def test_every_scenario_model_has_a_registry_entry_and_the_loader_knows_every_kind(tmp_path):
    from adaptive_mpc.scenario import ScenarioError, scenario_models

    assert set(scenario_models()) == set(KINDS)
    assert {entry.scenario for entry in KINDS.values()} == set(scenario_models().values())
    bad = tmp_path / "tram.toml"
    bad.write_text('id = "tram"\nkind = "tram"\n')
    with pytest.raises(ScenarioError, match="'urban', 'synthetic', 'highway', 'parking'"):
        load_scenario(bad)
