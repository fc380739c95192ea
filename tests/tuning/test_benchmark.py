"""The benchmark harness on a tiny synthetic benchmark: curves, grid, statistics and resume against
hand computations; the time model against the paper's formula; the figures."""

import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import mannwhitneyu
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.errors import ConfigError
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.tuning import benchmark as bm
from adaptive_mpc.tuning.calibrate import Calibration, CalibrationSettings
from adaptive_mpc.tuning.indicators import hypervolume, normalize_objectives
from adaptive_mpc.tuning.run_files import RunFiles
from adaptive_mpc.viz.benchmark_report import markdown
from tests.conftest import DATA
from tests.extras import needs

DTLZ2 = load_scenario("dtlz2")[0].calibration


def _cfg(out, budget=12, **kw):
    return bm.BenchmarkSettings(scenario="dtlz2", optimizers=("Rand", "Grid"), seeds=(0, 1, 2), out=out,
                              budget_evals=budget, batch_size=4, declared_overhead_s=0.5, time_model=2.0, **kw)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    bm.run_benchmark(_cfg(out))
    return out


def _archive_rows(path):
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as c:
        evals = c.execute("SELECT iteration, j1, j2, j3, feasible, steps FROM evaluations ORDER BY iteration, "
                          "batch_index").fetchall()
        its = dict(c.execute("SELECT iteration, overhead_steps FROM iterations").fetchall())
    return evals, its


def test_a_curve_is_the_hypervolume_of_every_prefix_over_steps_with_the_overhead(finished):
    path = RunFiles.in_benchmark(finished, "Rand", 1).archive
    curve = bm.read_curve(path, DTLZ2.ideal, DTLZ2.reference)
    evals, its = _archive_rows(path)
    assert curve.evaluations == len(evals) == 12
    points, steps, hv, seen = [], 0.0, [], set()
    for it, j1, j2, j3, ok, n in evals:
        if it not in seen:  # declared overhead, no tell time: all of an iteration's overhead before it
            steps += its[it]
            seen.add(it)
        steps += n
        if ok:
            points.append(normalize_objectives(np.array([[j1, j2, j3]]), DTLZ2.ideal, DTLZ2.reference)[0])
        hv.append(hypervolume(np.array(points)) if points else 0.0)
        assert curve.steps[len(hv) - 1] == pytest.approx(steps)
    assert np.allclose(curve.hypervolume, hv)
    # 0.5 s of overhead per iteration at 2 s per evaluation of 8400 steps: 2100 steps per iteration
    assert curve.overhead_steps[-1] == pytest.approx(3 * 2100.0)
    assert np.allclose(curve.sim_steps, 8400.0 * np.arange(1, 13))


def test_medians_quartiles_and_tests_equal_a_hand_computation(finished):
    cfg = _cfg(finished)
    report = bm.analyse(cfg, grid_points=12)
    comp = report["with_overhead"]
    curves = report["_curves"]
    grid = np.array(comp["grid"])
    first = min(c.steps[0] for c in curves)
    assert grid[0] == pytest.approx(first) and grid[-1] == pytest.approx(max(c.steps[-1] for c in curves))
    assert np.allclose(np.diff(np.log(grid)), np.log(grid[1] / grid[0]))  # log-spaced
    hv = {n: np.array([bm.hv_at(c, grid) for c in curves if c.optimizer == n]) for n in ("Rand", "Grid")}
    for j in range(len(grid)):
        for n in ("Rand", "Grid"):
            v = hv[n][:, j]
            assert comp["median"][n][j] == pytest.approx(np.median(v))
            assert comp["q25"][n][j] == pytest.approx(np.percentile(v, 25))
            assert comp["q75"][n][j] == pytest.approx(np.percentile(v, 75))
        top = comp["best"][j]
        other = "Grid" if top == "Rand" else "Rand"
        assert np.median(hv[top][:, j]) >= np.median(hv[other][:, j])
        want = mannwhitneyu(hv[top][:, j], hv[other][:, j], alternative="greater").pvalue
        assert comp["p_values"][j][other] == pytest.approx(want)
        assert (comp["significant"][j] == top) == (want < bm.ALPHA)


class _StopAfter:
    """Stops its calibration after the n-th finished evaluation, inside an iteration (as Ctrl-C does)."""

    def __init__(self, n):
        self.n, self.run = n, None

    def evaluation(self, row, cost):
        if cost.evaluations == self.n:
            self.run.request_stop()

    def iteration(self, k, progress, front):
        pass


