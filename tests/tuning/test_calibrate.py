"""Calibration runs on synthetic problems (and one small real one on the urban loop)."""

import json
import sqlite3

import numpy as np
import pytest

from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.tuning.archive import ArchiveError
from adaptive_mpc.tuning.calibrate import CalibrationSettings, calibrate
from adaptive_mpc.tuning.optimizers import OPTIMIZERS
from tests.conftest import DATA
from tests.extras import needs, optimizer_params


def run(tmp_path, optimizer="Rand", scenario="dtlz2", seed=0, **kw):
    kw.setdefault("backend", "serial")
    kw.setdefault("budget_evals", 30)
    cfg = CalibrationSettings(scenario=scenario, optimizer=optimizer, seed=seed, out=tmp_path / f"{optimizer}-{seed}.json",
                            **kw)
    return calibrate(cfg)


# Ax: a model-based batch of 4 after the first 8 points (a single BoTorch point need not add to the front)
BUDGETS = {"NSGA-II": 200, "MOPSO": 200, "MOPSO-MC": 200, "Rand": 64, "Grid": 64, "Ax": 12, "Ax-constrained": 12}


@pytest.mark.parametrize("optimizer", optimizer_params(OPTIMIZERS))
def test_each_optimizer_improves_hypervolume_over_its_initial_design(tmp_path, optimizer):
    s = run(tmp_path, optimizer, budget_evals=BUDGETS.get(optimizer, 9), batch_size=8)
    hv = [it["hypervolume"] for it in s.history if it["finished"]]
    assert s.evaluations == BUDGETS.get(optimizer, 9)
    assert len(hv) >= 2
    assert hv[-1] > hv[0], hv
    assert np.all(np.diff(hv) >= -1e-12)  # the archive's hypervolume never shrinks
    table = load_table(s.table)
    assert table.optimizer == optimizer and table.evaluations == s.evaluations
    assert len(table.rows) == s.pareto_points > 0


# Declared optimizer overhead per iteration, about what each ask takes at n <= 30 on a 2-core machine
# (tools/bench_overhead.py): with the spheres' declared 6 s per evaluation the adaptive rule then
# asks for batches of 2 (TSEMO) and 10 (qLogNEHVI) after the initial design, on any machine.
DECLARED_OVERHEAD_S = {"Rand": 0.0, "TSEMO-A-VDP": 2.0, "qLogNEHVI-A-VDP": 12.0}


def test_adaptive_mobo_beats_random_search_at_a_small_budget(tmp_path):
    """The paper's small-budget result on a stand-in where every variable matters (three spheres in
    5-D, a crash ball over one end of the Pareto set, the declared cost of a highway run): over
    three seeds at 30 evaluations, TSEMO-A-VDP and qLogNEHVI-A-VDP beat Rand in median
    hypervolume. Evaluation and overhead times are both declared, so the batches are the same on
    any machine."""
    scenario = str(DATA / "spheres.toml")
    runs = {name: [run(tmp_path, name, scenario, seed=seed, budget_evals=30, declared_overhead_s=overhead,
                       batch_rule="paper")
                   for seed in range(3)] for name, overhead in DECLARED_OVERHEAD_S.items()}
    assert [it["batch_size"] for it in runs["TSEMO-A-VDP"][0].history][:4] == [5, 2, 2, 2]
    assert [it["batch_size"] for it in runs["qLogNEHVI-A-VDP"][0].history][:3] == [5, 10, 10]
    hv = {name: [s.hypervolume for s in summaries] for name, summaries in runs.items()}
    rand = np.median(hv["Rand"])
    for name in ("TSEMO-A-VDP", "qLogNEHVI-A-VDP"):
        assert np.median(hv[name]) > rand, hv


