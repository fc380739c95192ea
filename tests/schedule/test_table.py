"""Pareto tables feed the runtime scheduler: loading validates them fully and names what is wrong."""

import json

import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.schedule.table import TableError, load_table
from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate


@pytest.fixture(scope="module")
def table_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("table")
    s = calibrate(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=12, backend="serial",
                                    out=d / "t.json"))
    return d / "t.json", s.archive


def _broken(tmp_path, table_file, edit) -> str:
    data = json.loads(table_file[0].read_text())
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(TableError) as exc:
        load_table(path)
    return str(exc.value)


def _theta(row, value):
    row["theta"][2] = value
    row["weights"] = theta_to_weights(row["theta"]).as_dict() if -3 <= value <= 4 else row["weights"]


@pytest.mark.parametrize("edit, fragments", [
    (lambda d: _theta(d["rows"][0], 4.5), ["rows.0", "theta[2]", "outside [-3, 4]"]),
    (lambda d: d["rows"][0]["theta"].__setitem__(0, float("nan")), ["rows.0.theta.0", "finite number"]),
    (lambda d: d["rows"][1]["weights"].__setitem__("r_a", 1.0), ["rows.1", "weights.r_a", "not the mapping"]),
    (lambda d: d["rows"][0]["objectives"].__setitem__("J2", float("inf")), ["rows.0.objectives.J2", "finite"]),
    (lambda d: d["rows"][0]["objectives"].__setitem__("J2", -1.0), ["rows.0.objectives.J2", "greater than"]),
    (lambda d: d["rows"][0]["objectives"].pop("J3"), ["rows.0.objectives must have the entries J1, J2, J3"]),
    (lambda d: d.__setitem__("crashes", d["evaluations"] + 1), ["crashes", "exceed evaluations"]),
    (lambda d: d.__setitem__("evaluations", len(d["rows"]) - 1), ["rows, but only"]),
    (lambda d: d.__setitem__("objective_units", ["m/s", "m"]), ["objective_units must have one entry per objective"]),
    (lambda d: d.__setitem__("ideal", d["reference"]), ["reference must exceed ideal"]),
    (lambda d: d.pop("scenario_hash"), ["scenario_hash: Field required"]),
    (lambda d: d.__setitem__("scenario_id", "../x"), ["scenario_id", "pattern"]),
    (lambda d: d.__setitem__("seed", True), ["seed", "valid integer"]),
])
def test_a_broken_table_names_the_field(tmp_path, table_file, edit, fragments):
    msg = _broken(tmp_path, table_file, edit)
    for frag in fragments:
        assert frag in msg, msg


def test_files_that_are_no_table_give_a_message(tmp_path, table_file):
    bad = tmp_path / "latin1.json"
    bad.write_bytes("{'θ': 1}".encode("utf-16"))
    with pytest.raises(TableError, match="not UTF-8"):
        load_table(bad)
    with pytest.raises(TableError, match="is a directory"):
        load_table(tmp_path)
    with pytest.raises(TableError, match="calibration archive"):
        load_table(table_file[1])
    (tmp_path / "half.json").write_text(table_file[0].read_text()[:200])
    with pytest.raises(TableError, match="Invalid JSON"):
        load_table(tmp_path / "half.json")


def test_a_v1_table_or_another_scenario_version_names_the_difference(tmp_path, table_file):
    data = json.loads(table_file[0].read_text())
    v1 = {k: v for k, v in data.items() if k not in ("policy_hash", "controller", "vehicle", "episodes", "situations")}
    v1["schema_version"] = 1
    for row in v1["rows"]:
        row.pop("situations"), row.pop("fronts")
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    with pytest.raises(TableError, match="a schema v1 table; this version reads v3 \\(and v2, upgraded\\)"):
        load_table(tmp_path / "v1.json")
    with pytest.raises(TableError, match="made from another version of scenario 'dtlz2'"):
        load_table(table_file[0], scenario_hash="f" * 64)
    assert load_table(table_file[0], scenario_hash=data["scenario_hash"]).scenario_id == "dtlz2"


@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d.__setitem__("situations", ["curve"]), "rows.0.situations must have the entries curve"),
    (lambda d: d["rows"][0].__setitem__("fronts", ["bends"]), "rows.0.fronts: bends is neither 'run' nor"),
    (lambda d: d["rows"][0].__setitem__("fronts", []), "rows.0.fronts"),
])
def test_situation_rows_are_checked(tmp_path, table_file, edit, fragment):
    msg = _broken(tmp_path, table_file, edit)
    assert fragment in msg, msg


def test_a_v2_table_round_trips(tmp_path):
    s = calibrate(CalibrationSettings(scenario="urban", optimizer="Rand", budget_evals=6, batch_size=6,
                                    backend="serial", out=tmp_path / "u.json"))
    table = load_table(s.table)
    assert table.situations and all(set(r.situations) == set(table.situations) for r in table.rows)
    again = table.save(tmp_path / "again.json")
    assert load_table(again) == table


def _as_v2(data: dict) -> dict:
    """A v3 table's data as a v2 file held it: no spreads, no re-evaluation, no schedule."""
    data = {k: v for k, v in data.items() if k not in ("reevaluation", "schedule")}
    for row in data["rows"]:
        for sit in row["situations"].values():
            sit.pop("se", None)
            sit.pop("episodes", None)
    return data | {"schema_version": 2}


def test_a_v2_table_is_upgraded_on_load_with_unknown_spreads(tmp_path):
    """A v2 table loads as v3, every situation's spread and episodes unknown."""
    from adaptive_mpc.schedule.table import SCHEMA_VERSION, shipped_tables_dir

    path = tmp_path / "v2.json"
    path.write_text(json.dumps(_as_v2(json.loads((shipped_tables_dir() / "parking.json").read_text()))))
    table = load_table(path)
    assert table.schema_version == SCHEMA_VERSION == 3
    assert all(s.se is None and s.episodes is None for r in table.rows for s in r.situations.values())
    table.save(tmp_path / "v3.json")
    again = load_table(tmp_path / "v3.json")
    assert again.rows == table.rows and json.loads((tmp_path / "v3.json").read_text())["schema_version"] == 3
