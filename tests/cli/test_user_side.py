"""What a person reads and types: the version and help, tables that keep units and row numbers,
a situation's front as the scheduler sees it, the scenario catalogue and copies, progress off a
terminal, outputs refused without leaving directories behind, the benchmark's plan."""

import json
import re

import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.selection import refined_for, select_live
from adaptive_mpc.schedule.table import load_table, shipped_tables_dir
from adaptive_mpc.sim.registry import closed_loop_kinds

runner = CliRunner()


def test_version_and_short_help():
    from adaptive_mpc import __version__

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"adaptive-mpc {__version__}"
    res = runner.invoke(app, ["-h"])
    assert res.exit_code == 0 and "adaptive-mpc run" in res.stdout and "Command-line interface" not in res.stdout
    assert runner.invoke(app, ["simulate", "-h"]).exit_code == 0


def test_table_show_numbers_the_rows_and_keeps_units_and_names_off_a_terminal():
    res = runner.invoke(app, ["table", "show", str(shipped_tables_dir() / "urban.json")])
    assert res.exit_code == 0
    lines = res.stdout.splitlines()
    header = next(line for line in lines if "θ1" in line)
    assert "row" in header and "J1 [m/s]" in header and "J3 [m/s²]" in header
    assert "…" not in res.stdout  # nothing cut to 80 columns
    assert "straight_slow" in res.stdout
    table = load_table(shipped_tables_dir() / "urban.json")
    first = next(line for line in lines if re.match(r"^│\s+0 │", line))
    assert f"{table.rows[0].theta[0]:.2f}" in first


@pytest.mark.parametrize("kind,situation", [(kind, situation) for kind in closed_loop_kinds()
                                            for situation in load_policy()[0].for_world(kind).names])
def test_table_show_situation_marks_the_row_the_scheduler_takes_and_why(kind, situation):
    path = shipped_tables_dir() / f"{kind}.json"
    table, world = load_table(path), load_policy()[0].for_world(kind)
    res = runner.invoke(app, ["table", "show", str(path), "--situation", situation, "--json"])
    assert res.exit_code == 0, res.output
    view = json.loads(res.stdout)
    want = table.schedule.rows[situation] if refined_for(table, world) else select_live(
        table, situation, world.preferences[situation], table.schedule.caution if table.schedule else 0.0)
    assert view["choice"]["row"] == want
    assert view["choice"]["how"] == ("refined" if refined_for(table, world) else "live")
    rows = view["rows"]
    assert all(situation in table.rows[r["row"]].fronts or r["chosen"] for r in rows)  # the front only
    scores = [r["score"] for r in rows if r["candidate"]]
    assert scores == sorted(scores)  # candidates by the policy's score, then the rows left out
    assert all(r["excluded"] for r in rows if not r["candidate"] and r["objectives"])
    human = runner.invoke(app, ["table", "show", str(path), "--situation", situation])
    assert human.exit_code == 0 and f"in force: row {want} " in human.stdout and "◀ in force" in human.stdout


def test_a_row_left_out_by_a_reservation_says_which():
    path = shipped_tables_dir() / "urban.json"
    view = json.loads(runner.invoke(app, ["table", "show", str(path), "--situation", "curve", "--json"]).stdout)
    reasons = [r["excluded"] for r in view["rows"] if r["excluded"]]
    assert reasons and all(re.search(r"J1 [\d.]+ > 1 m/s|worst margin", x) for x in reasons)


def test_the_scenario_list_names_scenarios_not_the_policy_and_says_which_tables_fit():
    res = runner.invoke(app, ["scenario", "list", "--json"])
    assert res.exit_code == 0
    found = json.loads(res.stdout)
    names = {s["name"]: s for s in found["scenarios"]}
    assert "situations" not in names and {*closed_loop_kinds(), "urban_ring"} <= set(names)
    assert all(names[kind]["table_fresh"] is True for kind in closed_loop_kinds())  # each world's own scenario
    assert names["urban_ring"]["table_fresh"] is False
    assert {m["name"] for m in found["missions"]} >= {"tour"}
    bad = runner.invoke(app, ["simulate", "--scenario", "situations"])
    assert bad.exit_code == 2 and "--policy" in bad.output and "Traceback" not in bad.output


def test_scenario_copy_writes_a_loadable_copy_with_its_own_id(tmp_path):
    from adaptive_mpc.scenario import load_scenario

    dest = tmp_path / "my_town.toml"
    res = runner.invoke(app, ["scenario", "copy", "urban", str(dest)])
    assert res.exit_code == 0, res.output
    copy, _ = load_scenario(dest)
    original, _ = load_scenario("urban")
    assert copy.id == "my_town" and copy.kind == "urban" and copy.road == original.road
    assert dest.read_text().startswith("# A copy of scenario 'urban'")
    again = runner.invoke(app, ["scenario", "copy", "urban", str(dest)])
    assert again.exit_code == 2 and "--force" in again.output
    assert runner.invoke(app, ["scenario", "copy", "urban", str(tmp_path / "x.toml"), "--id", "urban"]).exit_code == 2
    assert runner.invoke(app, ["scenario", "copy", "urban", str(tmp_path / "y.toml"), "--id", "a b"]).exit_code == 2
    assert runner.invoke(app, ["scenario", "copy", "nope", str(tmp_path / "z.toml")]).exit_code == 2


