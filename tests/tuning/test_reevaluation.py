"""The re-evaluation stage of a calibration: every row of the optimizer's table driven again on
more training episodes, the table resting on those results with their spread; recorded in the
archive, resumable, and skipping episodes on which the world cannot start."""

import json
import math

import numpy as np
import pytest

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.sim.simulation import make_simulation
from adaptive_mpc.tuning.archive import Archive
from adaptive_mpc.tuning.calibrate import DEFAULT_REEVALUATE_EPISODES, Calibration, CalibrationSettings


def _config(tmp_path, scenario, **kw):
    base = dict(scenario=scenario, budget_evals=8, backend="serial", out=tmp_path / f"{scenario}.json",
                declared_overhead_s=0.1)
    return CalibrationSettings(**(base | kw))


def test_the_table_rests_on_the_reevaluation_and_skips_episodes_that_cannot_start(tmp_path):
    """Parking from the default theta, each row re-evaluated on 6 episodes: seed 5 leaves no parking
    plan, so the episodes are 0-4 and 6; the rows' objectives are those of the re-evaluation."""
    cfg = _config(tmp_path, "parking", budget_evals=5, start_from_default=True, reevaluate_episodes=6)
    run = Calibration(cfg)
    summary = run.run()
    table = load_table(cfg.out)
    assert table.reevaluation is not None and table.reevaluation.episodes == [0, 1, 2, 3, 4, 6]
    assert table.episodes == [0, 1, 2, 3, 4, 6] and summary.reevaluation_episodes == 6
    assert summary.reevaluated_rows == table.reevaluation.candidates >= 1
    assert len(table.rows) == table.reevaluation.candidates - table.reevaluation.crashed
    sc = load_scenario("parking")[0]
    six = sc.model_copy(update={"calibration": sc.calibration.model_copy(update={"episodes": [0, 1, 2, 3, 4, 6]})})
    sim = make_simulation(six)
    row = table.rows[0]
    direct = sim.evaluate(np.array(row.theta))
    np.testing.assert_allclose([row.objectives[k] for k in table.objective_names], direct.objectives, rtol=1e-12)
    for name, sit in row.situations.items():
        assert sit.episodes == direct.situations[name].episodes <= 6
        if sit.episodes >= 2:
            np.testing.assert_allclose(list(sit.se.values()), direct.situations[name].se, rtol=1e-12)
    archive = Archive.read(cfg.out.with_suffix(".sqlite"))
    assert len(archive.reevaluations([0, 1, 2, 3, 4, 6])) == table.reevaluation.candidates
    archive.close()


def test_a_stopped_reevaluation_resumes_with_the_rows_it_had_not_done(tmp_path):
    cfg = _config(tmp_path, "highway", optimizer="Rand", seed=2, batch_size=8, reevaluate_episodes=0)
    first = Calibration(cfg).run()
    assert first.pareto_points >= 2 and load_table(cfg.out).reevaluation is None
    seen = []

    def stop_after_one(done, total, episodes):
        seen.append(done)
        if done == 1:
            run.request_stop()

    resumed = CalibrationSettings(**{**cfg.__dict__, "resume": True, "reevaluate_episodes": 2})
    run = Calibration(resumed, on_reevaluation=stop_after_one)
    stopped = run.run()
    assert stopped.stopped and stopped.reevaluated_rows == 1
    assert load_table(cfg.out).reevaluation is None  # the optimizer's table until every row is done
    seen.clear()
    again = Calibration(resumed, on_reevaluation=lambda done, total, episodes: seen.append((done, total)))
    final = again.run()
    assert seen[0] == (1, first.pareto_points)  # the first row came from the archive
    assert final.reevaluated_rows == first.pareto_points and not final.stopped
    table = load_table(cfg.out)
    assert table.reevaluation.episodes == [0, 1] and table.reevaluation.candidates == first.pareto_points
    assert final.evaluations == first.evaluations  # the optimizer's budget was not spent again


def test_worlds_without_episodes_are_not_reevaluated(tmp_path):
    assert DEFAULT_REEVALUATE_EPISODES >= 10
    with pytest.raises(ConfigError, match="no episode randomness"):
        Calibration(_config(tmp_path, "urban", reevaluate_episodes=3))
    run = Calibration(_config(tmp_path, "dtlz2", budget_evals=4))
    assert run.reevaluation == ()
    run.run()
    assert load_table(tmp_path / "dtlz2.json").reevaluation is None
    with pytest.raises(ConfigError, match="reevaluate_episodes"):
        _config(tmp_path, "highway", reevaluate_episodes=-1)


def test_the_cli_reports_the_reevaluation(tmp_path):
    from typer.testing import CliRunner

    from adaptive_mpc.cli import app

    res = CliRunner().invoke(app, ["calibrate", "--scenario", "parking", "--budget-evals", "3", "--start-from-default",
                                   "--reevaluate-episodes", "2", "--backend", "serial", "--out",
                                   str(tmp_path / "p.json"), "--no-progress", "--json", "--no-refine"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["reevaluation_episodes"] == 2 and summary["reevaluated_rows"] >= 1
    assert math.isfinite(summary["hypervolume"]) and summary["refinement"] is None
