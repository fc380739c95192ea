"""What a new user met and should not meet again: one's own table shown by situation, a resume
command that keeps --no-refine, a copy into a place that cannot be written, a seed that cannot
start named with the ones that can, a folder named like a mission, a refusal before any progress."""

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule.table import load_table, shipped_tables_dir

runner = CliRunner()
DATA = Path(__file__).parents[1] / "data"


def test_table_show_by_situation_on_a_table_of_ones_own_scenario(tmp_path):
    table = load_table(shipped_tables_dir() / "urban.json")
    own = table.model_copy(update={"scenario_id": "my_town"})  # what calibrating a copy of the loop writes
    (tmp_path / "urban.json").write_text(own.model_dump_json())
    res = runner.invoke(app, ["table", "show", str(tmp_path / "urban.json"), "--situation", "curve"])
    assert res.exit_code == 0, res.output
    assert "curve" in res.stdout and "no world" not in res.output
    res = runner.invoke(app, ["table", "show", str(tmp_path / "urban.json"), "--situation", "curve", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)


def test_a_table_whose_rules_no_world_has_is_refused_with_the_way_out(tmp_path):
    table = load_table(shipped_tables_dir() / "urban.json")
    (tmp_path / "urban.json").write_text(table.model_copy(update={"policy_hash": "0" * 64}).model_dump_json())
    res = runner.invoke(app, ["table", "show", str(tmp_path / "urban.json"), "--situation", "curve"])
    assert res.exit_code == 2 and "--policy" in res.output and "Traceback" not in res.output


def test_the_resume_command_keeps_no_refine():
    from types import SimpleNamespace

    from adaptive_mpc.cli.calibrate import resume_command
    from adaptive_mpc.tuning.calibrate import CalibrationSettings

    cfg = CalibrationSettings.asked(scenario="urban", declared_overhead_s=0.0)
    run = SimpleNamespace(cfg=cfg, files=SimpleNamespace(table="runs/u.json", archive="runs/u.sqlite"))
    assert "--no-refine" in resume_command(run, refine=False).split()
    assert "--no-refine" not in resume_command(run, refine=True).split()


def test_a_copy_where_nothing_can_be_written_is_one_line_and_leaves_nothing(tmp_path):
    target = "/proc/t.toml"  # no file can be created there, not even by root
    res = runner.invoke(app, ["scenario", "copy", "urban", target])
    assert res.exit_code == 2, res.output
    assert "cannot write there" in res.output and "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    if os.geteuid() != 0:  # a read-only directory, where permissions bind
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        res = runner.invoke(app, ["scenario", "copy", "urban", str(ro / "t.toml")])
        assert res.exit_code == 2 and "cannot write there" in res.output
        assert not list(ro.iterdir())


def test_a_seed_that_cannot_start_names_the_flag_and_seeds_that_can():
    res = runner.invoke(app, ["simulate", "--scenario", "parking", "--seed", "5", "--no-progress"])
    assert res.exit_code == 2
    assert "--seed 5" in res.output and "episodes that can: 6" in res.output


def test_a_folder_named_like_a_mission_does_not_hide_it(tmp_path, monkeypatch):
    from adaptive_mpc.schedule.mission import mission_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "tour").mkdir()  # what validate --out tour leaves
    assert mission_path("tour").is_file() and mission_path("tour").parent.name == "missions"
    (tmp_path / "mine").write_text("not toml at all")
    assert mission_path("mine") == Path("mine")  # an existing file is a path, whatever its name


def test_an_existing_archive_is_refused_before_any_progress(tmp_path):
    out = tmp_path / "s.json"
    args = ["calibrate", "--scenario", str(DATA / "spheres.toml"), "--optimizer", "Rand", "--budget-evals", "2",
            "--backend", "serial", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--resume" in res.output
    assert "calibrate Rand" not in res.output and "0/2" not in res.output


def test_ctrl_c_during_run_says_what_was_left_unwritten(tmp_path, monkeypatch):
    from adaptive_mpc.schedule.mission import PreparedMission

    def interrupted(self, hooks=None, on_leg=None, on_leg_done=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(PreparedMission, "run", interrupted)
    res = runner.invoke(app, ["run", "--no-progress", "--rerun", str(tmp_path / "t.rrd")])
    assert res.exit_code == 130
    assert "stopped by SIGINT" in res.output and not (tmp_path / "t.rrd").exists()


def test_a_legs_progress_ends_at_its_simulated_time_not_the_worlds_allowance(tmp_path):
    mission = tmp_path / "p.toml"
    mission.write_text('name = "p"\n[[legs]]\nscenario = "parking"\nseed = 0\n')
    res = runner.invoke(app, ["run", "--mission", str(mission), "--no-rerun", "--baseline", "none", "--json"])
    assert res.exit_code == 0, res.output
    duration = json.loads(res.stdout)["legs"][0]["duration_s"]
    line = [li for li in res.stderr.splitlines() if li.startswith("parking (parking): ") and "/" in li][-1]
    done, total = line.split(": ")[1].split(" s simulated")[0].split("/")
    assert float(total) == pytest.approx(duration, abs=0.051) and float(done) == float(total)
    assert float(total) < 59.0  # the world allows 60 s; this leg parks in about half


def test_a_cache_that_is_not_one_is_refused_before_any_progress(tmp_path):
    bad = tmp_path / "runs.sqlite"
    bad.write_text("not a database, " * 100)
    res = runner.invoke(app, ["validate", "--cache", str(bad), "--episodes", "1", "--no-sensitivity",
                              "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "not a run cache" in res.output
    assert "validate tour" not in res.output and "Traceback" not in res.output
