"""The closed-loop refinement of a table's schedule: the search on a scored stand-in, and the whole
stage of a calibration on parking (scheduled runs, the table's schedule, the cache, the refusals)."""

import json
import shutil
import sqlite3
from typing import ClassVar

import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.schedule.refine import CACHE_TABLE, RefineError, Refiner, RefineSettings, ranked_candidates
from adaptive_mpc.schedule.selection import select_live
from adaptive_mpc.schedule.table import load_table, shipped_tables_dir, worst_margin
from adaptive_mpc.sim.runner import RunCache


class _Scored(Refiner):
    """A refiner whose runs are a separable score: 0 for the target row of a situation, else 1 + the
    row's rank among the situation's candidates, and 10 more for one row held throughout; cautions
    scored by ``caution_scores``."""

    target: ClassVar[dict] = {}
    caution_scores: ClassVar[dict] = {}
    held: ClassVar[dict] = {}  # scores of single rows held throughout, where given

    def scores(self, maps, caution, stage):
        out = []
        for m in maps:
            if m is None:
                out.append((self.caution_scores[caution], {"curve": 0.5, "straight": 0.5}))
                continue
            rows = dict(m)
            score = sum(0.0 if rows[n] == t else 1.0 + self.pool_rank(n, rows[n]) for n, t in self.target.items())
            if len(set(rows.values())) == 1:
                score = self.held.get(next(iter(rows.values())), score + 10.0)
            out.append((score, {"curve": 0.5, "straight": 0.5, "straight_slow": 0.0}))
        self.runs += len(maps)
        return out

    def pool_rank(self, situation, row):
        ranked = ranked_candidates(self.table, situation, self.world.preferences[situation], 1.0, 6)
        return ranked.index(row) if row in ranked else 6


def test_the_descent_finds_each_situations_best_row_from_the_live_choice(tmp_path):
    # (the single rows held throughout score worse here, so the descent starts from the live choices)
    table_path = tmp_path / "urban.json"
    shutil.copy(shipped_tables_dir() / "urban.json", table_path)
    cache = RunCache(tmp_path / "c.sqlite", CACHE_TABLE)
    r = _Scored(RefineSettings(str(table_path), candidates=6, robustness=False), cache)
    prefs = r.world.preferences
    curve = ranked_candidates(r.table, "curve", prefs["curve"], 1.0, 6)
    straight = ranked_candidates(r.table, "straight", prefs["straight"], 1.0, 6)
    live = {n: select_live(r.table, n, prefs[n], 1.0) for n in ("curve", "straight", "straight_slow")}
    target_curve = next(x for x in curve[2:] if x != live["curve"])
    target_straight = next(x for x in straight[1:] if x != live["straight"])
    r.target = {"curve": target_curve, "straight": target_straight}
    r.caution_scores = {0.0: 0.3, 0.5: 0.25, 1.0: 0.2, 2.0: 0.2}  # a tie goes to the smaller caution
    out = r.refine()
    s = out.schedule
    assert s.caution == 1.0 and out.start_rows == live
    assert s.rows == {"curve": target_curve, "straight": target_straight, "straight_slow": live["straight_slow"]}
    assert s.score == 0.0 and 0 < s.start_score < s.fixed_score and s.episodes == []
    assert s.fixed_row == int(min(out.history[1]["tried"].items(), key=lambda kv: kv[1])[0])
    assert s.preferences == r.world.preferences_digest()
    # straight_slow had no time in the runs: never searched; the second sweep only confirms
    assert [h.get("situation") for h in out.history[2:]] == ["curve", "straight", "curve", "straight"]
    assert out.table.schedule == s and out.table.rows == r.table.rows
    cache.close()


