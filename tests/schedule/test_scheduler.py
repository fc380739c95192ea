"""The runtime scheduler on hand-made tables and contexts: selection by situation, hysteresis and
dwell, the theta ramp, holding on what it cannot schedule; and on the shipped urban table in the
real closed loop."""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.scheduler import Scheduler, SchedulerError
from adaptive_mpc.schedule.table import ParetoRow, ParetoTable
from adaptive_mpc.sim.world import StepContext
from tests.conftest import ROOT

SITUATIONS = ["curve", "straight_slow", "straight"]
# row 0 is precise in curves, row 1 comfortable on straights, row 2 in between
ROWS = [([2.0, -1.0, 0.0, 0.0, 1.0], {"curve": (0.1, 0.05, 2.6), "straight_slow": (0.1, 0.05, 0.9),
                                      "straight": (0.1, 0.05, 1.9)}),
        ([0.0, 1.0, 1.0, 1.0, 1.0], {"curve": (0.1, 0.20, 2.2), "straight_slow": (0.1, 0.08, 0.3),
                                     "straight": (0.1, 0.08, 1.2)}),
        ([1.0, 0.0, 0.5, 0.5, 1.0], {"curve": (0.1, 0.10, 2.4), "straight_slow": (0.1, 0.06, 0.6),
                                     "straight": (0.1, 0.06, 1.5)})]


def _table(unseen: tuple[str, ...] = ()) -> ParetoTable:
    """The hand-made table; situations in ``unseen`` never occurred in any row's evaluation."""
    names = ("J1", "J2", "J3")
    rows = [ParetoRow(theta=theta, weights=theta_to_weights(theta).as_dict(),
                      objectives=dict(zip(names, objs["straight"], strict=True)),
                      situations={s: {"time_share": 0.0 if s in unseen else 1 / 3,
                                      "objectives": None if s in unseen else dict(zip(names, objs[s], strict=True))}
                                  for s in SITUATIONS},
                      fronts=["run", *SITUATIONS]) for theta, objs in ROWS]
    return ParetoTable(scenario_id="urban", scenario_hash="0" * 64, policy_hash=load_policy()[1]["urban"],
                       controller={"sample_time_s": 0.1, "horizon_steps": 20, "solver": "rti-gn-daqp"},
                       vehicle=None, episodes=[], situations=SITUATIONS, optimizer="TSEMO-A-VDP", seed=0,
                       budget={"evals": 10}, ideal=[0.0, 0.0, 0.5], reference=[2.0, 0.6, 2.5], evaluations=10,
                       crashes=0, hypervolume=0.5, archive="x.sqlite", package_version="0", rows=rows)


class _Controller:
    def __init__(self):
        self.kappa = 0.0
        self.path = SimpleNamespace(max_abs_curvature=lambda a, b: self.kappa)
        self.config = SimpleNamespace(horizon_s=2.0)
        self.gear = 1
        self.set = theta_to_weights([1.0, -1.0, 0.0, 0.0, 1.0])

    @property
    def weights(self):
        return self.set.as_vector()

    def set_weights(self, w):
        self.set = w


def _ctx(k: int, mpfc: _Controller, kappa: float, limit_kmh: float = 50.0) -> StepContext:
    mpfc.kappa = kappa
    return StepContext(k=k, t_s=0.1 * k, state=np.zeros(6), s_m=10.0 * k, v_mps=10.0, v_des_mps=10.0,
                       status={"speed_limit_mps": limit_kmh / 3.6}, mpfc=mpfc)


def _scheduler(table: ParetoTable | None = None, **kw) -> Scheduler:
    kw.setdefault("tolerance", 0.0)  # exact selection; near ties are tested on their own
    s = Scheduler({"urban": table or _table()}, load_policy()[0], **kw)
    s.use("urban")
    return s


def test_each_situation_gets_its_preferred_row():
    s, mpfc = _scheduler(instant=True), _Controller()
    assert s.update(_ctx(0, mpfc, 0.0)).row == 1  # straight: comfort first -> the comfortable row
    d = s.update(_ctx(30, mpfc, 0.05))  # after the dwell time, a curve ahead
    assert d.situation == "curve" and d.row == 0  # precision -> the precise row
    assert np.allclose(mpfc.weights, theta_to_weights(ROWS[0][0]).as_vector())