def test_a_stopped_benchmark_resumed_gives_the_unstopped_report(finished, tmp_path):
    cfg = _cfg(tmp_path)
    for opt in cfg.optimizers:
        for seed in cfg.seeds:
            table = RunFiles.in_benchmark(tmp_path, opt, seed).table
            stop = _StopAfter(6)
            run = Calibration(CalibrationSettings(scenario="dtlz2", optimizer=opt, seed=seed, budget_evals=12, out=table,
                                                backend="serial", batch_size=4, declared_overhead_s=0.5,
                                                time_model=2.0), observers=[stop])
            stop.run = run
            assert run.run().evaluations == 6  # stopped in the middle of its second iteration
    results = bm.run_benchmark(cfg)
    assert all(r["resumed"] for r in results)
    a, b = bm.analyse(_cfg(tmp_path)), bm.analyse(_cfg(finished))
    for key in ("with_overhead", "without_overhead"):
        assert json.dumps(a[key]) == json.dumps(b[key])
    again = bm.run_benchmark(_cfg(tmp_path))  # everything finished: nothing is evaluated again
    assert all(r["evaluations"] == 12 for r in again)


def _stepped_curve(optimizer, seed, steps, hv):
    steps, hv = np.asarray(steps, dtype=float), np.asarray(hv, dtype=float)
    return bm.RunCurve(optimizer=optimizer, seed=seed, steps=steps, sim_steps=steps, overhead_steps=0 * steps,
                       hypervolume=hv, front=np.zeros((0, 3)), crashes=0, wall_time_s=1.0)


def test_no_optimizer_is_significantly_best_where_another_has_ended():
    # "Long" runs more steps than "Short" and ends below it; "Slow" runs as long and lower still.
    # Beyond Short's end Long leads the others still there, significantly, but not Short.
    curves = [_stepped_curve("Short", s, [10, 100], [0.3, 0.9]) for s in range(5)]
    curves += [_stepped_curve("Long", s, [10, 100, 1000], [0.4 + 0.01 * s, 0.5, 0.6]) for s in range(5)]
    curves += [_stepped_curve("Slow", s, [10, 100, 1000], [0.1, 0.2, 0.3]) for s in range(5)]
    grid = np.array([10.0, 100.0, 1000.0])
    comp = bm.compare(curves, grid)
    assert comp.best == ["Long", "Short", "Long"]
    assert comp.p_values[2]["Slow"] < bm.ALPHA and "Short" not in comp.p_values[2]
    assert comp.significant == ["Long", "Short", None]
    # with most of Short's runs still there at 1000 steps, Short is in the comparison again
    more = [_stepped_curve("Short", s, [10, 100, 1000], [0.3, 0.9, 0.9]) for s in range(5, 11)]
    assert bm.compare(curves + more, grid).significant == ["Long", "Short", "Short"]


def test_the_figure_draws_an_optimizer_while_half_of_its_runs_go_on():
    from dataclasses import asdict

    from adaptive_mpc.viz.plots import benchmark_hv_figure

    # two of five runs go on to 1000 steps: their median is not drawn there, the others' is
    curves = [_stepped_curve("Few", s, [10, 100] + [1000] * (s < 2), [0.3, 0.5] + [0.0] * (s < 2)) for s in range(5)]
    curves += [_stepped_curve("All", s, [10, 100, 1000], [0.1, 0.2, 0.3]) for s in range(5)]
    grid = np.array([10.0, 100.0, 1000.0])
    comp = bm.compare(curves, grid)
    assert comp.runs_present == {"Few": [5, 5, 2], "All": [5, 5, 5]}
    report = {"with_overhead": asdict(comp), "optimizers": ["Few", "All"], "scenario": "dtlz2", "seeds": list(range(5)),
              "time_model": 2.0, "alpha": bm.ALPHA, "runs": [{"optimizer": c.optimizer} for c in curves]}
    lines = {line.get_label(): line.get_ydata() for line in benchmark_hv_figure(report).axes[0].get_lines()}
    assert np.allclose(lines["Few"][:2], [0.3, 0.5]) and np.isnan(lines["Few"][2])
    assert np.allclose(lines["All"], [0.1, 0.2, 0.3])


def test_significant_ranges_are_the_stretches_of_one_winner():
    grid = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    ranges = bm.significant_ranges(grid, ["A", "A", None, "B", "B"])
    assert ranges == [{"optimizer": "A", "from_steps": 1.0, "to_steps": 2.0, "points": 2},
                      {"optimizer": "B", "from_steps": 8.0, "to_steps": 16.0, "points": 2}]


