"""The peers (Optuna's samplers) behind the same ask/tell contract, archive and resume."""

import builtins
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.optimizers import make_optimizer

optuna = pytest.importorskip("optuna")


@pytest.mark.parametrize("name", ["Optuna-TPE", "Optuna-NSGAII"])
def test_a_peer_asks_unit_points_reproducibly_and_records_crashes_as_failed_trials(name):
    a, b = make_optimizer(name, 5, seed=3), make_optimizer(name, 5, seed=3)
    xa, xb = a.ask(6), b.ask(6)
    assert xa.shape == (6, 5) and np.all((xa >= 0) & (xa <= 1)) and np.array_equal(xa, xb)
    y = np.column_stack([xa[:, 0], 1 - xa[:, 0], xa[:, 1]])
    ok = np.array([True, False, True, True, False, True])
    a.tell(xa, np.where(ok[:, None], y, np.nan), ok)
    states = [t.state for t in a.study.trials]
    assert states.count(optuna.trial.TrialState.FAIL) == 2 and states.count(optuna.trial.TrialState.COMPLETE) == 4
    done = [t for t in a.study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert np.allclose([t.values for t in done], y[ok])


def test_a_resumed_peer_learns_the_archived_evaluations_as_finished_trials():
    first = make_optimizer("Optuna-TPE", 5, seed=0)
    x = first.ask(4)
    y, ok = np.full((4, 3), 0.5), np.array([True, True, False, True])
    fresh = make_optimizer("Optuna-TPE", 5, seed=0)
    fresh.tell(x, np.where(ok[:, None], y, np.nan), ok)  # nothing asked: a replay
    assert [t.state.name for t in fresh.study.trials] == ["COMPLETE", "COMPLETE", "FAIL", "COMPLETE"]
    assert np.allclose([[t.params[f"x{i}"] for i in range(5)] for t in fresh.study.trials], x)
    assert fresh.ask(2).shape == (2, 5)


def test_tpe_steers_away_from_where_trials_failed():
    """Failed trials teach TPE nothing but the completed ones pull it: after a crash region
    x0 > 0.5 its asks lie mostly below."""
    peer, rng = make_optimizer("Optuna-TPE", 5, seed=1), np.random.default_rng(0)
    x = rng.random((40, 5))
    ok = x[:, 0] <= 0.5
    peer.tell(x, np.where(ok[:, None], x[:, :3], np.nan), ok)
    asked = peer.ask(20)
    assert np.mean(asked[:, 0] > 0.5) < 0.25


def test_calibrate_runs_and_resumes_a_peer(tmp_path):
    args = ["calibrate", "--scenario", "dtlz2", "--optimizer", "Optuna-TPE", "--backend", "serial",
            "--out", str(tmp_path / "t.json"), "--no-progress", "--json"]
    first = CliRunner().invoke(app, args + ["--budget-evals", "16"])
    assert first.exit_code == 0, first.output
    res = CliRunner().invoke(app, args + ["--budget-evals", "24", "--resume"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["evaluations"] == 24 and summary["resumed_evaluations"] == 16 and summary["optimizer"] == "Optuna-TPE"
    assert json.loads((tmp_path / "t.json").read_text())["optimizer"] == "Optuna-TPE"


def test_a_peer_without_optuna_names_the_extra(monkeypatch):
    real_import = builtins.__import__

    def no_optuna(name, *args, **kwargs):
        if name == "optuna" or name.startswith("optuna."):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_optuna)
    with pytest.raises(ConfigError, match=r"pip install 'adaptive-mpc\[peers\]'"):
        make_optimizer("Optuna-TPE", 5, seed=0)


def test_a_peer_starts_from_the_given_points():
    """A start point (the scenario's default theta) is the peer's first trial, as it opens a MOBO
    variant's initial design; the trials after it are the sampler's own."""
    start = np.array([[0.25, 0.5, 0.75, 0.1, 0.9]])
    x = make_optimizer("Optuna-TPE", 5, seed=0, start=start).ask(3)
    np.testing.assert_allclose(x[0], start[0])
    assert not np.allclose(x[1], start[0])
    np.testing.assert_allclose(make_optimizer("Optuna-TPE", 5, seed=0).ask(1)[0], x[1])  # the same draws after it


def test_a_resumed_peer_does_not_start_from_the_given_points_again():
    start = np.array([[0.25, 0.5, 0.75, 0.1, 0.9]])
    resumed = make_optimizer("Optuna-TPE", 5, seed=0, start=start)
    resumed.tell(start, np.array([[0.5, 0.5, 0.5]]), np.array([True]))  # the archived first evaluation
    assert not np.allclose(resumed.ask(1)[0], start[0])
