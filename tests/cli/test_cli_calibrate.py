import json

from typer.testing import CliRunner

from adaptive_mpc.cli import app

runner = CliRunner()
SUMMARY_KEYS = {"evaluations", "crashes", "hypervolume", "steps_used", "overhead_share", "table", "archive"}


def _calibrate(tmp_path, *extra):
    return runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--budget-evals", "12",
                               "--backend", "serial", "--out", str(tmp_path / "t.json"), "--no-progress", *extra])


def test_calibrate_json_summary_and_table_show(tmp_path):
    res = _calibrate(tmp_path, "--json")
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout)
    assert SUMMARY_KEYS <= obj.keys()
    assert obj["evaluations"] == 12 and obj["archive"].endswith("t.sqlite")
    shown = runner.invoke(app, ["table", "show", obj["table"]])
    assert shown.exit_code == 0
    assert "rows from 12 evaluations" in shown.stdout and "J1 [m/s]" in shown.stdout and "θ5" in shown.stdout
    as_json = json.loads(runner.invoke(app, ["table", "show", obj["table"], "--json"]).stdout)
    assert as_json["evaluations"] == 12 and len(as_json["rows"]) >= 1
    assert set(as_json["rows"][0]) == {"theta", "weights", "objectives", "situations", "fronts", "robustness"}


def test_calibrate_refuses_to_overwrite_an_archive(tmp_path):
    assert _calibrate(tmp_path).exit_code == 0
    res = _calibrate(tmp_path)
    assert res.exit_code == 2 and "already exists" in res.output and "--resume" in res.output
    resumed = _calibrate(tmp_path, "--resume", "--json")
    assert resumed.exit_code == 0 and json.loads(resumed.stdout)["evaluations"] == 12


def test_bad_calibrate_arguments_exit_2(tmp_path):
    for args, fragment in [(["--optimizer", "CMA-ES"], "CMA-ES"), (["--backend", "slurm"], "slurm"),
                           (["--scenario", "moon"], "unknown scenario"), (["--overhead-share", "0"], "(0, 1]")]:
        res = runner.invoke(app, ["calibrate", "--budget-evals", "3", "--out", str(tmp_path / "x.json"), *args])
        assert res.exit_code == 2 and fragment in res.output


def test_table_show_names_the_broken_field(tmp_path):
    assert _calibrate(tmp_path).exit_code == 0
    data = json.loads((tmp_path / "t.json").read_text())
    data["rows"][0]["theta"] = [1, 2]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    res = runner.invoke(app, ["table", "show", str(bad)])
    assert res.exit_code == 2 and "rows.0.theta" in res.output
    res = runner.invoke(app, ["table", "show", str(tmp_path / "none.json")])
    assert res.exit_code == 2 and "no such table" in res.output


def test_calibrate_runs_unchanged_on_parking(tmp_path):
    out = tmp_path / "parking.json"
    res = runner.invoke(app, ["calibrate", "--scenario", "parking", "--optimizer", "Rand", "--budget-evals", "2",
                              "--backend", "serial", "--out", str(out), "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout)
    assert obj["evaluations"] == 2
    assert out.exists()


def test_help_shows_the_defaults_that_depend_on_other_options():
    # rich reads "[...]" as markup and drops it: defaults are written in parentheses
    res = runner.invoke(app, ["calibrate", "--help"], env={"COLUMNS": "200"})
    text = " ".join(res.output.split())
    assert "(default: 200 when no --budget-steps is given)" in text
    assert "(default: one per core)" in text


def test_the_default_optimizer_is_the_crash_aware_warped_tsemo(tmp_path):
    """TSEMO-A-VDPF-warp: the measured best on the urban loop at 100 and 300 evaluations (README)."""
    res = runner.invoke(app, ["calibrate", "--scenario", "dtlz2", "--budget-evals", "8", "--backend", "serial",
                              "--out", str(tmp_path / "t.json"), "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    from adaptive_mpc.tuning.archive import Archive

    archive = Archive.read(json.loads(res.stdout)["archive"])
    try:
        assert archive.meta()["optimizer"] == "TSEMO-A-VDPF-warp"
    finally:
        archive.close()


def test_the_resume_command_names_what_differs_from_the_defaults():
    from types import SimpleNamespace

    from adaptive_mpc.cli.calibrate import resume_command
    from adaptive_mpc.tuning.calibrate import CalibrationSettings

    cfg = CalibrationSettings.asked(scenario="dtlz2", optimizer="Grid", levels=4, overhead_share=0.1, time_model=2.5,
                                  start_from_default=True, declared_overhead_s=0.0)
    run = SimpleNamespace(cfg=cfg, files=SimpleNamespace(table="runs/d.json", archive="runs/d.sqlite"))
    cmd = resume_command(run).split()
    assert cmd[:2] == ["adaptive-mpc", "calibrate"] and cmd[-1] == "--resume"
    for flag, value in [("--scenario", "dtlz2"), ("--optimizer", "Grid"), ("--budget-evals", "200"),
                        ("--levels", "4"), ("--overhead-share", "0.1"), ("--time-model", "2.5"),
                        ("--out", "runs/d.json"), ("--archive", "runs/d.sqlite")]:
        assert cmd[cmd.index(flag) + 1] == value, flag
    assert "--start-from-default" in cmd
    assert not {"--backend", "--batch-rule", "--declared-overhead-s", "--workers"} & set(cmd)  # defaults, or no option
    res = CliRunner().invoke(app, ["calibrate", "--help"], env={"COLUMNS": "200"})
    options = {tok.strip(",") for tok in res.output.split() if tok.startswith("--")}
    assert {flag for flag in cmd if flag.startswith("--")} <= options
