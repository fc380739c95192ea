"""The calibration never dies of a numerical failure: failed GP fits and acquisitions fall back,
the archive records what was done, and the table is written."""

import sqlite3
from dataclasses import replace

import numpy as np
import pytest
import torch
from botorch.exceptions.errors import ModelFittingError
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean

from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.tuning import surrogate
from adaptive_mpc.tuning.archive import Archive
from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate
from adaptive_mpc.tuning.optimizers.sampling import maximin_points
from adaptive_mpc.tuning.surrogate import GPSurrogate, SurrogateError
from tests.conftest import DATA

CRASHY = str(DATA / "dtlz2_crashy.toml")


def _calibrate(tmp_path, optimizer="TSEMO-A-VDP", budget=12):
    # most of the box crashes: VDP fits its own GP on the feasible runs, so both fits are exercised
    return calibrate(CalibrationSettings(scenario=CRASHY, optimizer=optimizer, budget_evals=budget, backend="serial",
                                       out=tmp_path / "t.json", declared_overhead_s=0.0))


def _notes(summary) -> list[str]:
    return [note for it in summary.history for note in it["notes"]]


class _NegatedKernel(ScaleKernel):
    """-k(x, x'): a kernel matrix that is negative definite, so no Cholesky factor exists."""

    def forward(self, x1, x2, **kwargs):
        return -super().forward(x1, x2, **kwargs)


def _non_pd_gp(x, y):
    batch = torch.Size([y.shape[-1]])
    kernel = _NegatedKernel(RBFKernel(ard_num_dims=x.shape[-1], batch_shape=batch), batch_shape=batch)
    return SingleTaskGP(x, y, covar_module=kernel, mean_module=ConstantMean(batch_shape=batch),
                        outcome_transform=Standardize(m=y.shape[-1]))


def test_a_fit_that_always_raises_falls_back_to_fixed_hyperparameters(tmp_path, monkeypatch):
    def broken_fit(*args, **kwargs):
        raise ModelFittingError("All attempts to fit the model have failed.")

    monkeypatch.setattr(surrogate, "fit_ml2", broken_fit)
    s = _calibrate(tmp_path)
    assert s.evaluations == 12 and s.fallbacks > 0
    notes = _notes(s)
    assert any("ModelFittingError" in n and "fixed prior hyperparameters" in n for n in notes), notes
    assert not any("space-filling" in n for n in notes)  # the fixed prior still gives a usable model
    table = load_table(s.table)
    assert table.evaluations == 12 and table.rows


def test_a_kernel_that_is_not_positive_definite_gives_space_filling_points(tmp_path, monkeypatch):
    monkeypatch.setattr(surrogate, "_new_gp", _non_pd_gp)
    s = _calibrate(tmp_path)
    assert s.evaluations == 12
    notes = _notes(s)
    assert any("virtual data points failed" in n and "NotPSDError" in n for n in notes), notes
    assert any("space-filling random point" in n for n in notes), notes
    # the archive holds the notes per iteration, and a resume reads them back
    archive = Archive.open(s.archive, {})
    try:
        archived = archive.iterations()
    finally:
        archive.close()
    assert [it["notes"] for it in archived] == [it["notes"] for it in s.history]
    assert all(not it["notes"] for it in archived[:1])  # the initial design needs no model
    assert load_table(s.table).evaluations == 12


def test_a_fit_that_fails_is_redone_per_objective_down_the_fallback_chain(monkeypatch):
    """The joint fit fails, then objective 1's fit from fresh hyperparameters: objective 1 takes the
    fit from random ones, objective 2 its fresh fit, and the two go back into one usable model."""
    real = surrogate.fit_ml2
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 2:
            raise ModelFittingError("All attempts to fit the model have failed.")
        return real(*args, **kwargs)

    monkeypatch.setattr(surrogate, "fit_ml2", flaky)
    rng = np.random.default_rng(0)
    x = rng.random((12, 5))
    gp = GPSurrogate()
    gp.fit(x, np.c_[np.sum(x**2, axis=1), np.sum((x - 1) ** 2, axis=1)])
    assert len(gp.notes) == 2, gp.notes
    assert "joint fit of all outputs: ModelFittingError" in gp.notes[0] and "each output fitted alone" in gp.notes[0]
    assert "objective 1" in gp.notes[1] and "fresh hyperparameters: ModelFittingError" in gp.notes[1]
    assert "used the fit from random hyperparameters" in gp.notes[1]
    assert calls["n"] == 4  # joint, objective 1 fresh (failed) and random, objective 2 fresh
    mu, sd = gp.predict(x)
    assert mu.shape == (12, 2) and np.all(np.isfinite(mu)) and np.all(np.isfinite(sd))


def test_no_usable_model_is_a_surrogate_error_not_a_crash(monkeypatch):
    monkeypatch.setattr(surrogate, "_new_gp", _non_pd_gp)
    x = np.random.default_rng(1).random((8, 5))
    with pytest.raises(SurrogateError, match="objective 1.*NotPSDError"):
        GPSurrogate().fit(x, x[:, :3])


def test_non_finite_training_data_are_refused():
    x = np.random.default_rng(2).random((6, 5))
    y = x[:, :3].copy()
    y[2, 1] = np.nan
    with pytest.raises(SurrogateError, match="not finite"):
        GPSurrogate().fit(x, y)


def test_a_feasible_result_with_nan_objectives_is_archived_as_a_crash(tmp_path, monkeypatch):
    from adaptive_mpc.sim.synthetic import SyntheticProblem

    real = SyntheticProblem.evaluate
    finished, injected = [], []

    def nan_sometimes(self, theta):  # every third run that finishes reports a NaN objective
        r = real(self, theta)
        if not r.feasible:
            return r
        finished.append(theta)
        if len(finished) % 3:
            return r
        injected.append(theta)
        return replace(r, objectives=(np.nan, 1.0, 1.0))

    monkeypatch.setattr(SyntheticProblem, "evaluate", nan_sometimes)
    s = _calibrate(tmp_path, "TSEMO-1-VDP", budget=12)
    assert s.evaluations == 12 and injected
    db = sqlite3.connect(s.archive)
    bad = db.execute("SELECT feasible, reason, detail FROM evaluations WHERE reason = 'nan_state'").fetchall()
    assert len(bad) == len(injected)
    assert all(f == 0 and "not finite" in d for f, _, d in bad)


def test_maximin_points_spread_away_from_the_data():
    rng = np.random.default_rng(0)
    existing = rng.random((20, 5)) * 0.5  # all in one corner
    picks = maximin_points(existing, 4, 5, rng)
    assert picks.shape == (4, 5) and np.all((picks >= 0) & (picks <= 1))
    nearest = np.min(np.linalg.norm(picks[:, None] - existing[None], axis=2), axis=1)
    random_nearest = np.min(np.linalg.norm(rng.random((4, 5))[:, None] - existing[None], axis=2), axis=1)
    assert nearest.min() > random_nearest.mean()
