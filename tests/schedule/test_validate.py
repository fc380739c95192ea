"""``adaptive-mpc validate``: held-out seeds only, the gain with its bootstrap interval, the best
fixed rows in hindsight, the table's predicted gain, the run cache, and the report."""

import itertools
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule import gains
from adaptive_mpc.schedule import validate as val
from adaptive_mpc.schedule.mission import mission_score
from adaptive_mpc.schedule.scheduler import Scheduler
from adaptive_mpc.schedule.table import shipped_tables_dir
from adaptive_mpc.sim.runner import RunCache

cli = CliRunner()
ROWS = 6


@pytest.fixture(scope="module")
def parking_only(tmp_path_factory):
    """A parking mission and a tables directory with the first rows of the shipped parking table
    (without its refined schedule)."""
    d = tmp_path_factory.mktemp("validate")
    table = json.loads((shipped_tables_dir() / "parking.json").read_text())
    table["rows"] = table["rows"][:ROWS]
    table["schedule"] = None  # its refined rows are not among the first ones: live selection
    table["safe_row"] = None  # nor its safe row
    (d / "tables").mkdir()
    (d / "tables" / "parking.json").write_text(json.dumps(table))
    (d / "park.toml").write_text('name = "park"\n[[legs]]\nscenario = "parking"\n')
    return d


def _validate(d, *args):
    return cli.invoke(app, ["validate", "--mission", str(d / "park.toml"), "--tables", str(d / "tables"),
                            "--workers", "1", "--no-progress", "--json", *args])


def test_validate_reports_the_gain_per_seed_and_leg_and_resumes_from_its_cache(parking_only, tmp_path, monkeypatch):
    out = tmp_path / "report"
    res = _validate(parking_only, "--seeds", "1000-1002", "--no-sensitivity", "--out", str(out))
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["seeds"] == [1000, 1001, 1002]
    assert report["fixed_runs"] == ROWS * 3 and report["scheduled_runs"] == 3
    per_seed = report["per_seed"]
    best = report["best_fixed_rows"]["parking"]
    assert 0 <= best < ROWS
    for r in per_seed:  # the gain is 1 - scheduled / best fixed, on each seed
        if r["scheduled"] is not None:
            assert r["gain"] == pytest.approx(1 - r["scheduled"] / r["best_fixed"])
    leg = report["legs"][0]
    assert leg["name"] == "parking" and leg["rows"] == ROWS and leg["best_fixed_row"] == best
    assert leg["predicted"]["gain"] is not None and leg["predicted"]["gain"] >= 0
    assert {p.name for p in out.iterdir()} >= {"report.md", "report.json", "gains.png", "runs.sqlite"}
    assert "Mission gain" in (out / "report.md").read_text()

    def no_runs(*_):
        raise AssertionError("a cached run was driven again")

    monkeypatch.setattr(val, "_run_task", no_runs)
    again = _validate(parking_only, "--seeds", "1000-1002", "--no-sensitivity", "--out", str(out))
    assert again.exit_code == 0, again.output
    second = json.loads(again.stdout)
    for key in ("per_seed", "legs", "gain", "best_fixed_rows"):
        assert second[key] == report[key]


def test_a_stopped_validation_keeps_its_finished_runs_and_resumes(parking_only, tmp_path, monkeypatch):
    real, calls = val._run_task, []

    def stopped_at_the_fifth(spec, task):
        calls.append(task)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(spec, task)

    monkeypatch.setattr(val, "_run_task", stopped_at_the_fifth)
    res = _validate(parking_only, "--seeds", "1000,1001", "--no-sensitivity", "--out", str(tmp_path))
    assert res.exit_code == 130 and "the same command resumes" in res.output
    cache = RunCache(tmp_path / "runs.sqlite")
    assert cache._db.execute("SELECT count(*) FROM runs").fetchone()[0] == 4
    cache.close()
    monkeypatch.setattr(val, "_run_task", lambda spec, task: calls.append(task) or real(spec, task))
    calls.clear()
    res = _validate(parking_only, "--seeds", "1000,1001", "--no-sensitivity", "--out", str(tmp_path))
    assert res.exit_code == 0, res.output
    assert len(calls) == ROWS * 2 + 2 - 4  # only what the stopped run had not finished


def test_the_sensitivity_grid_schedules_every_setting(parking_only, tmp_path):
    res = _validate(parking_only, "--seeds", "1000", "--out", str(tmp_path))
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    settings = {(s["tolerance"], s["dwell_s"], s["ramp_s"]) for s in report["sensitivity"]}
    default = val.Schedule()  # the scheduler's defaults, in the grid or beside it
    grid = set(itertools.product(val.TOLERANCES, val.DWELLS, val.RAMPS))
    assert settings == grid | {(default.tolerance, default.dwell_s, default.ramp_s)}
    assert len(report["sensitivity"]) == len(settings)
    assert report["sign_stable"] == (len({np.sign(s["median_gain"]) for s in report["sensitivity"]}) == 1)
    assert "Sensitivity" in (tmp_path / "report.md").read_text()


