"""Missions: legs back to back under one scheduler, the mission score against fixed rows, the
recording and review of the schedule, the `run` command, and the refusals of bad input."""

import json
import math
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.control import mpfc as mpfc_module
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.mission import MissionError, MissionRunner, load_mission
from adaptive_mpc.schedule.scheduler import Scheduler, SchedulerError

SHORT = """name = "short"
[[legs]]
scenario = "urban"
[[legs]]
scenario = "parking"
seed = 0
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = tmp_path_factory.mktemp("missions") / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture(scope="module")
def runner(short):
    scheduler = Scheduler.from_files()
    return MissionRunner(load_mission(short), scheduler.tables, scheduler.policy)


@pytest.fixture(scope="module")
def scheduled(runner):
    scheduler = Scheduler.from_files()
    builds = mpfc_module._build.cache_info().misses
    result = runner.run(scheduler)
    return result, mpfc_module._build.cache_info().misses - builds


def test_the_shipped_missions_load():
    tour = load_mission("tour")
    assert [(g.name, g.kind, g.seed) for g in tour.legs] == [("urban", "urban", None), ("highway", "highway", 0),
                                                             ("parking", "parking", 0)]
    unseen = load_mission("tour-unseen")
    assert unseen.legs[0].scenario.id == "urban_ring" and unseen.legs[0].allow_stale
    tracks = load_mission("tracks-unseen")
    assert [(g.scenario.id, g.allow_stale) for g in tracks.legs] == [("urban_ring", True), ("urban_sweep", True)]


def test_the_second_unseen_track_has_another_curvature_mix_and_is_driven():
    """urban_sweep: tighter corners and longer sweepers than urban_ring; its lap finishes with the
    default theta, and every situation of the urban policy occurs on it."""
    from adaptive_mpc.sim.simulation import make_simulation

    ring, _ = load_scenario("urban_ring")
    sweep, _ = load_scenario("urban_sweep")
    radii = {sc.id: sorted({seg.radius_m for seg in sc.road.segments if seg.type == "arc"}) for sc in (ring, sweep)}
    assert min(radii["urban_sweep"]) < min(radii["urban_ring"]) and max(radii["urban_sweep"]) > max(radii["urban_ring"])
    sim = make_simulation(sweep)
    out = sim.run(sim.default_theta)
    result = sim.result(sim.default_theta, [(None, out)], 0.0)
    assert result.feasible, result.reason
    assert {n for n, sit in result.situations.items() if sit.time_share > 0} == {"curve", "straight", "straight_slow"}


def test_a_scheduled_mission_switches_inside_legs_on_one_time_line_without_a_rebuild(scheduled):
    result, builds = scheduled
    assert builds == 0
    assert result.crashes == 0
    urban, parking = result.legs
    assert urban.t0_s == 0 and parking.t0_s == pytest.approx(urban.outcome.duration_s)
    assert {s.to_situation for s in urban.switches} == {"curve", "straight", "straight_slow"}
    assert {s.to_situation for s in parking.switches} >= {"reverse", "final_approach"}
    assert all(s.t_s >= parking.t0_s for s in parking.switches)
    assert parking.switches[0].from_situation is None  # the leg's start: the parking table from step 0
    assert result.switches == sum(len(g.switches) - 1 for g in result.legs)
    assert math.isfinite(result.score) and result.score > 0


def test_the_scheduled_mission_beats_holding_any_of_its_own_rows(runner, scheduled):
    """Switching between the rows it picks scores better than holding, on each leg, whichever one of
    them does best there (the full comparison against every row of the tables is the slow test)."""
    from adaptive_mpc.schedule.mission import mission_score

    result, _ = scheduled
    best = []
    for lr in result.legs:
        held = [runner.run_leg(lr.leg, fixed=row) for row in sorted({s.to_row for s in lr.switches})]
        assert all(not h.crashed for h in held)
        best.append(min(held, key=lambda h: h.score))
    fixed = mission_score([h.score for h in best], [h.outcome.duration_s for h in best])
    assert result.score < fixed, (result.score, fixed)


@pytest.mark.slow
def test_the_scheduled_mission_beats_the_best_fixed_row_of_every_leg(runner, scheduled):
    result, _ = scheduled
    assert result.crashes == 0
    best = []
    for lr in result.legs:
        scores = [runner.run_leg(lr.leg, fixed=row) for row in range(len(runner.tables[lr.leg.kind].rows))]
        feasible = [r for r in scores if math.isfinite(r.score)]
        best.append(min(feasible, key=lambda r: r.score))
    from adaptive_mpc.schedule.mission import mission_score

    fixed = mission_score([r.score for r in best], [r.outcome.duration_s for r in best])
    assert result.score < fixed


def test_a_fixed_row_is_that_rows_theta_for_the_whole_leg(runner):
    result = runner.run(fixed={"urban": 3, "parking": 0})
    urban = result.legs[0]
    w = urban.outcome.trajectory.weights_timeline
    assert np.allclose(w, w[0]) and urban.mode == "row 3" and urban.switches == []
    assert np.allclose(urban.result.theta, runner.tables["urban"].rows[3].theta)
    with pytest.raises(MissionError, match="row 999 is not in its table"):
        runner.run(fixed={"urban": 999, "parking": 0})
    with pytest.raises(MissionError, match="no leg 'city'"):
        runner.run(fixed={"city": 1})


def test_the_recording_shows_the_schedule_and_review_counts_the_switches(runner, tmp_path):
    from adaptive_mpc.viz.recording import RunRecorder, log_mission, mission_blueprint, open_recording
    from adaptive_mpc.viz.review import read_recording, summarize

    recorders = {}

    def hooks(leg, sim):
        recorders[leg.name] = RunRecorder(sim)
        return [recorders[leg.name]]

    result = runner.run(Scheduler.from_files(), hooks=hooks)
    path = tmp_path / "short.rrd"
    rec = open_recording("short", path, blueprint=mission_blueprint())
    log_mission(rec, result, recorders, {k: runner.policy.for_world(k).preferences for k in ("urban", "parking")})
    rec.disconnect()
    recording = read_recording(path)
    summary = summarize(recording)
    assert summary["kind"] == "mission" and not summary["crashed"]
    assert summary["switches"]["total"] == result.switches
    assert summary["switches"]["per_leg"] == {g.leg.name: len(g.switches) - 1 for g in result.legs}
    for name in ("curve", "straight", "reverse", "final_approach"):
        assert f"/schedule/situation/{name}" in recording.entities
    t, rows = recording.scalars("/schedule/row", "sim_time")
    assert t[0] == 0 and t[-1] == pytest.approx(result.duration_s, abs=0.2)  # one continuous time line
    urban_leg = t < result.legs[1].t0_s - 1e-6  # sim_time is stored in whole nanoseconds; steps are 0.1 s apart
    assert set(rows[urban_leg]) == {s.to_row for s in result.legs[0].switches}
    texts = [text for _, text in recording.texts("/schedule/switches")]
    assert any("'straight' -> 'curve'" in text and "importance" in text for text in texts)
    res = CliRunner().invoke(app, ["review", str(path), "--no-open"])
    assert res.exit_code == 0 and f"{result.switches} in all" in res.stdout and "into curve" in res.stdout, res.stdout


def test_a_table_for_another_scenario_or_controller_is_refused_unless_stale_is_allowed(tmp_path):
    scheduler = Scheduler.from_files()
    ring, ring_hash = load_scenario("urban_ring")
    with pytest.raises(SchedulerError, match="made for scenario .urban.: calibrate this one.*--allow-stale"):
        scheduler.check_scenario(ring, ring_hash)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scheduler.check_scenario(ring, ring_hash, allow_stale=True)
    assert any("urban_ring" in str(w.message) for w in caught)
    urban, urban_hash = load_scenario("urban")
    scheduler.check_scenario(urban, urban_hash)  # the shipped table fits its scenario
    with pytest.raises(SchedulerError, match="another version of scenario 'urban'"):
        scheduler.check_scenario(urban, "0" * 64)
    other = urban.model_copy(update={"controller": urban.controller.model_copy(update={"horizon_steps": 30})})
    with pytest.raises(SchedulerError, match="horizon_steps 20 vs 30"):
        scheduler.check_scenario(other, urban_hash, allow_stale=True)


def test_the_unseen_mission_needs_its_explicit_opt_in(tmp_path):
    text = load_mission("tour-unseen").path.read_text().replace("allow_stale = true", "")
    path = tmp_path / "unseen.toml"
    path.write_text(text)
    mission = load_mission(path)
    scheduler = Scheduler.from_files()
    runner = MissionRunner.__new__(MissionRunner)  # the check comes before any leg is built or run
    runner.mission, runner.tables, runner.policy = mission, scheduler.tables, scheduler.policy
    with pytest.raises(SchedulerError, match="urban_ring"):
        runner.run(scheduler)


@pytest.mark.parametrize("text, fragment", [
    ("", "legs: Field required"),
    ('name = "x"\nlegs = []', "legs: List should have at least 1 item"),
    ('name = "x"\n[[legs]]\nscenario = "urban"\nspeed = 3', "legs.0.speed: Extra inputs"),
    ('name = "x"\n[[legs]]\nscenario = "urban"\nseed = 1', "legs.0.seed: the urban loop has no randomness"),
    ('name = "x"\n[[legs]]\nscenario = "highway"\nseed = -1', "legs.0.seed"),
    ('name = "x"\n[[legs]]\nscenario = "highway"\nseed = 1.5', "legs.0.seed"),
    ('name = "x"\n[[legs]]\nscenario = "nowhere"', "legs.0.scenario"),
    ('name = "x"\n[[legs]]\nscenario = "dtlz2"', "legs.0.scenario: 'dtlz2' is a synthetic test problem"),
    ('name = "x"\n[[legs]]\nscenario = "urban"\n[[legs]]\nscenario = "urban"', "legs.1.name: 'urban' names two legs"),
    ('name = "x"\n[[legs]\nscenario = "urban"', "not valid TOML"),
    ('name = "two words"\n[[legs]]\nscenario = "urban"', "name: String should match"),
])
def test_a_malformed_mission_names_the_file_and_the_field(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(MissionError) as exc:
        load_mission(path)
    assert str(path) in str(exc.value) and fragment in str(exc.value), str(exc.value)


def test_an_unknown_mission_name_lists_the_known_ones():
    with pytest.raises(MissionError, match="known missions: tour, tour-unseen"):
        load_mission("grand-tour")


cli = CliRunner()


def test_run_json_reports_legs_situations_and_score(short, tmp_path):
    res = cli.invoke(app, ["run", "--mission", str(short), "--json", "--no-progress",
                           "--rerun", str(tmp_path / "r.rrd"), "--plot", str(tmp_path / "r.png")])
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout)
    assert obj["mission"] == "short" and obj["crashes"] == 0 and obj["mode"] == "ramped"
    assert [g["name"] for g in obj["legs"]] == ["urban", "parking"]
    urban = obj["legs"][0]
    assert set(urban["situations"]) == {"curve", "straight_slow", "straight"}
    assert sum(s["time_share"] for s in urban["situations"].values()) == pytest.approx(1.0)
    assert urban["switches"] == sum(s["switches_into"] for s in urban["situations"].values())
    assert obj["switches"] == sum(g["switches"] for g in obj["legs"])
    total = sum(g["duration_s"] for g in obj["legs"])
    assert obj["score"] == pytest.approx(sum(g["score"] * g["duration_s"] for g in obj["legs"]) / total)
    assert (tmp_path / "r.rrd").stat().st_size > 0 and (tmp_path / "r.png").stat().st_size > 0


def test_run_without_a_table_for_a_legs_kind_names_it(short, tmp_path):
    import shutil

    from adaptive_mpc.schedule.table import shipped_tables_dir

    shutil.copy(shipped_tables_dir() / "urban.json", tmp_path / "urban.json")
    res = cli.invoke(app, ["run", "--mission", str(short), "--tables", str(tmp_path), "--no-progress", "--no-rerun"])
    assert res.exit_code == 2 and "parking legs but no table for that kind (tables: urban)" in res.output, res.output


def test_run_on_the_unseen_track_warns_of_the_borrowed_table():
    res = cli.invoke(app, ["run", "--mission", "tour-unseen", "--json", "--no-progress", "--no-rerun"])
    assert res.exit_code == 0, res.output
    obj = json.loads(res.stdout)
    assert obj["crashes"] == 0 and obj["legs"][0]["scenario"] == "urban_ring"
    assert any("urban_ring" in w and "made for scenario 'urban'" in w for w in obj["warnings"])


def test_run_with_fixed_rows_and_theta(short):
    res = cli.invoke(app, ["run", "--mission", str(short), "--json", "--no-progress", "--no-rerun",
                           "--fixed-row", "urban=3", "--fixed-theta", "parking=1,-1,0,0,1"])
    assert res.exit_code == 0, res.output
    legs = json.loads(res.stdout)["legs"]
    assert [g["mode"] for g in legs] == ["row 3", "theta"] and all(g["switches"] == 0 for g in legs)


@pytest.mark.parametrize("args, fragment", [
    (["--fixed-row", "urban"], "--fixed-row must be LEG=ROW"),
    (["--fixed-row", "city=3"], "no leg 'city'"),
    (["--fixed-row", "urban=500"], "row 500 is not in its table"),
    (["--fixed-theta", "urban=1,2,3"], "--fixed-theta must be 5 comma-separated numbers t1,...,t5, got 3"),
    (["--fixed-theta", "urban=1,2,3,4,9"], "--fixed-theta '1,2,3,4,9': theta[4] (theta5_r_v) = 9 lies outside"),
    (["--fixed-theta", "urban=9,0,0,0,0"], "theta1_q_xy) = 9 lies outside"),
    (["--fixed-row", "urban=1", "--fixed-theta", "urban=1,-1,0,0,1"], "both a fixed row and a fixed theta"),
    (["--instant", "--ramp-s", "2"], "either --ramp-s or --instant"),
    (["--tables", "/nonexistent"], "no such directory of Pareto tables"),
    (["--mission", "grand-tour"], "no mission 'grand-tour'"),
    (["--rerun", "x.txt"], "--rerun"),
])
def test_run_refuses_bad_flags_with_one_line(short, args, fragment):
    res = cli.invoke(app, ["run", "--mission", str(short), "--no-progress", "--no-rerun"] + args
                     if "--rerun" not in args else ["run", "--mission", str(short), "--no-progress"] + args)
    assert res.exit_code == 2, res.output
    assert fragment in res.output, res.output
