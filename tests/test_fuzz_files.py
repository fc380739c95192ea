"""Property-based fuzzing of scenario and table files: every generated variant either loads into a
valid object or is refused with the project's error naming a field, never a traceback."""

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adaptive_mpc.control.weights import THETA_MAX, THETA_MIN, theta_to_weights
from adaptive_mpc.scenario import ScenarioError, load_scenario
from adaptive_mpc.schedule.table import ParetoRow, ParetoTable, TableError, load_table
from tests.conftest import DATA, ROOT
from tests.fuzzing import mutate

BASES = [tomllib.loads(p.read_text()) for p in sorted((ROOT / "scenarios").glob("*.toml"))]
BASES += [tomllib.loads((DATA / "spheres.toml").read_text())]
FUZZ = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

def _finite_numbers(node) -> bool:
    if isinstance(node, float):
        return math.isfinite(node)
    if isinstance(node, dict):
        return all(_finite_numbers(v) for v in node.values())
    if isinstance(node, list | tuple):
        return all(_finite_numbers(v) for v in node)
    return True


def _names_a_field(message: str) -> bool:
    lines = message.splitlines()
    return len(lines) >= 2 and all(line.startswith("  ") and ": " in line for line in lines[1:])


@FUZZ
@given(data=st.data())
def test_fuzzed_scenario_files_load_or_are_refused_naming_a_field(tmp_path_factory, data):
    base = data.draw(st.sampled_from(BASES))
    doc = mutate(data, base)
    path = tmp_path_factory.mktemp("fuzz") / "s.toml"
    try:
        path.write_text(tomli_w.dumps(doc))
    except (TypeError, ValueError, OverflowError):  # not representable in TOML (e.g. a None): nothing to load
        return
    try:
        scenario, digest = load_scenario(path)
    except ScenarioError as exc:
        message = str(exc)
        assert message.startswith(str(path))
        assert _names_a_field(message) or "not valid TOML" in message, message
        return
    dumped = scenario.model_dump()
    assert _finite_numbers(dumped), dumped
    assert len(digest) == 64
    if scenario.kind == "urban":
        ratio = scenario.controller.sample_time_s / scenario.simulation.plant_dt_s
        assert abs(ratio - round(ratio)) < 1e-6
    assert "/" not in scenario.id and ".." not in scenario.id


def _table() -> dict:
    rng = np.random.default_rng(0)
    situations = ["curve", "straight"]

    def objectives():
        return {"J1": float(rng.random()), "J2": float(rng.random()), "J3": float(1 + rng.random())}

    rows = []
    for i in range(4):
        theta = [float(v) for v in THETA_MIN + (THETA_MAX - THETA_MIN) * rng.random(5)]
        rows.append(ParetoRow(theta=theta, weights=theta_to_weights(theta).as_dict(), objectives=objectives(),
                              situations={"curve": {"time_share": 0.4, "objectives": objectives()},
                                          "straight": {"time_share": 0.6, "objectives": None if i == 3 else
                                                       objectives()}},
                              fronts=["run"] if i % 2 else ["run", "curve"]))
    return ParetoTable(scenario_id="urban", scenario_hash="0" * 64, policy_hash="1" * 64,
                       controller={"sample_time_s": 0.1, "horizon_steps": 20, "solver": "rti-gn-daqp"},
                       vehicle={"m_kg": 1093.3, "l_f_m": 1.156}, episodes=[], situations=situations,
                       optimizer="TSEMO-A-VDP", seed=0,
                       budget={"evals": 20}, ideal=[0.0, 0.0, 0.5], reference=[2.0, 0.6, 2.5], evaluations=20,
                       crashes=9, hypervolume=0.3, archive="calibration/urban.sqlite", package_version="0.1.0",
                       rows=rows).model_dump(mode="json")


TABLE = _table()


def _check_table(path: Path) -> None:
    try:
        t = load_table(path)
    except TableError as exc:
        message = str(exc)
        assert message.startswith(str(path)), message
        assert _names_a_field(message) or len(message.splitlines()) == 1, message
        return
    for row in t.rows:
        assert all(THETA_MIN <= v <= THETA_MAX for v in row.theta)
        assert row.weights == theta_to_weights(row.theta).as_dict() or all(
            math.isclose(row.weights[k], v, rel_tol=1e-9) for k, v in theta_to_weights(row.theta).as_dict().items())
        assert set(row.objectives) == set(t.objective_names)
        assert all(math.isfinite(v) for v in row.objectives.values())
    assert 0 <= t.crashes <= t.evaluations and len(t.rows) <= t.evaluations - t.crashes
    assert len(t.objective_names) == len(t.objective_units) == len(t.ideal) == len(t.reference)


@FUZZ
@given(data=st.data())
def test_fuzzed_tables_load_or_are_refused_naming_a_field(tmp_path_factory, data):
    doc = mutate(data, TABLE)
    path = tmp_path_factory.mktemp("fuzz") / "t.json"
    path.write_text(json.dumps(doc))  # NaN and Infinity included, as Python writes them
    _check_table(path)


@settings(max_examples=300, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.one_of(st.binary(max_size=300),
                     st.integers(0, 2000).map(lambda n: json.dumps(TABLE).encode()[:n]),
                     st.binary(max_size=50).map(lambda b: b"SQLite format 3\x00" + b)))
def test_fuzzed_bytes_are_refused_as_tables(tmp_path_factory, raw):
    path = tmp_path_factory.mktemp("fuzz") / "t.json"
    path.write_bytes(raw)
    _check_table(path)


def test_the_unmutated_base_table_loads(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(TABLE))
    assert len(load_table(path).rows) == 4