@pytest.mark.parametrize("args, fragment", [
    (["--seeds", "0-2"], "--seeds: 0, 1, 2 trained a table"),
    (["--seeds", "5-3"], "--seeds must be"),
    (["--seeds", "a"], "--seeds must be"),
    (["--seeds", "1000,1000"], "distinct"),
])
def test_calibration_seeds_and_bad_seeds_are_refused_in_one_line(parking_only, tmp_path, args, fragment):
    res = _validate(parking_only, *args, "--no-sensitivity", "--out", str(tmp_path))
    assert res.exit_code == 2
    assert fragment in res.output and "Traceback" not in res.output


def test_the_default_seeds_are_held_out_and_skip_seeds_without_a_start(parking_only):
    settings = val.ValidateSettings(str(parking_only / "park.toml"), str(parking_only / "tables"), episodes=3,
                                    sensitivity=False)
    p = val.plan(settings)
    assert len(p.seeds) == 3 and min(p.seeds) >= val.HELD_OUT_FIRST_SEED
    table_seeds = set(p.runner.tables["parking"].episodes)
    assert not table_seeds & set(p.seeds)
    assert all(s not in p.seeds for s in p.left_out)


def test_bootstrap_median_brackets_the_median():
    rng = np.random.default_rng(1)
    v = rng.normal(0.1, 0.05, 12)
    med, lo, hi = gains.bootstrap_median(v, resamples=4000)
    assert med == pytest.approx(np.median(v)) and lo < med < hi
    assert lo >= v.min() and hi <= v.max()
    assert gains.bootstrap_median([0.2, 0.2, 0.2]) == (0.2, 0.2, 0.2)


def test_best_fixed_rows_is_the_exhaustive_minimum_of_the_mean_mission_score(monkeypatch):
    rng = np.random.default_rng(3)
    arrays = [(rng.uniform(0.1, 1, (n, 4)), rng.uniform(10, 60, (n, 4))) for n in (5, 4, 3)]
    arrays[1][0][2, 1] = np.inf  # a row that crashes on one seed is no baseline
    combo, scores = gains.best_fixed_rows(arrays)

    def mean_score(c):
        return np.mean([mission_score([a[0][r, k] for a, r in zip(arrays, c)], [a[1][r, k] for a, r in zip(arrays, c)])
                        for k in range(4)])

    brute = min((c for c in itertools.product(range(5), range(4), range(3)) if c[1] != 2), key=mean_score)
    assert tuple(combo) == brute
    assert np.mean(scores) == pytest.approx(mean_score(brute))
    monkeypatch.setattr(gains, "EXHAUSTIVE_LIMIT", 0)  # coordinate descent: a local minimum, never a crashing row
    combo2, scores2 = gains.best_fixed_rows(arrays)
    assert combo2[1] != 2 and np.mean(scores2) >= np.mean(scores) - 1e-12


def test_the_shipped_tables_predictions_agree_with_an_independent_count():
    """Each situation's best row against the best single row, by the tables' own numbers, counted
    again through the mission score's own path (``leg_score``) rather than validate's."""
    from adaptive_mpc.schedule.mission import leg_score

    s = Scheduler.from_files()
    for kind, t in s.tables.items():
        world = s.policy.for_world(kind)
        pred = gains.predicted_gain(t, world)

        def measured(row, only=None):
            return {n: (sit.time_share if only is None else 1.0,
                        None if sit.objectives is None else [sit.objectives[j] for j in t.objective_names])
                    for n, sit in row.situations.items() if only is None or n == only}

        per_row = [leg_score(t, world, measured(r)) for r in t.rows]
        best = int(np.argmin(per_row))
        assert pred["best_row"] == best and pred["best_row_score"] == pytest.approx(per_row[best], rel=1e-12)
        oracle = sum(sit.time_share * min(leg_score(t, world, measured(r, n)) for r in t.rows)
                     for n, sit in t.rows[best].situations.items() if sit.time_share > 0)
        assert pred["oracle_score"] == pytest.approx(oracle, rel=1e-12)
        assert 0 < pred["gain"] < 1 and pred["gain"] == pytest.approx(1 - oracle / per_row[best], rel=1e-12)


def test_parse_seeds():
    assert val.parse_seeds("1000-1002,1005") == (1000, 1001, 1002, 1005)
    with pytest.raises(val.ValidateError):
        val.parse_seeds("-3")
