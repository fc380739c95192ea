"""The peers (Optuna's samplers, Ax) behind the same ask/tell contract, archive and resume."""

import builtins
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.tuning.optimizers import make_optimizer
from tests.extras import needs, optimizer_params


@needs("optuna")
@pytest.mark.parametrize("name", ["Optuna-TPE", "Optuna-NSGAII"])
def test_a_peer_asks_unit_points_reproducibly_and_records_crashes_as_failed_trials(name):
    a, b = make_optimizer(name, 5, seed=3), make_optimizer(name, 5, seed=3)
    xa, xb = a.ask(6), b.ask(6)
    assert xa.shape == (6, 5) and np.all((xa >= 0) & (xa <= 1)) and np.array_equal(xa, xb)
    y = np.column_stack([xa[:, 0], 1 - xa[:, 0], xa[:, 1]])
    ok = np.array([True, False, True, True, False, True])
    a.tell(xa, np.where(ok[:, None], y, np.nan), ok)
    states = [t.state.name for t in a.study.trials]
    assert states.count("FAIL") == 2 and states.count("COMPLETE") == 4
    done = [t for t in a.study.trials if t.state.name == "COMPLETE"]
    assert np.allclose([t.values for t in done], y[ok])


@needs("optuna")
def test_a_resumed_peer_learns_the_archived_evaluations_as_finished_trials():
    first = make_optimizer("Optuna-TPE", 5, seed=0)
    x = first.ask(4)
    y, ok = np.full((4, 3), 0.5), np.array([True, True, False, True])
    fresh = make_optimizer("Optuna-TPE", 5, seed=0)
    fresh.tell(x, np.where(ok[:, None], y, np.nan), ok)  # nothing asked: a replay
    assert [t.state.name for t in fresh.study.trials] == ["COMPLETE", "COMPLETE", "FAIL", "COMPLETE"]
    assert np.allclose([[t.params[f"x{i}"] for i in range(5)] for t in fresh.study.trials], x)
    assert fresh.ask(2).shape == (2, 5)


@needs("optuna")
def test_tpe_steers_away_from_where_trials_failed():
    """Failed trials teach TPE nothing but the completed ones pull it: after a crash region
    x0 > 0.5 its asks lie mostly below."""
    peer, rng = make_optimizer("Optuna-TPE", 5, seed=1), np.random.default_rng(0)
    x = rng.random((40, 5))
    ok = x[:, 0] <= 0.5
    peer.tell(x, np.where(ok[:, None], x[:, :3], np.nan), ok)
    asked = peer.ask(20)
    assert np.mean(asked[:, 0] > 0.5) < 0.25


@needs("optuna")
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


@needs("optuna")
def test_a_peer_starts_from_the_given_points():
    """A start point (the scenario's default theta) is the peer's first trial, as it opens a MOBO
    variant's initial design; the trials after it are the sampler's own."""
    start = np.array([[0.25, 0.5, 0.75, 0.1, 0.9]])
    x = make_optimizer("Optuna-TPE", 5, seed=0, start=start).ask(3)
    np.testing.assert_allclose(x[0], start[0])
    assert not np.allclose(x[1], start[0])
    np.testing.assert_allclose(make_optimizer("Optuna-TPE", 5, seed=0).ask(1)[0], x[1])  # the same draws after it


@needs("optuna")
def test_a_resumed_peer_does_not_start_from_the_given_points_again():
    start = np.array([[0.25, 0.5, 0.75, 0.1, 0.9]])
    resumed = make_optimizer("Optuna-TPE", 5, seed=0, start=start)
    resumed.tell(start, np.array([[0.5, 0.5, 0.5]]), np.array([True]))  # the archived first evaluation
    assert not np.allclose(resumed.ask(1)[0], start[0])


def _crash_region_data(n=40, seed=0):
    """Points of the unit box that crash where x0 > 0.5 (a crashed run got the further the smaller
    x0), finished runs the better the closer they come (as on the urban loop: the best weights lie
    at the crash boundary), with a margin growing away from it."""
    x = np.random.default_rng(seed).random((n, 5))
    ok = x[:, 0] <= 0.5
    y = np.where(ok[:, None], np.column_stack([1 - x[:, 0], x[:, 1], 1 - x[:, 1]]), np.nan)
    steps = np.where(ok, 1000.0, 1000.0 * (1.5 - x[:, 0]))
    margin = np.where(ok, 0.5 - x[:, 0] + 0.05, np.nan)
    return x, y, ok, steps, margin