@pytest.mark.parametrize("time_model, per_step", [(6.0, 6.0 / 8400), ("paper", 20.0 / 8400)])
def test_the_time_model_sets_the_batch_size_and_the_overhead_in_steps(tmp_path, time_model, per_step):
    cfg = CalibrationSettings(scenario="dtlz2", optimizer="TSEMO-A-VDP", seed=0, budget_evals=11,
                            out=tmp_path / "t.json", backend="serial", declared_overhead_s=2.0, time_model=time_model,
                            batch_rule="paper")
    Calibration(cfg).run()
    with sqlite3.connect(f"file:{tmp_path / 't.sqlite'}?mode=ro", uri=True) as c:
        its = c.execute("SELECT batch_size, overhead_steps FROM iterations ORDER BY iteration").fetchall()
    t_sim = 8400 * per_step
    s_k = math.ceil(2.0 / (0.2 * t_sim))  # the paper's S_k with t_o = 2 s
    assert [b for b, _ in its] == [5] + [min(s_k, 11 - 5 - s_k * i) for i in range(len(its) - 1)]
    assert all(o == pytest.approx(2.0 / per_step) for _, o in its)


def test_a_bad_time_model_is_refused():
    with pytest.raises(ConfigError, match="time_model"):
        CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=4, time_model="simulink")
    res = CliRunner().invoke(app, ["calibrate", "--scenario", "dtlz2", "--time-model", "-1", "--budget-evals", "4"])
    assert res.exit_code == 2 and "--time-model must be" in res.output


def test_presets_and_names_resolve_and_unknown_ones_are_refused():
    assert bm.resolve_optimizers("paper-all") == (bm.PRESETS["paper-all"], "paper-all")
    assert bm.resolve_optimizers("Rand, paper-bo")[0] == ("Rand", *bm.PRESETS["paper-bo"])
    with pytest.raises(ConfigError, match="'Optuna' is neither an optimizer"):
        bm.resolve_optimizers("Optuna")


