"""The Pareto tables shipped in calibration/ load, belong to the shipped scenario files and the
situation policy, were made by the default optimizer, and each has enough feasible rows for the
scheduler to choose from, few of them near-tied under its default tolerance."""


import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.sim.registry import closed_loop_kinds, scenario_seed
from adaptive_mpc.tuning.optimizers import DEFAULT
from tests.conftest import ROOT

CALIBRATION = ROOT / "calibration"
#: evaluations a shipped table rests on at least: the urban loop's calibration is the long one
MIN_EVALS = {"urban": 300}
MIN_EVALS_OF_A_WORLD = 150


@pytest.mark.parametrize("name", closed_loop_kinds())
def test_a_shipped_table_matches_its_scenario_and_policy(name):
    """Every world of the registry ships its table."""
    min_evals = MIN_EVALS.get(name, MIN_EVALS_OF_A_WORLD)
    scenario, digest = load_scenario(name)
    policy, policy_hash = load_policy()
    table = load_table(CALIBRATION / f"{name}.json", scenario_hash=digest)
    assert table.scenario_id == name and table.policy_hash == policy_hash[name]
    assert table.optimizer == DEFAULT and table.evaluations >= min_evals
    assert table.situations == list(policy.for_world(name).names)
    assert table.controller.solver == scenario.controller.solver
    if scenario_seed(scenario) is not None:  # a world with randomness: several episodes
        assert len(table.episodes) >= 3
    assert len(table.rows) >= 5
    for front in ["run", *table.situations]:
        assert any(front in row.fronts for row in table.rows), front


@pytest.mark.parametrize("name", closed_loop_kinds())
def test_the_near_tie_rule_leaves_the_choice_to_the_preference_on_the_shipped_tables(name):
    """Rows within the scheduler's default tolerance of a situation's best achievement count as
    tied, and the tie goes to the row nearest the weights in force. That is meant for near-equal
    rows: on a front that is flat in the preference's achievement a tolerance like 0.02 tied 42 of
    the 66 rows of the highway table's "follow" situation, and the scheduled tour lost to its best
    fixed rows. The default ties at most a tenth of any situation's candidates."""
    from adaptive_mpc.schedule.preference import near_ties
    from adaptive_mpc.schedule.selection import NEAR_TIE, candidate_front

    scenario, digest = load_scenario(name)
    policy, _ = load_policy()
    table = load_table(CALIBRATION / f"{name}.json", scenario_hash=digest)
    for situation, preference in policy.for_world(name).preferences.items():
        rows, y = candidate_front(table, situation, preference)
        tied = len(near_ties(y, preference.importance, preference.aspiration, NEAR_TIE))
        assert 1 <= tied <= max(1, len(rows) // 10), (situation, tied, len(rows))


def test_the_near_tie_tolerance_is_the_largest_on_its_grid_that_keeps_the_rule():
    from adaptive_mpc.schedule.preference import near_ties
    from adaptive_mpc.schedule.selection import NEAR_TIE, candidate_front

    policy, _ = load_policy()
    grid = sorted(m * 10.0 ** e for m in (1, 2, 3, 5, 8) for e in range(-6, 0))
    above = grid[grid.index(next(g for g in grid if abs(g - NEAR_TIE) < 1e-15)) + 1]

    def keeps(tol):
        for name in closed_loop_kinds():
            table = load_table(CALIBRATION / f"{name}.json")
            for situation, preference in policy.for_world(name).preferences.items():
                rows, y = candidate_front(table, situation, preference)
                if len(near_ties(y, preference.importance, preference.aspiration, tol)) > max(1, len(rows) // 10):
                    return False
        return True

    assert keeps(NEAR_TIE) and not keeps(above)