def test_warm_started_gp_fits_recover_lengthscales_that_ran_off(tmp_path):
    """With the first handful of points a dimension often looks irrelevant and its lengthscale runs
    off to ~1e3; the next warm-started fits must be able to bring it back once the data says so."""
    import torch

    from adaptive_mpc.sim.synthetic import Spheres
    from adaptive_mpc.tuning.surrogate import WARM_LENGTHSCALE_MAX, GPSurrogate, _split

    problem, rng = Spheres(), np.random.default_rng(0)
    gp = GPSurrogate()
    x = rng.random((8, 5))
    gp.fit(x, problem.evaluate(x))
    kernel = gp.model.covar_module.base_kernel  # where such fits end: x2..x5 look irrelevant
    kernel.lengthscale = torch.tensor([0.3, 1e3, 1e3, 1e3, 1e3], dtype=torch.float64).expand_as(kernel.lengthscale)
    gp._hyper = _split(gp.model)
    x = np.vstack([x, rng.random((40, 5))])
    gp.fit(x, problem.evaluate(x))
    for ls in gp.model.covar_module.base_kernel.lengthscale.detach().numpy():  # every variable matters, all alike
        ls = ls.ravel()
        assert ls.max() < 4 * WARM_LENGTHSCALE_MAX and ls.max() < 2 * ls.min(), ls


def test_crashes_are_counted_and_kept_out_of_the_table(tmp_path):
    s = run(tmp_path, "Rand", budget_evals=200, batch_size=50)
    assert 0 < s.crashes < 200
    table = load_table(s.table)
    centre = np.array([0.5, 0.5, 0.8, 0.8, 0.8])
    for row in table.rows:
        x = (np.array(row.theta) + 3) / 7
        assert np.linalg.norm(x - centre) >= 0.45


@pytest.mark.parametrize("share", [0.2, 0.1])
def test_adaptive_batch_grows_with_overhead(tmp_path, share):
    s = run(tmp_path, "TSEMO-A-VDP", str(DATA / "dtlz2_slow.toml"), budget_evals=20, overhead_share=share,
            batch_rule="paper")
    sizes = [it["batch_size"] for it in s.history]
    assert sizes[0] == 5 and sizes[1] == 1  # the initial design, then S_1 = 1: nothing timed yet
    it = s.history[1]
    expected = int(np.ceil(it["overhead_s"] / (share * it["sim_time_s"] / it["batch_size"])))
    assert sizes[2] == min(expected, 20 - 6)
    assert 0 < s.overhead_share < 1


# DTLZ2 where nearly the whole box crashes (all but ~0.4 % of it), a crashed run ending early in proportion
# to how deep it lies: of the initial design's five points (numpy's default_rng(0)), the third alone
# finishes (at 1.081 from the centre).
CRASHY_EARLY = """
id = "dtlz2-crashy-early"
kind = "synthetic"
problem = "dtlz2"
steps_per_evaluation = 8400

[crash_region]
centre = [0.4, 0.6, 0.4, 0.6, 0.4]
radius = 1.05
ends_early = true

[calibration]
ideal = [0.0, 0.0, 0.0]
reference = [1.5, 1.5, 1.5]
"""


def test_the_robust_batch_rule_follows_a_full_evaluations_time_in_a_run(tmp_path):
    """The robust rule (tuning.batch) by hand on a run whose every input is declared: a finished run
    costs the paper's 20 s (8400 steps), a crashed one less (it ends early), the overhead is 19.6 s,
    so the ratio is ceil(19.6 / (0.2 * 20)) = 5, and S_k = min(5, 2 S_k-1, floor(n / 4)), at least 1,
    at most the budget left (n: the observations so far):

        k      1  2  3  4  5   6   7   8   9  10  11  12
        n      5  6  7  8  10  12  15  18  22  27  32  37
        S_k    1  1  1  2  2   3   3   4   5   5   5   3

    floor(n / 4) binds at k = 2, 3 (ceil would give 2) and the ratio at k = 10, 11, where an estimate
    that let the crashed runs' shorter times in (the median of all runs, most of which crash here, or
    the mean of the last batch) would ask for 6. The one finished run of the initial design makes
    the estimate a full run's 20 s from k = 1 on, whichever points the optimizer asks later."""
    from adaptive_mpc.tuning.archive import Archive

    scenario = tmp_path / "crashy_early.toml"
    scenario.write_text(CRASHY_EARLY)
    s = run(tmp_path, "TSEMO-A-VDP", str(scenario), budget_evals=40, declared_overhead_s=19.6, time_model="paper",
            batch_rule="robust")
    archive = Archive.read(s.archive)
    rows, its = archive.rows(), archive.iterations()
    archive.close()
    initial = [r.result for r in rows if r.iteration == 0]
    assert [r.feasible for r in initial] == [False, False, True, False, False]
    assert all(r.steps < 8400 for r in initial if not r.feasible)  # crashes cost less than a full run
    assert [it["batch_size"] for it in its] == [5, 1, 1, 1, 2, 2, 3, 3, 4, 5, 5, 5, 3]
    assert s.evaluations == 40


