import os
from pathlib import Path

import pytest

# tests/ mirrors src/adaptive_mpc (tests/sim, tests/tuning, ...); every folder is a package, so a
# test module reaches the repository and tests/data through these, never through its own __file__
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"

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


def highway_env_kinds() -> tuple[str, ...]:
    """The registry's worlds that drive highway-env's car (``sim.worlds.hwenv``), in registry order:
    what tests of highway-env's environments and the fast traffic path run on."""
    from adaptive_mpc.sim.registry import KINDS, closed_loop_kinds
    from adaptive_mpc.sim.worlds.hwenv import HIGHWAY_ENV_CAR

    return tuple(kind for kind in closed_loop_kinds()
                 if KINDS[kind].vehicle is not None and KINDS[kind].vehicle() is HIGHWAY_ENV_CAR)
