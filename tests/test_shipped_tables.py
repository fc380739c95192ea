"""The Pareto tables shipped in calibration/ load, belong to the shipped scenario files and the
situation policy, were made by the default optimizer, and each has enough feasible rows for the
scheduler to choose from."""

from pathlib import Path

import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.situation import load_policy
from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.tuning.optimizers import DEFAULT

CALIBRATION = Path(__file__).parents[1] / "calibration"


@pytest.mark.parametrize("name, min_evals", [("urban", 300), ("highway", 150), ("parking", 150)])
def test_a_shipped_table_matches_its_scenario_and_policy(name, min_evals):
    scenario, digest = load_scenario(name)
    policy, policy_hash = load_policy()
    table = load_table(CALIBRATION / f"{name}.json", scenario_hash=digest)
    assert table.scenario_id == name and table.policy_hash == policy_hash
    assert table.optimizer == DEFAULT and table.evaluations >= min_evals
    assert table.situations == list(policy.for_world(name).names)
    assert table.controller.solver == scenario.controller.solver
    if name != "urban":
        assert len(table.episodes) >= 3
    assert len(table.rows) >= 5
    for front in ["run", *table.situations]:
        assert any(front in row.fronts for row in table.rows), front