def test_overhead_accounting_adds_up(tmp_path):
    s = run(tmp_path, "TSEMO-1-C", budget_evals=8)
    h = s.history
    assert sum(it["sim_steps"] for it in h) == 8 * 8400
    total_overhead_steps = sum(it["overhead_steps"] for it in h)
    assert s.steps_used == pytest.approx(8 * 8400 + total_overhead_steps)
    assert h[-1]["cum_overhead_steps"] == pytest.approx(total_overhead_steps)
    for it in h:
        per_step = it["cum_sim_time_s"] / it["cum_sim_steps"]
        assert it["overhead_steps"] == pytest.approx(it["overhead_s"] / per_step)


def test_budget_in_steps_counts_overhead(tmp_path):
    """1 s per evaluation of 8400 steps and 0.5 s of overhead per iteration (declared, so no wall time
    is read): an iteration of 3 costs 3 * 8400 + 4200 steps, so a budget of 10 * 8400 ends after
    three (88200 steps, 9 evaluations); without the overhead a fourth would start (75600 < 84000)."""
    s = run(tmp_path, "Rand", budget_evals=None, budget_steps=10 * 8400, batch_size=3, time_model=1.0,
            declared_overhead_s=0.5)
    assert s.evaluations == 9
    assert s.steps_used == pytest.approx(3 * (3 * 8400 + 4200))


def test_archive_of_another_run_is_refused(tmp_path):
    s = run(tmp_path, "Rand", budget_evals=6)
    with pytest.raises(ArchiveError, match="optimizer is 'Rand'"):
        calibrate(CalibrationSettings(scenario="dtlz2", optimizer="NSGA-II", budget_evals=6, archive=s.archive,
                                    resume=True, backend="serial", out=tmp_path / "x.json"))
    with pytest.raises(ArchiveError, match="scenario_id is 'dtlz2'"):
        calibrate(CalibrationSettings(scenario=str(DATA / "dtlz2_slow.toml"), optimizer="Rand", budget_evals=6,
                                    archive=s.archive, resume=True, backend="serial", out=tmp_path / "x.json"))
    with pytest.raises(ArchiveError, match="already exists"):
        calibrate(CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=6, archive=s.archive,
                                    backend="serial", out=tmp_path / "x.json"))


def test_archive_is_one_complete_file(tmp_path):
    s = run(tmp_path, "NSGA-II", budget_evals=150)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["NSGA-II-0.json", "NSGA-II-0.sqlite"]  # no -wal, no lock
    db = sqlite3.connect(s.archive)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    n_done, = db.execute("SELECT COUNT(*) FROM evaluations WHERE status='done'").fetchone()
    n_pending, = db.execute("SELECT COUNT(*) FROM evaluations WHERE status='pending'").fetchone()
    assert n_done == 150 and n_pending == 50  # the rest of the second generation waits for a resume
    meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
    assert meta["optimizer"] == "NSGA-II" and meta["scenario_id"] == "dtlz2" and len(meta["scenario_hash"]) == 64
    assert "package_version" in meta
    cols = {r[1] for r in db.execute("PRAGMA table_info(evaluations)")}
    assert {"theta", "j1", "j2", "j3", "feasible", "reason", "steps", "wall_time_s", "optimizer", "seed",
            "iteration", "batch_index"} <= cols


def test_resume_extends_a_finished_run_exactly(tmp_path):
    """A run resumed with a larger budget equals one run with that budget from the start."""
    a = run(tmp_path, "NSGA-II", budget_evals=150, seed=3)
    b = calibrate(CalibrationSettings(scenario="dtlz2", optimizer="NSGA-II", seed=3, budget_evals=250,
                                    archive=a.archive, resume=True, backend="serial", out=tmp_path / "b.json"))
    c = run(tmp_path / "c", "NSGA-II", budget_evals=250, seed=3)
    assert b.resumed_evaluations == 150 and b.evaluations == 250
    assert b.hypervolume == pytest.approx(c.hypervolume)