@needs("optuna")
def test_pruned_tpe_tells_a_crash_as_a_pruned_trial_also_on_resume():
    peer = make_optimizer("Optuna-TPE-pruned", 5, seed=0)
    x = peer.ask(3)
    ok = np.array([True, False, True])
    peer.tell(x, np.where(ok[:, None], np.full((3, 3), 0.5), np.nan), ok)
    fresh = make_optimizer("Optuna-TPE-pruned", 5, seed=0)
    fresh.tell(x, np.where(ok[:, None], np.full((3, 3), 0.5), np.nan), ok)  # a replay
    for study in (peer.study, fresh.study):
        assert [t.state.name for t in study.trials] == ["COMPLETE", "PRUNED", "COMPLETE"]


@needs("optuna")
def test_constrained_tpe_tells_the_signed_distance_to_the_crash_boundary():
    """A finished run is feasible by its margin, a crashed one violates by its progress short of a
    full run (the finished runs' median steps), also for a resumed run's replayed trials."""
    peer = make_optimizer("Optuna-cTPE", 5, seed=0)
    x = peer.ask(3)
    ok = np.array([True, False, True])
    y = np.where(ok[:, None], np.full((3, 3), 0.25), np.nan)
    steps, margin = np.array([1000.0, 400.0, 1000.0]), np.array([0.3, np.nan, 0.8])
    peer.tell(x, y, ok, steps, margin)
    replayed = make_optimizer("Optuna-cTPE", 5, seed=0)
    replayed.tell(x, y, ok, steps, margin)
    for study in (peer.study, replayed.study):
        trials = study.trials
        assert all(t.state.name == "COMPLETE" for t in trials)
        np.testing.assert_allclose([t.constraints["g"] for t in trials], [-0.3, 0.6, -0.8])
        assert trials[1].values == [1.0, 1.0, 1.0] and trials[0].values == [0.25] * 3
        assert len(study.best_trials) >= 1 and all(t.number != 1 for t in study.best_trials)


@needs("optuna")
@pytest.mark.parametrize("name", ["Optuna-TPE-pruned", "Optuna-cTPE"])
def test_crash_aware_tpe_avoids_the_crash_region_more_than_failed_trials_do(name):
    """Told where crashes are, TPE's asks keep out of x0 > 0.5 more than when crashes are failed
    trials it never reads (same data, same seeds)."""
    shares = {}
    for peer_name in ("Optuna-TPE", name):
        share = []
        for seed in range(3):
            peer = make_optimizer(peer_name, 5, seed=seed)
            peer.tell(*_crash_region_data(seed=seed))
            share.append(np.mean(peer.ask(30)[:, 0] > 0.5))
        shares[peer_name] = float(np.mean(share))
    assert shares[name] < shares["Optuna-TPE"], shares


@needs("ax")
@pytest.mark.parametrize("name", ["Ax", "Ax-constrained"])
def test_ax_asks_unit_points_reproducibly_and_tells_crashes_as_its_docs_say(name):
    a, b = make_optimizer(name, 5, seed=3), make_optimizer(name, 5, seed=3)
    xa, xb = a.ask(4), b.ask(4)
    assert xa.shape == (4, 5) and np.all((xa >= 0) & (xa <= 1)) and np.array_equal(xa, xb)
    ok = np.array([True, False, True, True])
    y = np.where(ok[:, None], xa[:, :3], np.nan)
    a.tell(xa, y, ok, np.array([100.0, 30.0, 100.0, 100.0]), np.array([0.4, np.nan, 0.2, 0.9]))
    trials = a.client._experiment.trials
    data = a.client._experiment.lookup_data().df
    if name == "Ax":
        assert [trials[i].status.name for i in range(4)] == ["COMPLETED", "FAILED", "COMPLETED", "COMPLETED"]
        assert set(data["metric_name"]) == {"y0", "y1", "y2"}
    else:  # the crash completes with the signed distance alone
        assert all(trials[i].status.name == "COMPLETED" for i in range(4))
        crashed = data[data["trial_index"] == 1]
        assert list(crashed["metric_name"]) == ["g"] and float(crashed["mean"].iloc[0]) == pytest.approx(-0.7)
        g = data[data["metric_name"] == "g"].sort_values("trial_index")["mean"].to_numpy()
        np.testing.assert_allclose(g, [0.4, -0.7, 0.2, 0.9])
    row = data[(data["trial_index"] == 2) & (data["metric_name"] == "y1")]
    assert float(row["mean"].iloc[0]) == pytest.approx(xa[2, 1])


