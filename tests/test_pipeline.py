"""The chain of a calibration and its table's refinement (``pipeline``): when it refines, and what
becomes of the stage when there is nothing to refine, when it fails and when it is stopped."""

from types import SimpleNamespace

import pytest

from adaptive_mpc import pipeline
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.refine import RefineError
from adaptive_mpc.schedule.table import shipped_tables_dir
from adaptive_mpc.tuning.calibrate import CalibrationSettings


@pytest.mark.parametrize("refine, stopped, scenario, expected", [
    (True, False, "urban", True),
    (False, False, "urban", False),   # --no-refine
    (True, True, "urban", False),     # stopped: the table holds what is done, nothing to refine yet
    (True, False, "dtlz2", False),    # a test problem has no closed loop
])
def test_a_calibration_refines_only_a_finished_driving_one_that_asks_to(refine, stopped, scenario, expected):
    summary = SimpleNamespace(stopped=stopped)
    assert pipeline.refines(load_scenario(scenario)[0], summary, refine) is expected


@pytest.fixture
def table(tmp_path):
    path = tmp_path / "urban.json"
    path.write_text((shipped_tables_dir() / "urban.json").read_text())
    return str(path)


def _settings(**kw):
    return CalibrationSettings.asked(scenario="urban", declared_overhead_s=0.0, **kw)


def test_the_stage_refines_with_the_calibrations_workers_and_car(table, monkeypatch):
    seen = {}

    def refine_table(settings, out, on_done):
        seen.update(table=settings.table, workers=settings.workers, perturb=settings.perturb, out=out)
        return SimpleNamespace(to_dict=lambda: {"score": 0.1})

    monkeypatch.setattr(pipeline, "refine_table", refine_table)
    stage = pipeline.refine_after_calibration(_settings(backend="serial", workers=4, perturb="heavy"), table)
    assert stage.status == "refined" and stage.refinement == {"score": 0.1, "table": table}
    assert seen == {"table": table, "workers": 1, "perturb": "heavy", "out": None}  # serial: one worker
    pipeline.refine_after_calibration(_settings(workers=3), table)
    assert seen["workers"] == 3


@pytest.mark.parametrize("raised, status, words", [
    (RefineError("every schedule crashed"), "skipped", "refinement skipped: every schedule crashed"),
    (KeyboardInterrupt(), "stopped", "--resume refines it"),
])
def test_a_failed_or_stopped_stage_says_so_and_does_not_raise(table, monkeypatch, raised, status, words):
    def refine_table(*_):
        raise raised

    monkeypatch.setattr(pipeline, "refine_table", refine_table)
    stage = pipeline.refine_after_calibration(_settings(), table)
    assert stage.status == status and words in stage.note and stage.refinement is None


def test_a_table_without_rows_is_not_refined(table, monkeypatch):
    import json

    data = json.loads(open(table).read())
    data.update(rows=[], schedule=None, safe_row=None)
    open(table, "w").write(json.dumps(data))
    monkeypatch.setattr(pipeline, "refine_table", lambda *_: pytest.fail("refined a table without rows"))
    stage = pipeline.refine_after_calibration(_settings(), table)
    assert stage.status == "skipped" and "no row" in stage.note