def test_a_worker_that_raises_is_a_failed_evaluation(tmp_path):
    s = run(tmp_path, "Rand", str(DATA / "dtlz2_faulty.toml"), budget_evals=24, backend="process", batch_size=8)
    assert s.evaluations == 24
    db = sqlite3.connect(s.archive)
    rows = db.execute("SELECT reason, detail FROM evaluations WHERE reason='exception'").fetchall()
    assert rows and all("injected fault" in d for _, d in rows)
    assert s.crashes >= len(rows)


def test_a_worker_that_dies_is_a_failed_evaluation(tmp_path):
    s = run(tmp_path, "Rand", str(DATA / "dtlz2_dying.toml"), budget_evals=24, backend="process", batch_size=8, seed=1)
    assert s.evaluations == 24
    db = sqlite3.connect(s.archive)
    dead = db.execute("SELECT detail FROM evaluations WHERE reason='exception'").fetchall()
    assert dead and all("died" in d for (d,) in dead)
    # the others were evaluated normally
    assert db.execute("SELECT COUNT(*) FROM evaluations WHERE status='done'").fetchone()[0] == 24


def test_small_real_urban_calibration_writes_a_valid_table(tmp_path):
    s = calibrate(CalibrationSettings(scenario="urban", optimizer="TSEMO-A-VDP", seed=0, budget_evals=20,
                                    backend="process", out=tmp_path / "urban.json"))
    assert s.evaluations == 20 and s.archive == str(tmp_path / "urban.sqlite")
    table = load_table(tmp_path / "urban.json")
    assert table.scenario_id == "urban" and table.evaluations == 20 and table.crashes == s.crashes
    assert table.objective_names == ["J1", "J2", "J3"] and table.objective_units == ["m/s", "m", "m/s^2"]
    assert 1 <= len(table.rows) <= 20 - s.crashes
    from adaptive_mpc.control.weights import theta_to_weights

    for row in table.rows:
        assert row.weights == theta_to_weights(row.theta).as_dict()
        assert all(v > 0 for v in row.objectives.values())
    # the rows of each front are mutually non-dominated in that front's objectives; every row is on one
    assert table.situations == ["curve", "straight_slow", "straight"] and table.episodes == []
    assert table.controller.solver == "rti-gn-daqp" and table.vehicle["m_kg"] == pytest.approx(1093.3)
    for front in ["run", *table.situations]:
        on = [r for r in table.rows if front in r.fronts]
        assert on, front
        y = np.array([[(r.objectives if front == "run" else r.situations[front].objectives)[k]
                       for k in ("J1", "J2", "J3")] for r in on])
        for i in range(len(y)):
            assert not np.any(np.all(y <= y[i], axis=1) & np.any(y < y[i], axis=1)), front
    assert all(r.fronts for r in table.rows)
    assert s.hypervolume == pytest.approx(table.hypervolume) and s.hypervolume > 0


def test_a_mobo_run_can_start_from_the_scenarios_default_theta(tmp_path):
    """Where most of the box crashes (parking), the initial design may open with the known working
    default; the archive records it, so a resume must ask for the same start."""
    from adaptive_mpc.errors import ConfigError
    from adaptive_mpc.scenario import load_scenario

    urban = load_scenario("urban")[0]
    s = run(tmp_path, "TSEMO-A-VDP", "urban", budget_evals=5, start_from_default=True, backend="serial")
    db = sqlite3.connect(s.archive)
    first = json.loads(db.execute("SELECT theta FROM evaluations WHERE iteration=0 AND batch_index=0").fetchone()[0])
    assert np.allclose(first, urban.controller.default_theta)
    meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
    assert np.allclose(np.array(meta["settings"]["start"]) * 7 - 3, [urban.controller.default_theta])
    with pytest.raises(ArchiveError, match="settings"):
        calibrate(CalibrationSettings(scenario="urban", optimizer="TSEMO-A-VDP", budget_evals=6, resume=True,
                                    archive=s.archive, backend="serial", out=tmp_path / "again.json"))
    with pytest.raises(ConfigError, match="MOBO variants"):
        run(tmp_path / "r", "Rand", "urban", budget_evals=5, start_from_default=True)