def test_the_command_writes_the_report_and_figures_with_a_line_per_optimizer(finished, tmp_path):
    import matplotlib.image as mpimg

    from adaptive_mpc.viz.plots import benchmark_hv_figure

    res = CliRunner().invoke(app, ["benchmark", "--scenario", "dtlz2", "--optimizers", "Rand,Grid", "--seeds", "3",
                                   "--budget-evals", "12", "--out", str(finished), "--analyse-only", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["time_model"] == 2.0 and len(report["runs"]) == 6
    for name in ("hv_over_steps", "hv_over_sim_steps", "overhead", "fronts"):
        image = mpimg.imread(report["written"][name])
        assert image.std() > 0.01  # not blank
    assert "| Rand | 3 |" in (finished / "report.md").read_text()
    fig = benchmark_hv_figure(report)
    labels = [line.get_label() for line in fig.axes[0].get_lines() if not line.get_label().startswith("_")]
    assert labels == ["Rand", "Grid"]


def test_the_true_front_hypervolume_of_dtlz2_matches_a_dense_sample_of_the_front():
    scenario = load_scenario("dtlz2")[0]
    true = bm.true_hypervolume(scenario)
    assert true == pytest.approx(1 - (math.pi / 6) / 1.5**3)
    rng = np.random.default_rng(0)
    f = np.abs(rng.normal(size=(4000, 3)))
    f /= np.linalg.norm(f, axis=1, keepdims=True)  # on the unit sphere's positive octant
    sampled = hypervolume(normalize_objectives(f, DTLZ2.ideal, DTLZ2.reference))
    assert sampled < true and sampled == pytest.approx(true, abs=0.01)
    covering = scenario.model_copy(update={"crash_region": scenario.crash_region.model_copy(update={"radius": 0.6})})
    assert bm.true_hypervolume(covering) is None  # a crash region over the Pareto set: not known


def _curve(name, seed, hv_end, n=5, step=1e6):
    """A hand-made run: n evaluations of ``step`` steps each, HV rising linearly to ``hv_end``."""
    steps = step * np.arange(1, n + 1)
    return bm.RunCurve(name, seed, steps, steps, np.zeros(n), np.linspace(hv_end / n, hv_end, n),
                       np.zeros((0, 3)), 0, 0.0)


def test_the_papers_claims_are_judged_by_one_sided_tests_at_the_named_budgets():
    curves = ([_curve("TSEMO-A-VDP", s, 0.8 + 0.01 * s) for s in range(5)]
              + [_curve("TSEMO-1-VDP", s, 0.6 + 0.01 * s) for s in range(5)]
              + [_curve("Grid", s, 0.7 + 0.01 * s) for s in range(5)]
              + [_curve("Optuna-TPE", s, 0.85 + 0.01 * s) for s in range(5)])
    by = {(c["claim"], c["text"]): c for c in bm.claims(curves)}
    by_id = {}
    for (claim, _), c in by.items():
        by_id.setdefault(claim, []).append(c)
    one = by_id["1"][0]  # at 294 laps = 2.47e6 steps TSEMO-A-VDP leads both other paper optimizers
    assert one["status"] == "held" and one["at_steps"] == pytest.approx(294 * 8.4e3)
    v = np.array([bm.hv_at(c, np.array([294 * 8.4e3]))[0] for c in curves if c.optimizer == "TSEMO-A-VDP"])
    g = np.array([bm.hv_at(c, np.array([294 * 8.4e3]))[0] for c in curves if c.optimizer == "Grid"])
    assert one["p_values"]["TSEMO-A-VDP > Grid"] == pytest.approx(mannwhitneyu(v, g, alternative="greater").pvalue)
    assert by_id["3"][0]["status"] == "held"  # adaptive beats one point per iteration (only the VDP pair here)
    assert by_id["2"][0]["status"] == "not tested" and by_id["5"][0]["status"] == "not tested"
    assert by_id["7"][0]["status"] == "not held"  # TSEMO-1-VDP does not beat Grid
    assert by_id["8"][0]["status"] == "peer better" and "TSEMO-A-VDP" in by_id["8"][0]["text"]
    medians = bm.medians_at(curves)
    assert list(medians["Grid"]) == ["1e+06", "3e+06"]  # the checkpoints some run reached (5e6 steps)
    assert medians["Grid"]["3e+06"] == pytest.approx(np.median([0.7 + 0.01 * s for s in range(5)]) * 3 / 5)


def test_a_claim_about_a_budget_the_runs_do_not_reach_is_not_tested():
    curves = ([_curve("NSGA-II", s, 0.9 + 0.01 * s) for s in range(5)]  # 5e6 steps: short of ~950 laps
              + [_curve("Rand", s, 0.5 + 0.01 * s) for s in range(5)])
    five = next(c for c in bm.claims(curves) if c["claim"] == "5")
    assert five["status"] == "not tested" and five["p_values"] == {} and "end at 5e+06" in five["text"]
    long = [_curve(c.optimizer, c.seed, c.hypervolume[-1], n=10) for c in curves]  # 1e7 steps
    assert next(c for c in bm.claims(long) if c["claim"] == "5")["status"] == "held"


def test_every_runs_progress_reaches_the_parent_from_the_worker_pool(tmp_path):
    seen: list[dict] = []
    bm.run_benchmark(_cfg(tmp_path, workers=2), on_progress=seen.append)
    last = {}
    for p in seen:
        assert p["evaluations"] >= last.get((p["optimizer"], p["seed"]), 0)  # each run's count only grows
        last[p["optimizer"], p["seed"]] = p["evaluations"]
    assert last == {(opt, seed): 12 for opt in ("Rand", "Grid") for seed in (0, 1, 2)}


@pytest.mark.parametrize("who", ["group", "workers"])
def test_ctrl_c_stops_a_benchmark_after_the_evaluations_in_flight_and_the_rerun_finishes_it(tmp_path, who):
    """SIGINT to the process group (a terminal's Ctrl-C), sent once both workers are seen in a run
    (seed 0 with 4 evaluations done, seed 1 with one): exit 130, the runs in flight keep what they
    finished, no further run starts, and the same command resumes all of them. The same when only
    the workers get it (the parent then hears of it from their results first). No time is measured:
    the guards below fail the test only where the state they wait for never comes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "adaptive_mpc.cli", "benchmark", "--scenario", str(DATA / "dtlz2_slow.toml"),
           "--optimizers", "Rand", "--seeds", "4", "--budget-evals", "40", "--batch-size", "4", "--workers", "2",
           "--out", str(tmp_path), "--time-model", "paper", "--no-progress", "--json"]
    p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = tmp_path / "runs" / "Rand-seed0.sqlite"
    second = tmp_path / "runs" / "Rand-seed1.sqlite"
    try:
        guard = time.monotonic() + 600
        while _done(first) < 4 or _done(second) < 1:  # both workers in a run
            if p.poll() is not None or time.monotonic() > guard:
                pytest.fail(f"both workers were never seen in a run (done: {_done(first)}, {_done(second)}; "
                            f"exit {p.poll()}): {p.stderr.read() if p.poll() is not None else ''}")
            time.sleep(0.2)
        at_signal = _done(first)
        if who == "group":
            os.killpg(p.pid, signal.SIGINT)
        else:
            workers = _children(p.pid)
            assert workers, "no worker process to signal"
            for child in workers:
                os.kill(child, signal.SIGINT)
        out, err = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, err
    assert "the same command resumes" in err
    assert "Traceback" not in err
    done = {s: _done(tmp_path / "runs" / f"Rand-seed{s}.sqlite") for s in range(4)}
    assert 4 <= at_signal <= done[0] < 40 and not (tmp_path / "runs" / "Rand-seed3.sqlite").exists(), done
    report = json.loads(out)  # the report of what is archived
    assert {r["seed"] for r in report["runs"]} <= {0, 1, 2}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert [r["evaluations"] for r in json.loads(again.stdout)["runs"]] == [40] * 4


def _done(path) -> int:
    if not path.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as c:
            return c.execute("SELECT COUNT(*) FROM evaluations WHERE status = 'done'").fetchone()[0]
    except sqlite3.Error:
        return 0


def _children(pid: int) -> list[int]:
    """The pool's worker processes: the parent's children that run Python (not its resource tracker)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return out


def test_the_report_compares_optimizers_at_evaluation_counts_every_run_reached():
    def run(name, seed, hv_end, n, crashed_every=0):
        c = _curve(name, seed, hv_end, n)
        c.crash_flags = np.array([1.0 if crashed_every and i % crashed_every == 0 else 0.0 for i in range(n)])
        return c

    curves = ([run("A", s, 0.8 + 0.01 * s, 60, crashed_every=4) for s in range(5)]
              + [run("B", s, 0.5 + 0.01 * s, 60) for s in range(1, 5)] + [run("B", 0, 0.25, 30)])
    at = bm.at_evaluations(curves, counts=(25, 50, 100))
    assert at["counts"] == [25, 50]
    a, b = at["optimizers"]["A"], at["optimizers"]["B"]
    assert set(a) == {"25", "50"} and set(b) == {"25"}  # one run of B stopped at 30
    assert a["25"]["median_hv"] == pytest.approx((0.82) * 25 / 60)
    assert a["25"]["median_crash_share"] == pytest.approx(7 / 25) and b["25"]["median_crash_share"] == 0.0
    assert a["25"]["p_greater"]["B"] < 0.05 and b["25"]["p_greater"]["A"] > 0.5
    assert "B" not in a["50"]["p_greater"]  # B has no complete sample at 50
    text = markdown({**_minimal_report(), "at_evaluations": at})
    assert "| A | " in text and "25 evals" in text and "0.28" in text


def _minimal_report():
    return {"scenario": "s", "optimizers": ["A", "B"], "seeds": [0], "budget": {}, "time_model": "measured",
            "test": "t", "alpha": 0.05, "runs": [], "claims": [],
            "with_overhead": {"ranges": []}, "without_overhead": {"ranges": []}}


@needs("optuna")
def test_a_benchmark_can_start_every_run_that_takes_it_from_the_default_theta(tmp_path):
    """--start-from-default opens the MOBO variants' and the peers' runs with the scenario's default
    theta; random search draws its points as always."""
    from adaptive_mpc.tuning.archive import Archive

    cfg = bm.BenchmarkSettings(scenario="urban", optimizers=("Optuna-TPE", "Rand"), seeds=(0,), out=tmp_path,
                             budget_evals=1, batch_size=1, declared_overhead_s=0.0, start_from_default=True)
    bm.run_benchmark(cfg)
    default = load_scenario("urban")[0].controller.default_theta
    first = {name: Archive.read(tmp_path / "runs" / f"{name}-seed0.sqlite").rows()[0].theta for name in cfg.optimizers}
    np.testing.assert_allclose(first["Optuna-TPE"], default)
    assert not np.allclose(first["Rand"], default)


def test_no_tuning_module_imports_viz_or_the_cli():
    """The floors: tuning lies below viz and the CLI, so none of its modules imports them, not even
    inside a function (where an import at run time would not show when the module is imported)."""
    import ast

    import adaptive_mpc.tuning as tuning

    root = Path(tuning.__file__).parent
    above = ("adaptive_mpc.viz", "adaptive_mpc.cli")
    upward = []
    for path in sorted(root.rglob("*.py")):
        package = ".".join(("adaptive_mpc.tuning", *path.relative_to(root).parent.parts))
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(filter(None, (package.rsplit(".", node.level - 1)[0] if node.level else "",
                                              node.module)))
                names = [base, *(f"{base}.{a.name}" for a in node.names)]
            else:
                continue
            upward += [f"{path.relative_to(root)}:{node.lineno} {n}" for n in names
                       if any(n == a or n.startswith(a + ".") for a in above)]
    assert upward == []
