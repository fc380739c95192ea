import json

from typer.testing import CliRunner

from adaptive_mpc.cli import app

runner = CliRunner()
KEYS = {"scenario", "theta", "feasible", "reason", "objectives", "steps", "wall_time_s", "solve_time_ms"}


def _run(*args):
    return runner.invoke(app, list(args))


def test_simulate_json_is_exactly_one_object():
    res = _run("simulate", "--scenario", "urban", "--json", "--no-progress")
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    obj = json.loads(lines[0])
    assert KEYS <= obj.keys()
    assert obj["scenario"] == "urban" and obj["feasible"] is True and obj["reason"] == "ok"
    assert set(obj["objectives"]) == {"J1", "J2", "J3"}
    assert obj["objectives"]["J2"] < 0.3
    assert set(obj["solve_time_ms"]) == {"median", "p99"}
    assert obj["steps"] > 8000
    assert obj["solver"] == "rti-gn-daqp" and obj["codegen"].startswith(("compiled (", "interpreted ("))


def test_simulate_crash_has_null_objectives():
    res = _run("simulate", "--theta=-3,0.5,0.5,0.5,0.5", "--json", "--no-progress")
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout)
    assert obj["feasible"] is False and obj["reason"] == "lateral_error" and obj["objectives"] is None


def test_simulate_human_output_shows_objectives():
    res = _run("simulate", "--no-progress")
    assert res.exit_code == 0
    assert "J2 lateral RMS" in res.stdout and "feasible" in res.stdout


def test_bad_theta_exits_nonzero_naming_the_problem():
    for theta, fragment in [("1,2,3", "--theta must be 5 comma-separated numbers"), ("1,2,3,4,nan", "theta[4]"),
                            ("0,0,0,0,7", "--theta '0,0,0,0,7': theta[4] (theta5_r_v) = 7 lies outside [-3, 4]"),
                            ("a,b,c,d,e", "comma-separated")]:
        res = _run("simulate", "--theta", theta, "--json")
        assert res.exit_code != 0
        assert fragment in res.output
        assert res.stdout.strip() == ""


def test_negative_theta_value_after_a_space_is_accepted():
    res = _run("simulate", "--theta", "-3,0.5,0.5,0.5,0.5", "--json", "--no-progress")
    assert res.exit_code == 0, res.output


def test_malformed_scenario_exits_nonzero_naming_the_field(tmp_path):
    from adaptive_mpc.scenario import resolve_scenario_path

    bad = tmp_path / "bad.toml"
    bad.write_text(resolve_scenario_path("urban").read_text().replace("lane_width_m = 3.5", "lane_width_m = -3.5"))
    res = _run("simulate", "--scenario", str(bad), "--json")
    assert res.exit_code != 0
    assert "road.lane_width_m" in res.output
    assert res.stdout.strip() == ""


def test_unknown_solver_is_refused():
    res = _run("simulate", "--solver", "snopt")
    assert res.exit_code != 0 and "snopt" in res.output


def test_simulate_of_every_world_with_episodes_gives_the_same_json_object():
    from adaptive_mpc.scenario import load_scenario
    from adaptive_mpc.sim.registry import closed_loop_kinds, scenario_seed

    episodic = [k for k in closed_loop_kinds() if scenario_seed(load_scenario(k)[0]) is not None]
    assert episodic
    for name in episodic:
        res = _run("simulate", "--scenario", name, "--json", "--no-progress", "--seed", "3")
        assert res.exit_code == 0, res.output
        obj = json.loads(res.stdout)
        assert KEYS <= obj.keys()
        assert obj["scenario"] == name and obj["seed"] == 3
        assert obj["feasible"] is True, obj["detail"]
        assert set(obj["objectives"]) == {"J1", "J2", "J3"}


def test_simulate_refuses_seed_on_urban_and_synthetic_scenarios():
    res = _run("simulate", "--seed", "1", "--no-progress")
    assert res.exit_code == 2 and "--seed" in res.output
    res = _run("simulate", "--scenario", "dtlz2", "--no-progress")
    assert res.exit_code == 2 and "synthetic" in res.output
