import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import UrbanSimulation


@pytest.fixture(scope="session")
def urban():
    scenario, _ = load_scenario("urban")
    return scenario


@pytest.fixture(scope="session")
def urban_sim(urban):
    return UrbanSimulation(urban)


@pytest.fixture(scope="session")
def default_result(urban_sim):
    return urban_sim.evaluate(urban_sim.default_theta)