def test_the_descent_starts_from_the_best_single_row_where_it_beats_the_live_choices(tmp_path):
    table_path = tmp_path / "urban.json"
    shutil.copy(shipped_tables_dir() / "urban.json", table_path)
    cache = RunCache(tmp_path / "c.sqlite", CACHE_TABLE)
    r = _Scored(RefineSettings(str(table_path), candidates=6, cautions=(0.0,), robustness=False), cache)
    r.caution_scores = {0.0: 0.3}
    fixed = r._fixed_candidates(["curve", "straight", "straight_slow"], 6)
    # the shipped preferences ask for min_margin: a row held throughout keeps it too
    margins = {i: worst_margin(r.table.rows[i].robustness) for i in fixed}
    assert all(m is not None and m >= r.world.preferences["curve"].min_margin for m in margins.values()), margins
    world = r.world
    r.world = world.model_copy(update={"preferences": {n: p.model_copy(update={"min_margin": None})
                                                       for n, p in world.preferences.items()}})
    unreserved = r._fixed_candidates(["curve", "straight", "straight_slow"], 6)
    assert any((worst_margin(r.table.rows[i].robustness) or 0) < 0.5 for i in unreserved)  # it does keep rows out
    r.world = world
    held = fixed[3]
    r.held = {held: 0.5}  # below every other schedule but the targets
    r.target = {"curve": held, "straight": held}
    out = r.refine()
    assert out.schedule.fixed_row == held and out.schedule.fixed_score == 0.5
    assert out.history[2]["held"] == held  # the descent began at the held row
    assert out.schedule.rows == {"curve": held, "straight": held, "straight_slow": held}
    cache.close()


def test_a_refinement_refuses_held_out_seeds_and_another_scenario(tmp_path):
    table = str(shipped_tables_dir() / "urban.json")
    cache = RunCache(tmp_path / "c.sqlite", CACHE_TABLE)
    with pytest.raises(RefineError, match="no randomness"):
        Refiner(RefineSettings(table, seeds=(3,)), cache)
    with pytest.raises(RefineError, match="another scenario"):
        Refiner(RefineSettings(table, scenario="urban_ring"), cache)
    with pytest.raises(RefineError, match="--candidates"):
        RefineSettings(table, candidates=0)
    cache.close()


@pytest.fixture(scope="module")
def parking(tmp_path_factory):
    """A small parking calibration with its re-evaluation and refinement stages, through the CLI."""
    d = tmp_path_factory.mktemp("refine")
    res = CliRunner().invoke(app, ["calibrate", "--scenario", "parking", "--budget-evals", "3", "--start-from-default",
                                   "--reevaluate-episodes", "2", "--backend", "serial", "--out", str(d / "p.json"),
                                   "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    return d / "p.json", json.loads(res.stdout)


def test_calibrate_refines_the_schedule_on_the_training_episodes(parking):
    path, summary = parking
    refinement = summary["refinement"]
    table = load_table(path)
    assert table.schedule is not None and table.schedule.rows == refinement["rows"]
    assert table.schedule.episodes == [0, 1] == table.reevaluation.episodes
    assert set(table.schedule.rows) <= set(table.situations)
    assert refinement["score"] <= refinement["start_score"]
    assert 0 < _cached(table.archive) <= table.schedule.runs  # the runs are in the calibration's archive
    # the robustness step: every row under each standard perturbation parking can model (not wind)
    from adaptive_mpc.schedule.supervisor import safe_row

    assert all(set(r.robustness) == {"heavy", "light", "wet", "delay", "noise"} for r in table.rows)
    assert all(v.episodes == 2 and 0 <= v.crashed <= 2 for r in table.rows for v in r.robustness.values())
    assert table.safe_row is not None and safe_row(table) == table.safe_row
    assert refinement["history"][0]["stage"] == "robustness"


def _cached(archive: str) -> int:
    with sqlite3.connect(archive) as db:
        return db.execute(f"SELECT COUNT(*) FROM {CACHE_TABLE}").fetchone()[0]


def test_refine_again_resumes_from_the_cache_and_refuses_held_out_seeds(parking):
    path, summary = parking
    before = load_table(path).schedule
    cached = _cached(load_table(path).archive)
    runner = CliRunner()
    res = runner.invoke(app, ["refine", str(path), "--json", "--no-progress", "--workers", "1"])
    assert res.exit_code == 0, res.output
    again = json.loads(res.stdout)
    assert again["rows"] == summary["refinement"]["rows"] and again["score"] == pytest.approx(before.score, rel=1e-11)
    assert again["runs"] == before.runs and _cached(load_table(path).archive) == cached  # nothing driven again
    res = runner.invoke(app, ["refine", str(path), "--seeds", "1000-1001", "--no-progress"])
    assert res.exit_code == 2 and "held out" in res.output
