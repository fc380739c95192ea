import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import make_simulation


@pytest.fixture(scope="session")
def urban():
    scenario, _ = load_scenario("urban")
    return scenario


@pytest.fixture(scope="session")
def urban_sim(urban):
    return make_simulation(urban)


@pytest.fixture(scope="session")
def default_result(urban_sim):
    return urban_sim.evaluate(urban_sim.default_theta)