def test_long_work_reports_progress_lines_off_a_terminal(tmp_path, monkeypatch):
    from adaptive_mpc.cli import progress

    monkeypatch.setattr(progress, "LINE_INTERVAL_S", 0.0)
    res = runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--budget-evals", "6",
                              "--out", str(tmp_path / "t.json")])
    assert res.exit_code == 0, res.output
    lines = [line for line in res.stderr.splitlines() if line.startswith("calibrate Rand:")]
    assert len(lines) >= 2 and "6/6 done (100%)" in lines[-1]


def test_a_refused_run_leaves_no_directory_behind(tmp_path):
    target = tmp_path / "new" / "dir" / "t.rrd"
    res = runner.invoke(app, ["run", "--rerun", str(target), "--plot", str(tmp_path / "p.txt")])
    assert res.exit_code == 2 and "--plot" in res.output
    assert not (tmp_path / "new").exists()


def test_json_numbers_are_tidied():
    from adaptive_mpc.cli.present import tidy

    assert tidy({"a": [60.00000000000001, 0.1 + 0.2], "b": "x", "c": 3}) == {"a": [60.0, 0.3], "b": "x", "c": 3}


def test_benchmark_plan_estimates_without_running(tmp_path):
    res = runner.invoke(app, ["benchmark", "--scenario", "dtlz2", "--optimizers", "Rand,Grid", "--seeds", "3",
                              "--budget-evals", "20", "--out", str(tmp_path / "b"), "--plan", "--json"])
    assert res.exit_code == 0, res.output
    plan = json.loads(res.stdout)
    assert plan["runs"] == 6 and plan["cpu_hours"] > 0 and plan["wall_hours"] <= plan["cpu_hours"]
    assert not (tmp_path / "b").exists()
    human = runner.invoke(app, ["benchmark", "--scenario", "dtlz2", "--optimizers", "Rand", "--seeds", "2",
                                "--budget-evals", "20", "--out", str(tmp_path / "b"), "--plan"])
    assert "2 runs of 20 evaluations each" in " ".join(human.stdout.split())  # wrapped at 80 off a terminal


def test_review_shows_the_result_and_how_to_open_the_file(tmp_path):
    rrd = tmp_path / "s.rrd"
    assert runner.invoke(app, ["simulate", "--scenario", "urban", "--rerun", str(rrd), "--no-progress"]).exit_code == 0
    res = runner.invoke(app, ["review", str(rrd), "--no-open"])
    assert res.exit_code == 0, res.output
    assert re.search(r"J1 [\d.]+ m/s, J2 [\d.]+ m, J3 [\d.]+ m/s²", res.stdout)
    assert f"rerun {rrd}" in res.stdout.replace("\n", "")
    summary = json.loads(runner.invoke(app, ["review", str(rrd), "--no-open", "--json"]).stdout)
    assert summary["result"]["feasible"] is True and set(summary["result"]["objectives"]) == {"J1", "J2", "J3"}


def test_help_names_the_scenarios_and_missions_but_not_the_policy():
    sim = runner.invoke(app, ["simulate", "--help"], env={"COLUMNS": "200"})
    assert sim.exit_code == 0 and "urban_ring" in sim.stdout and "situations" not in sim.stdout
    run = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "200"})
    assert run.exit_code == 0 and "tour-unseen" in run.stdout and "--baseline" in run.stdout


def test_run_scores_against_the_default_theta_and_says_the_scale(tmp_path):
    res = runner.invoke(app, ["run", "--scenario", "urban", "--no-rerun", "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["mission"] == "urban" and [g["name"] for g in d["legs"]] == ["urban"]
    assert d["baseline"]["theta"] == "default" and d["baseline"]["score"] > d["score"] > 0
    assert d["gain_over_baseline"] == pytest.approx(1 - d["score"] / d["baseline"]["score"])
    assert "0 = the fronts' ideal" in d["score_scale"]
    human = runner.invoke(app, ["run", "--scenario", "urban", "--no-rerun", "--no-progress", "--baseline", "none"])
    said = " ".join(human.stdout.split())  # wrapped at 80 off a terminal
    assert human.exit_code == 0 and "1 = its nadir" in said and "default θ held" not in said
    both = runner.invoke(app, ["run", "--scenario", "urban", "--mission", "tour", "--no-rerun"])
    assert both.exit_code == 2 and "not both" in both.output


def test_ones_own_scenario_is_refused_with_the_way_out_then_scheduled_from_its_own_table(tmp_path):
    copy = tmp_path / "my_town.toml"
    assert runner.invoke(app, ["scenario", "copy", "urban", str(copy)]).exit_code == 0
    text = copy.read_text()
    copy.write_text(text.replace("from_m = 300.0\nkmh = 30.0", "from_m = 300.0\nkmh = 40.0"))
    refused = runner.invoke(app, ["run", "--scenario", str(copy), "--no-rerun", "--baseline", "none"])
    assert refused.exit_code == 2
    assert f"calibrate --scenario {copy}" in refused.output.replace("\n", "") and "--allow-stale" in refused.output
    tables = tmp_path / "my-tables"
    cal = runner.invoke(app, ["calibrate", "--scenario", str(copy), "--budget-evals", "4", "--start-from-default",
                              "--no-refine", "--out", str(tables / "urban.json"), "--no-progress"])
    assert cal.exit_code == 0, cal.output
    res = runner.invoke(app, ["run", "--scenario", str(copy), "--tables", str(tables), "--no-rerun", "--json",
                              "--baseline", "none", "--no-progress"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["legs"][0]["scenario"] == "my_town" and d["legs"][0]["reason"] in ("ok", "lateral_error",
                                                                                 "lap_not_completed")