def test_near_ties_go_to_the_row_closest_to_the_weights_in_force():
    # in curves rows 0 and 2 score 0.2002 and 0.2003: exactly, row 0 (precise) is better; within a
    # near-tie tolerance, row 2, nearer in theta to the straight row 1 in force, is taken instead
    for tolerance, row in ((0.0, 0), (0.02, 2)):
        s, mpfc = _scheduler(instant=True, tolerance=tolerance), _Controller()
        assert s.update(_ctx(0, mpfc, 0.0)).row == 1
        assert s.update(_ctx(30, mpfc, 0.05)).row == row


def test_a_signal_oscillating_around_a_threshold_switches_once_per_dwell_at_most():
    s, mpfc = _scheduler(dwell_s=2.0), _Controller()
    switches, last = [], None
    for k in range(100):  # 10 s; the curvature jumps across the whole hysteresis band every 0.3 s
        d = s.update(_ctx(k, mpfc, 0.02 if (k // 3) % 2 else 0.0))
        if d.situation != last:
            switches.append(k)
            last = d.situation
    gaps = np.diff(switches[1:] if len(switches) > 1 else [])
    assert len(switches) > 1 and np.all(np.diff(switches[1:]) >= 20) and switches[1] >= 3
    assert len(gaps) <= 4


def test_a_step_in_the_signal_gives_exactly_one_switch_and_the_ramp_takes_ramp_s():
    s, mpfc = _scheduler(ramp_s=1.0, dwell_s=2.0), _Controller()
    decisions = [s.update(_ctx(k, mpfc, 0.0 if k < 40 else 0.05)) for k in range(80)]
    situations = [d.situation for d in decisions]
    assert situations[:40] == ["straight"] * 40 and situations[40:] == ["curve"] * 40
    start, end = np.array(ROWS[1][0]), np.array(ROWS[0][0])
    assert np.allclose(decisions[39].theta, start)
    assert np.allclose(decisions[45].theta, start + 0.5 * (end - start))  # half way after 0.5 s
    assert decisions[45].ramp_progress == pytest.approx(0.5)
    assert np.allclose(decisions[50].theta, end) and decisions[50].ramp_progress == 1.0
    assert all(np.allclose(d.theta, end) for d in decisions[50:])


def test_instant_mode_switches_at_once():
    s, mpfc = _scheduler(instant=True, dwell_s=0.0), _Controller()
    s.update(_ctx(0, mpfc, 0.0))
    assert np.allclose(s.update(_ctx(1, mpfc, 0.05)).theta, ROWS[0][0])


def test_what_cannot_be_scheduled_holds_the_weights_with_a_warning():
    s, mpfc = _scheduler(_table(unseen=("curve",)), dwell_s=0.0), _Controller()
    s.update(_ctx(0, mpfc, 0.0))
    held = mpfc.weights
    with pytest.warns(UserWarning, match="no scheduled row"):
        d = s.update(_ctx(1, mpfc, 0.05))
    assert d.situation == "straight" and np.allclose(mpfc.weights, held)


def test_a_first_situation_that_cannot_be_scheduled_keeps_the_controllers_weights():
    s, mpfc = _scheduler(_table(unseen=("straight",)), dwell_s=0.0), _Controller()
    before = mpfc.weights
    with pytest.warns(UserWarning, match="no scheduled row"):
        d = s.update(_ctx(0, mpfc, 0.0))
    assert d.row == -1 and np.allclose(mpfc.weights, before)
    assert s.update(_ctx(1, mpfc, 0.05)).situation == "curve"  # and schedules once it can


def test_tables_and_policy_that_do_not_fit_are_refused():
    t = _table()
    with pytest.raises(SchedulerError, match="no objectives for situation"):
        Scheduler({"urban": t.model_copy(update={"situations": ["curve"]})}, load_policy()[0])
    with pytest.raises(SchedulerError, match="other urban situation rules"):
        Scheduler({"urban": t.model_copy(update={"policy_hash": "f" * 64})}, load_policy()[0])
    # one's own track of the kind: its table schedules it (check_scenario matches id and file)
    Scheduler({"urban": t.model_copy(update={"scenario_id": "my_town"})}, load_policy()[0]).use("urban")
    with pytest.raises(SchedulerError, match="no table for scenario kind 'parking'"):
        Scheduler({"urban": t}, load_policy()[0]).use("parking")
    with pytest.raises(SchedulerError, match="use"):
        Scheduler({"urban": t}, load_policy()[0]).update(_ctx(0, _Controller(), 0.0))


def _documented_loop() -> str:
    text = (ROOT / "docs" / "concepts" / "scheduling.md").read_text()
    section = text.split("### Embedding it in one's own loop", 1)[1]
    return section.split("```python", 1)[1].split("```", 1)[0]


def test_the_documented_own_loop_schedules_without_the_projects_controller(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(compile(_documented_loop(), "docs/concepts/scheduling.md", "exec"), scope)
    d, s, sched = scope["decision"], scope["s"], scope["scheduler"]
    assert s > 250.0  # 30 s along the lane
    assert d.situation in ("curve", "straight", "straight_slow") and d.row >= 0
    assert sched.situation is not None and not sched.warnings
    # the weights reached the callback by name, and they are the row's in force
    assert scope["in_force"] == d.named_weights
    assert set(d.named_weights) >= {"q_xy", "q_psi", "q_a", "r_a", "r_omega", "r_v"}
    printed = capsys.readouterr().out.splitlines()  # one line per switch, the start first
    assert len(printed) >= 3 and "start in 'straight'" in printed[0] and "-> 'curve'" in printed[1]


def test_a_step_context_without_a_rules_signal_warns_once_naming_the_situation():
    s = Scheduler.from_files(on_weights=lambda w: None)
    s.use("urban")
    with pytest.warns(UserWarning) as caught:
        for k in range(3):  # the speed limit given under its status name, not as the signal
            s.update(StepContext(k=k, t_s=0.1 * k, v_mps=10.0, v_des_mps=10.0,
                                 signals={"curvature_preview_max_per_m": 0.0, "speed_limit_mps": 8.0}))
    assert sum("situation 'straight_slow' is never detected" in str(w.message) for w in caught) == 1
    assert sum("never detected" in w for w in s.warnings) == 1
    assert any("'speed_limit_mps': not a signal" in w for w in s.warnings)


def test_a_foreign_controllers_failed_solves_and_lateral_error_reach_the_supervisor():
    from adaptive_mpc.scenario import load_scenario

    got = []
    s = Scheduler.from_files(on_weights=got.append)
    s.check_scenario(*load_scenario("urban"))  # the crash limit of lateral error: 1.5 m
    s.use("urban")
    safe = s.safe_rows["urban"]

    def ctx(k, **kw):
        return StepContext(k=k, t_s=0.1 * k, v_mps=10.0, v_des_mps=10.0,
                           signals={"curvature_preview_max_per_m": 0.0, "speed_limit_kmh": 50.0}, **kw)

    s.update(ctx(0, e_lat_m=0.0, solve_ok=True))
    d = s.update(ctx(1, e_lat_m=0.0, solve_ok=False))
    assert not d.intervention
    d = s.update(ctx(2, e_lat_m=0.0, solve_ok=False))
    assert d.intervention and d.row == safe and "failed MPC solves" in d.supervisor
    s2 = Scheduler.from_files(on_weights=got.append)
    s2.check_scenario(*load_scenario("urban"))
    s2.use("urban")
    s2.update(ctx(0, e_lat_m=0.0))
    d = s2.update(ctx(1, e_lat_m=1.3))  # beyond 0.85 of the 1.5 m limit: severe
    assert d.intervention and d.row == s2.safe_rows["urban"] and "lateral error" in d.supervisor
    assert got[-1] == d.named_weights  # the safe row's weights went out through the callback at once


def test_in_the_closed_loop_curve_weights_are_in_force_before_each_curve_and_nothing_is_rebuilt():
    from adaptive_mpc.control import mpfc as mpfc_module
    from adaptive_mpc.scenario import load_scenario
    from adaptive_mpc.sim.simulation import make_simulation

    sim = make_simulation(load_scenario("urban")[0])
    scheduler = Scheduler.from_files("calibration")
    scheduler.use("urban")
    decisions = []
    builds = mpfc_module._build.cache_info().misses
    solver = sim.mpfc.solver_id
    out = sim.run(sim.default_theta, hooks=[lambda ctx: decisions.append(scheduler.update(ctx))])
    assert out.reason.value == "ok", out.detail
    assert sim.mpfc.solver_id == solver and mpfc_module._build.cache_info().misses == builds
    s = out.trajectory.mpc_signal("s_path_m")
    lane = sim.world.lane
    starts = np.concatenate([[0.0], np.cumsum([seg.length_m for seg in lane.segments])[:-1]])
    curve_theta = None
    for seg, s0 in zip(lane.segments, starts, strict=True):
        if seg.kappa_per_m == 0 or s0 < 1.0:
            continue
        k = int(np.searchsorted(s, s0))  # the first MPC step at or past the curve's start
        d = decisions[k]
        assert d.situation == "curve" and d.ramp_progress == 1.0, (s0, d)
        curve_theta = d.theta
    assert curve_theta is not None
    switches = sum(1 for a, b in itertools.pairwise(decisions) if a.row != b.row)
    assert switches >= 4  # in and out of the loop's curves


def _with_spread(table: ParetoTable, situation: str, se: dict[int, tuple]) -> ParetoTable:
    """``table`` with the standard errors ``se[row]`` of ``situation``'s objectives."""
    rows = []
    for i, row in enumerate(table.rows):
        sits = dict(row.situations)
        if i in se:
            sits[situation] = sits[situation].model_copy(update={"se": dict(zip(("J1", "J2", "J3"), se[i],
                                                                                 strict=True)), "episodes": 10})
        rows.append(row.model_copy(update={"situations": sits}))
    return table.model_copy(update={"rows": rows})


def test_caution_prefers_the_row_whose_estimate_does_not_rest_on_noise():
    # in curves row 0 is the most precise (J2 0.05) but its J2 spreads by 0.05 over the episodes;
    # row 2 (J2 0.10) is certain: taken pessimistically (mean + 1 SE: 0.10 vs 0.10 and more J3) ...
    table = _with_spread(_table(), "curve", {0: (0.0, 0.05, 0.0), 2: (0.0, 0.001, 0.0)})
    picks = {}
    for caution in (0.0, 2.0):
        s, mpfc = _scheduler(table, instant=True, caution=caution, dwell_s=0.0), _Controller()
        picks[caution] = s.update(_ctx(0, mpfc, 0.05)).row
    assert picks == {0.0: 0, 2.0: 2}
    # a table's refinement sets the caution of live selection; an explicit one overrides it
    assert Scheduler({"urban": table}, load_policy()[0]).caution_for("urban") == 0.0


def _refined(table: ParetoTable, rows: dict, preferences: str | None = None, caution: float = 1.5) -> ParetoTable:
    from adaptive_mpc.schedule.table import RefinedSchedule

    digest = preferences or load_policy()[0].for_world("urban").preferences_digest()
    schedule = RefinedSchedule(preferences=digest, rows=rows, caution=caution, episodes=[], tolerance=0.005,
                               dwell_s=2.0, ramp_s=1.0, caution_scores={"0": 0.2}, start_score=0.2, score=0.1, runs=9)
    return table.model_copy(update={"schedule": schedule})


def test_a_refined_schedule_is_used_for_the_preferences_it_was_made_for_only():
    table = _refined(_table(), {"curve": 2, "straight": 0})
    s, mpfc = _scheduler(table, instant=True), _Controller()
    assert s.caution_for("urban") == 1.5
    assert s.update(_ctx(0, mpfc, 0.0)).row == 0  # straight: the refined row, not the live choice (1)
    assert s.update(_ctx(30, mpfc, 0.05)).row == 2  # curve: refined
    assert s.update(_ctx(60, mpfc, 0.0, limit_kmh=30.0)).row == 1  # straight_slow: not refined, live
    live = _scheduler(table, instant=True, refined=False)
    assert live.update(_ctx(0, _Controller(), 0.0)).row == 1
    other = _scheduler(_refined(_table(), {"curve": 2, "straight": 0}, preferences="f" * 64), instant=True)
    assert other.update(_ctx(0, _Controller(), 0.0)).row == 1  # made for other preferences: ignored
    chosen = _scheduler(table, instant=True, choices={"urban": {"straight": 2}})
    assert chosen.update(_ctx(0, _Controller(), 0.0)).row == 2  # explicit choices come first
    with pytest.raises(SchedulerError, match="no situation 'bend'"):
        _scheduler(table, choices={"urban": {"bend": 0}})


def test_a_refined_schedule_naming_what_the_table_lacks_is_refused(tmp_path):
    from adaptive_mpc.schedule.table import TableError, load_table

    for rows, fragment in (({"bend": 0}, "schedule.rows.bend: not a situation"),
                           ({"curve": 7}, "schedule.rows.curve: row 7 is not a row")):
        data = _refined(_table(), {"curve": 0}).model_dump(mode="json")
        data["schedule"]["rows"] = rows
        path = tmp_path / "t.json"
        path.write_text(__import__("json").dumps(data))
        with pytest.raises(TableError, match=fragment):
            load_table(path)


def _robust(table: ParetoTable, margins: dict[int, float | None]) -> ParetoTable:
    """The table with each row's robustness: ``margins[i]`` its worst margin under ``wet`` (None: it
    crashed on one of two episodes there)."""
    from adaptive_mpc.schedule.table import RowRobustness

    rows = []
    for i, row in enumerate(table.rows):
        m = margins[i]
        wet = RowRobustness(episodes=2, crashed=int(m is None), margin=m if m is not None else 0.3)
        rows.append(row.model_copy(update={"robustness": {"wet": wet, "heavy": RowRobustness(episodes=2, crashed=0,
                                                                                           margin=0.95)}}))
    return table.model_copy(update={"rows": rows})


def _policy_with(**preference_fields):
    """The shipped policy with ``preference_fields`` set on every urban preference."""
    policy = load_policy()[0]
    world = policy.for_world("urban")
    prefs = {n: p.model_copy(update=preference_fields) for n, p in world.preferences.items()}
    return type(policy)({**policy.worlds, "urban": world.model_copy(update={"preferences": prefs})})


def test_a_reservation_on_the_worst_case_margin_keeps_fragile_rows_out():
    from adaptive_mpc.schedule.selection import candidate_front
    from adaptive_mpc.schedule.table import worst_margin

    # in curves row 0 is the precise one, but it crashed on a wet road; row 2 keeps 0.6 of the limit
    table = _robust(_table(), {0: None, 1: 0.8, 2: 0.6})
    assert [worst_margin(r.robustness) for r in table.rows] == [0.0, 0.8, 0.6]
    picks = {}
    for margin in (None, 0.5, 0.7, 0.99):
        s = Scheduler({"urban": table}, _policy_with(min_margin=margin), instant=True, tolerance=0.0)
        s.use("urban")
        picks[margin] = s.update(_ctx(0, _Controller(), 0.05)).row
    # none: the precise row; 0.5: row 0 out, row 2 the most precise left; 0.7: only row 1 keeps it;
    # 0.99: no row does, and the reservation gives way (every row stays a candidate)
    assert picks == {None: 0, 0.5: 2, 0.7: 1, 0.99: 0}
    pref = _policy_with(min_margin=0.5).for_world("urban").preferences["curve"]
    assert candidate_front(table, "curve", pref)[0] == [1, 2]
    assert candidate_front(_table(), "curve", pref)[0] == [0, 1, 2]  # robustness not measured: no effect


def test_a_margin_reservation_outside_0_1_is_refused_naming_the_field(tmp_path):
    from adaptive_mpc.schedule.policy import Preference

    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="min_margin"):
            Preference(importance=[1, 1, 1], min_margin=bad)