def test_the_archive_read_back_gives_the_loops_own_cost_totals(tmp_path):
    """cumulative_steps (the benchmark's view of an archive) agrees with the Cost the loop kept: after
    each iteration's last evaluation, the same simulation steps, and the same overhead steps once
    that iteration's tell is added."""
    from adaptive_mpc.tuning.archive import Archive
    from adaptive_mpc.tuning.cost import cumulative_steps

    s = run(tmp_path, "TSEMO-A-C", budget_evals=14)
    archive = Archive.open(s.archive, {})
    rows, iterations = archive.rows(), {it["iteration"]: it for it in archive.iterations()}
    archive.close()
    sim, over = cumulative_steps(rows, iterations)
    assert len(sim) == len(over) == 14 and np.all(np.diff(sim) > 0) and np.all(np.diff(over) >= 0)
    last = {}
    for i, row in enumerate(r for r in rows if r.done):
        last[row.iteration] = i
    for k, i in last.items():
        it = iterations[k]
        tell_share = it["tell_overhead_s"] / it["overhead_s"]
        assert sim[i] == it["cum_sim_steps"]
        assert over[i] + tell_share * it["overhead_steps"] == pytest.approx(it["cum_overhead_steps"])


class _Seen:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def evaluation(self, row, cost):
        self.log.append((self.name, "evaluation", cost.evaluations))

    def iteration(self, k, progress, front):
        self.log.append((self.name, "iteration", k))


def test_every_observer_sees_every_evaluation_and_iteration_replayed_ones_first(tmp_path):
    from adaptive_mpc.tuning.calibrate import Calibration

    first = run(tmp_path, "Rand", budget_evals=6, batch_size=3)
    log: list = []
    cfg = CalibrationSettings(scenario="dtlz2", optimizer="Rand", budget_evals=9, batch_size=3, archive=first.archive,
                            resume=True, backend="serial", out=tmp_path / "resumed.json")
    Calibration(cfg, observers=[_Seen("a", log), _Seen("b", log)]).run()
    for name in "ab":
        mine = [(kind, n) for who, kind, n in log if who == name]
        assert [n for kind, n in mine if kind == "evaluation"] == list(range(1, 10))
        assert [n for kind, n in mine if kind == "iteration"] == [0, 1, 2]
    assert log[0] == ("a", "evaluation", 1) and log[1] == ("b", "evaluation", 1)  # fanned out in order


@pytest.mark.parametrize("optimizer", ["TSEMO-A-VDPF", "TSEMO-A-VDPF-warp", "qLogNEHVI-A-VDPF"])
def test_the_feasibility_constrained_acquisitions_run_without_falling_back(tmp_path, optimizer):
    """Where most of the box crashes every ask carries the feasibility output; neither TSEMO's
    constrained NSGA-II nor qLogNEHVI's outcome constraint may fall back to random points."""
    from adaptive_mpc.tuning.calibrate import Calibration

    cal = Calibration(CalibrationSettings(scenario=str(DATA / "dtlz2_crashy.toml"), optimizer=optimizer,
                                        budget_evals=10, backend="serial", out=tmp_path / "t.json",
                                        declared_overhead_s=1.0))
    s = cal.run()
    assert s.crashes > 0 and cal.optimizer._constrained
    assert s.fallbacks == 0, [it["notes"] for it in s.history]


def crash_shares(tmp_path, optimizer, graded=True, seeds=range(3), budget=40):
    """Crash share and hypervolume per seed of ``optimizer`` on the spheres with the crash ball over
    their Pareto set (tests/data/spheres_crash.toml), evaluation time (6 s) and overhead (2 s)
    declared, so the batches (5, then 2 at a time) are the same on every machine."""
    from adaptive_mpc.tuning.calibrate import Calibration

    shares = []
    for seed in seeds:
        cal = Calibration(CalibrationSettings(scenario=str(DATA / "spheres_crash.toml"), optimizer=optimizer, seed=seed,
                                            budget_evals=budget, backend="serial",
                                            out=tmp_path / f"{optimizer}-{graded}-{seed}.json", batch_size=2,
                                            declared_overhead_s=2.0))
        if not graded:
            cal.optimizer.feasibility.graded = False
        s = cal.run()
        assert s.evaluations == budget
        shares.append((s.crashes / s.evaluations, s.hypervolume))
    return np.array(shares).T


