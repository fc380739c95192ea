import os

import pytest

# a local Ray instance of the tests binds to the loopback address (tuning.executors.LOCAL_RAY_ENV;
# set before any test module imports ray)
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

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
