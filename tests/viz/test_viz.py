"""rerun recordings of runs and calibrations, the review command and the PNG figures."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.loop import RunOutcome
from adaptive_mpc.sim.simulation import make_simulation
from adaptive_mpc.sim.trajectory import Trajectory
from adaptive_mpc.viz.plots import plot_run
from adaptive_mpc.viz.recording import RunRecorder, log_run, open_recording, run_blueprint
from adaptive_mpc.viz.review import RecordingError, read_recording, summarize

runner = CliRunner()
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def said(result) -> str:
    """The command's output with rich's line wrapping undone."""
    return " ".join(result.output.split())


@pytest.fixture(scope="module")
def parking_recording(tmp_path_factory):
    sim = make_simulation(load_scenario("parking")[0])
    theta = sim.default_theta
    recorder = RunRecorder(sim)
    out = sim.run(theta, hooks=[recorder])
    path = tmp_path_factory.mktemp("rrd") / "parking.rrd"
    rec = open_recording("parking test", path, blueprint=run_blueprint())
    log_run(rec, recorder, out, theta, "parking test")
    rec.disconnect()
    return path, out, theta, sim


def test_run_recording_holds_the_world_the_series_and_the_events(parking_recording):
    path, out, _, _ = parking_recording
    rec = read_recording(path)
    for entity in ("/world/map/spots", "/world/obstacles/walls", "/world/obstacles/parked", "/world/goal",
                   "/world/reference", "/world/ego/footprint", "/world/ego/trail", "/world/ego/prediction",
                   "/signals/speed/v", "/signals/speed/v_des", "/signals/lateral/e_lat", "/signals/accel/lateral",
                   "/signals/accel/longitudinal", "/signals/accel/total", "/inputs/a_target",
                   "/inputs/steering_wheel_rate", "/solver/solve_time_ms", "/solver/success", "/events"):
        assert entity in rec.entities, entity
    traj = out.trajectory
    # one prediction per MPC step, one footprint per MPC interval (plus the static styling row)
    assert rec.rows("/world/ego/prediction") == traj.n_mpc + 1
    assert rec.rows("/world/ego/footprint") == traj.n + 1
    # the parking plan has two legs: the reference is logged once per leg
    assert rec.rows("/world/reference") == 2
    ranges = rec.time_ranges()
    assert ranges["step"] == (0, traj.n)
    assert ranges["sim_time"][1] == pytest.approx(traj["t_s"][-1])


def test_logged_values_equal_the_run(parking_recording):
    path, out, theta, _ = parking_recording
    rec, traj = read_recording(path), out.trajectory
    for entity, channel in (("/signals/speed/v", "v_mps"), ("/signals/lateral/e_lat", "e_lat_m"),
                            ("/signals/speed/v_des", "v_des_mps")):
        steps, values = rec.scalars(entity)
        np.testing.assert_array_equal(steps, np.arange(1, traj.n + 1))
        np.testing.assert_allclose(values, traj[channel], rtol=0, atol=0)
    t, _ = rec.scalars("/signals/speed/v", timeline="sim_time")
    np.testing.assert_allclose(t, traj["t_s"], atol=1e-9)
    w = theta_to_weights(theta)
    _, q_xy = rec.scalars("/weights/q_xy")
    _, r_v = rec.scalars("/weights/r_v")
    assert len(q_xy) == traj.n_mpc
    np.testing.assert_allclose(q_xy, w.q_xy)
    np.testing.assert_allclose(r_v, w.r_v)
    _, t1 = rec.scalars("/theta/theta1_q_xy")
    np.testing.assert_allclose(t1, theta[0])
    texts = [t for _, t in rec.texts()]
    assert texts[0].startswith("start:") and texts[-1].startswith("finished")
    assert any(t.startswith("leg 2 of 2") for t in texts)
    assert not summarize(rec)["crashed"]


def test_a_crashed_run_logs_its_crash_and_review_reports_it(tmp_path):
    rrd = tmp_path / "crash.rrd"
    r = runner.invoke(app, ["simulate", "--scenario", "highway", "--theta=-3,-1,0,0,1", "--no-progress", "--json",
                            "--rerun", str(rrd)])
    assert r.exit_code == 0, r.output
    result = json.loads(r.stdout)
    assert result["reason"] == "lateral_error" and result["rerun"] == str(rrd)
    rec = read_recording(rrd)
    errors = [t for level, t in rec.texts() if level == "ERROR"]
    assert errors == [f"crash: lateral_error: {result['detail']}"]
    assert rec.rows("/world/traffic") > 1 and "/world/map/edges" in rec.entities
    r = runner.invoke(app, ["review", str(rrd), "--json", "--no-open"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["kind"] == "run" and summary["crashed"] is True
    assert summary["crash"].startswith("crash: lateral_error")
    assert summary["time_ranges"]["sim_time"][1] == pytest.approx(result["sim_time_s"])
    assert summary["entities"]["/signals/speed/v"] == result["steps"]
    r = runner.invoke(app, ["review", str(rrd), "--no-open"])
    assert r.exit_code == 0 and "lateral_error" in r.stdout


def test_calibration_recording_has_one_point_per_evaluation_also_after_a_resume(tmp_path):
    rrd1, rrd2, png = tmp_path / "c1.rrd", tmp_path / "c2.rrd", tmp_path / "c.png"
    args = ["calibrate", "--scenario", "dtlz2", "--optimizer", "Rand", "--backend", "serial", "--batch-size", "16",
            "--out", str(tmp_path / "t.json"), "--no-progress", "--json"]
    r = runner.invoke(app, [*args, "--budget-evals", "40", "--rerun", str(rrd1), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    summary = summarize(read_recording(rrd1))
    assert summary["kind"] == "calibration"
    assert summary["evaluations"] == s["evaluations"] == 40
    assert summary["crashed_evaluations"] == s["crashes"] > 0
    assert summary["entities"]["/objectives/pareto"] == s["iterations"] == 3
    _, hv = read_recording(rrd1).scalars("/metrics/hypervolume", timeline="iteration")
    assert hv[-1] == pytest.approx(s["hypervolume"]) and np.all(np.diff(hv) >= 0)
    assert png.read_bytes()[:8] == PNG_SIGNATURE
    r = runner.invoke(app, [*args, "--budget-evals", "56", "--resume", "--rerun", str(rrd2)])
    assert r.exit_code == 0, r.output
    assert summarize(read_recording(rrd2))["evaluations"] == json.loads(r.stdout)["evaluations"] == 56


def test_plots_are_valid_pngs_that_depend_on_the_data(tmp_path, parking_recording):
    _, out, _, sim = parking_recording
    full = plot_run(tmp_path / "full.png", out, sim.world, "parking")
    traj = out.trajectory
    first_third = Trajectory(traj.max_steps, traj.max_mpc_steps, traj.horizon_steps)
    first_third.append_plant(traj.plant[: traj.n // 3])
    cut = plot_run(tmp_path / "cut.png", RunOutcome(first_third, out.reason, out.detail, out.duration_s),
                   sim.world, "parking")
    for p in (full, cut):
        assert p.read_bytes()[:8] == PNG_SIGNATURE
        img = mpimg.imread(p)
        assert img.shape[0] > 500 and img.shape[1] > 500
        assert img[..., :3].std() > 0.05  # not a blank canvas
    assert full.stat().st_size != cut.stat().st_size


def test_simulate_plot_option_writes_a_png(tmp_path):
    png = tmp_path / "run.png"
    r = runner.invoke(app, ["simulate", "--scenario", "highway", "--theta=-3,-1,0,0,1", "--no-progress",
                            "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == PNG_SIGNATURE


@pytest.mark.parametrize(("extra", "message"), [
    (["--rerun", "x.txt"], ".rrd file"),
    (["--rerun", "x.rrd", "--rerun-spawn"], "not both"),
    (["--plot", "x.jpg"], ".png"),
])
def test_bad_output_options_are_refused_before_any_work(tmp_path, extra, message):
    r = runner.invoke(app, ["simulate", "--no-progress", *extra])
    assert r.exit_code == 2
    assert message in said(r)


def test_rerun_spawn_without_a_display_is_refused(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    r = runner.invoke(app, ["simulate", "--no-progress", "--rerun-spawn"])
    assert r.exit_code == 2 and "needs a display" in said(r)


def test_review_refuses_a_file_that_is_not_a_recording(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    with pytest.raises(RecordingError, match="bad.rrd"):
        read_recording(bad)
    r = runner.invoke(app, ["review", str(bad), "--no-open"])
    assert r.exit_code == 2 and "bad.rrd" in said(r)
    r = runner.invoke(app, ["review", str(tmp_path / "missing.rrd"), "--no-open"])
    assert r.exit_code == 2 and "missing.rrd: no such file" in said(r)