#: The crash-aware variant the crash-ball tests hold: the default (TSEMO-A-VDPF's crash handling, its
#: objectives warped; TSEMO-A-VDPF itself gave the same outcomes, README)
CRASH_AWARE = "TSEMO-A-VDPF-warp"
#: Seeds of the crash-ball comparison with Rand. Over three seeds the outcome was decided by the
#: arithmetic's last bits: the same code, on one machine, gave TSEMO-A-VDPF crash shares of 0.15,
#: 0.19 and 0.20 (bar 0.183) and median HVs of 0.148 to 0.183 (Rand's 0.159) under three of MKL's
#: code paths (``MKL_CBWR``). Seeds 3-9 of both were the other way round from seeds 0-2 often
#: enough to move the means: over ten the shares are 0.135 against Rand's 0.39.
CRASH_BALL_SEEDS = range(10)


@pytest.fixture(scope="module")
def vdpf_on_the_crash_ball(tmp_path_factory):
    return crash_shares(tmp_path_factory.mktemp("vdpf"), CRASH_AWARE, seeds=CRASH_BALL_SEEDS)


def test_the_crash_aware_variant_crashes_at_most_half_as_often_as_random_search(tmp_path, vdpf_on_the_crash_ball):
    """37 % of the box crashes, right over the Pareto set: over ten seeds at 40 evaluations
    the crash-aware default's mean crash share is at most half of Rand's, and its median hypervolume is
    larger."""
    (rand, rand_hv), (vdpf, vdpf_hv) = crash_shares(tmp_path, "Rand", seeds=CRASH_BALL_SEEDS), vdpf_on_the_crash_ball
    assert np.mean(vdpf) <= 0.5 * np.mean(rand), (vdpf, rand)
    assert np.median(vdpf_hv) > np.median(rand_hv), (vdpf_hv, rand_hv)


def test_the_feasibility_model_does_worse_without_the_crash_information(tmp_path, vdpf_on_the_crash_ball):
    """Withheld: the feasibility model told only whether each run crashed (+1 / -1), not how far
    a crashed run got nor how far a finished one stayed from crashing; it then crashes more often
    (seeds 0-2)."""
    graded, _ = vdpf_on_the_crash_ball
    graded = graded[:3]
    withheld, _ = crash_shares(tmp_path, CRASH_AWARE, graded=False)
    assert np.mean(graded) < np.mean(withheld), (graded, withheld)


@needs("optuna")
def test_every_optimizer_asks_and_tells_on_one_core(tmp_path):
    """The loop holds torch's intra-op threads and the BLAS libraries' to one around a peer's ask and
    tell as around the MOBOs' own math (a library's second thread beside the busy workers cost Ax
    several-fold), on resume too, and gives the threads back afterwards."""
    import torch
    from threadpoolctl import threadpool_info

    from adaptive_mpc.tuning.calibrate import Calibration

    seen = []

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def _seen(self, what):
            blas = [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]
            seen.append((what, torch.get_num_threads(), max(blas, default=1)))

        def ask(self, n):
            self._seen("ask")
            return self.inner.ask(n)

        def tell(self, *args):
            self._seen("tell")
            return self.inner.tell(*args)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for budget, resume in ((6, False), (9, True)):
            cal = Calibration(CalibrationSettings(scenario="dtlz2", optimizer="Optuna-TPE", budget_evals=budget,
                                                batch_size=3, backend="serial", out=tmp_path / "t.json",
                                                resume=resume, declared_overhead_s=0.0))
            cal.optimizer = Recording(cal.optimizer)
            cal.run()
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert [w for w, *_ in seen] == ["ask", "tell"] * 2 + ["tell", "ask", "tell"], seen
    assert {(threads, blas) for _, threads, blas in seen} == {(1, 1)}, seen