@needs("ax")
def test_ax_starts_from_the_given_points_and_a_resumed_ax_attaches_the_archived_ones():
    start = np.array([[0.25, 0.5, 0.75, 0.1, 0.9]])
    peer = make_optimizer("Ax", 5, seed=0, start=start)
    x = peer.ask(2)
    np.testing.assert_allclose(x[0], start[0])
    assert not np.allclose(x[1], start[0])
    resumed = make_optimizer("Ax", 5, seed=0, start=start)
    resumed.tell(x, np.full((2, 3), 0.5), np.array([True, False]))  # nothing asked: a replay
    trials = resumed.client._experiment.trials
    assert [trials[i].status.name for i in range(2)] == ["COMPLETED", "FAILED"]
    again = resumed.ask(1)
    assert again.shape == (1, 5) and not np.allclose(again[0], start[0])


@needs("ax")
def test_a_resumed_ax_goes_on_with_its_model_not_with_its_opening_points_again():
    """A run's first trial is Ax's centre of the box, then Sobol points; resumed past them (its
    archived trials attached), Ax's next ask is its model's — not the centre again, which it
    would find a duplicate and replace by a random point."""
    rng = np.random.default_rng(0)
    x = np.vstack([np.full(5, 0.5), rng.random((7, 5))])
    y = np.column_stack([x[:, 0], 1 - x[:, 0] + x[:, 1] ** 2, x.sum(axis=1) / 5])
    resumed = make_optimizer("Ax", 5, seed=3)
    resumed.tell(x, y, np.ones(len(x), dtype=bool))
    asked = resumed.ask(1)
    assert resumed.client._generation_strategy.current_node_name == "MBM"
    assert not np.any(np.all(np.isclose(asked, x), axis=1))


@pytest.mark.parametrize("name", optimizer_params(["Optuna-cTPE", "Ax-constrained"]))
def test_calibrate_runs_and_resumes_a_crash_aware_peer(tmp_path, name):
    args = ["calibrate", "--scenario", "dtlz2", "--optimizer", name, "--backend", "serial",
            "--out", str(tmp_path / "t.json"), "--no-progress", "--json"]
    first = CliRunner().invoke(app, args + ["--budget-evals", "3"])
    assert first.exit_code == 0, first.output
    res = CliRunner().invoke(app, args + ["--budget-evals", "5", "--resume"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["evaluations"] == 5 and summary["resumed_evaluations"] == 3 and summary["optimizer"] == name


@needs("ax")
@pytest.mark.slow
def test_constrained_ax_models_the_crash_boundary_after_its_initial_design():
    """Past Sobol, BoTorch's acquisition with the constraint model asks at the crash boundary
    x0 = 0.5 (where the best finished runs are), plain Ax deeper into the crash region it never
    learns of (same data, same seed)."""
    asked = {}
    for name in ("Ax", "Ax-constrained"):
        peer = make_optimizer(name, 5, seed=0)
        peer.tell(*_crash_region_data(n=24))
        asked[name] = peer.ask(4)[:, 0]
    assert np.all(asked["Ax-constrained"] < 0.6) and np.mean(asked["Ax"]) > np.mean(asked["Ax-constrained"]), asked


@needs("ax")
def test_ax_falls_back_to_random_points_where_its_ask_fails(monkeypatch):
    """The main job never dies of the library's numerical failure: the ask says so and goes on."""
    peer = make_optimizer("Ax", 5, seed=0)

    def broken(max_trials, fixed_parameters=None):
        raise RuntimeError("model fitting failed")

    monkeypatch.setattr(peer.client, "get_next_trials", broken)
    x = peer.ask(2)
    assert x.shape == (2, 5) and np.all((x >= 0) & (x <= 1))
    assert len(peer.ask_notes) == 1 and "model fitting failed" in peer.ask_notes[0]
    peer.tell(x, np.full((2, 3), 0.5), np.array([True, True]))
    trials = peer.client._experiment.trials
    assert [trials[i].status.name for i in range(2)] == ["COMPLETED", "COMPLETED"]
