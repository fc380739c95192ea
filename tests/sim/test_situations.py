"""Situations: the policy file, the classifier with hysteresis, labels that match the map, and
situation-resolved objectives that recombine to the whole run's."""

import math

import numpy as np
import pytest

from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.sim.simulation import make_simulation, result_of
from adaptive_mpc.sim.situations import PolicyError, SituationClassifier, WorldSituations, load_situations, policy_path


@pytest.fixture(scope="module")
def policy():
    return load_policy()[0]


@pytest.fixture(scope="module")
def urban_run():
    sim = make_simulation(load_scenario("urban")[0])
    return sim, sim.run(sim.default_theta)


def test_the_shipped_policy_names_every_worlds_situations(policy):
    assert policy.for_world("urban").names == ("curve", "straight_slow", "straight")
    assert policy.for_world("highway").names == ("lane_change", "follow", "cruise")
    assert policy.for_world("parking").names == ("final_approach", "reverse", "forward")


@pytest.mark.parametrize("old, new, fragment", [
    ("on = 0.015\noff = 0.01", "on = 0.015\noff = 0.02", "urban.rules.0"),
    ('signal = "lane_change"', 'signal = "blinker"', "highway.rules.0.signal"),
    ('name = "follow"', 'name = "lane_change"', "situation names must be distinct"),
    ('default = "forward"', 'default = "Forward!"', "parking.default"),
    ("on = 3.0", "on = nan", "highway.rules.1.on"),
    ("reservation = { J1 = 1.0 }, min_margin = 0.5 }          # precision",
     "reservation = { J4 = 1.0 }, min_margin = 0.5 }          # precision", "'J4': not an objective"),
    ("reservation = { J1 = 1.0 }, min_margin = 0.5 }          # precision",
     "reservation = { J1 = 1.0 }, min_margin = 1.5 }          # precision", "urban.preferences.curve.min_margin"),
    ("curve = { importance", "bend = { importance", "preferences for bend: not a situation"),
    ("importance = [0.2, 0.6, 0.2], reservation", "importance = [0.2, 0.6], reservation",
     "urban.preferences.curve.importance"),
])
def test_a_malformed_policy_names_the_field(tmp_path, old, new, fragment):
    text = policy_path().read_text()
    assert old in text
    path = tmp_path / "situations.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(PolicyError) as exc:
        load_policy(path)
    assert fragment in str(exc.value), str(exc.value)


def test_hysteresis_holds_a_situation_inside_the_band_and_on_missing_signals():
    rules = WorldSituations.model_validate({"default": "straight", "rules": [
        {"name": "curve", "signal": "curvature_preview_max_per_m", "when": "above", "on": 0.02, "off": 0.01}]})
    c = SituationClassifier(rules)
    seq = [0.0, 0.015, 0.021, 0.015, math.nan, 0.011, 0.009, 0.015]
    labels = [c.update({"curvature_preview_max_per_m": v}) for v in seq]
    assert labels == ["straight", "straight", "curve", "curve", "curve", "curve", "straight", "straight"]


def _mpc_s(out):
    return out.trajectory.mpc_signal("s_path_m")


def test_urban_labels_match_the_map(urban_run):
    """Every arc (radius <= 62 m on the ego lane) is a curve for its whole length, and every
    straight longer than two preview lengths is a straight somewhere (straight_slow in a 30 zone)."""
    sim, out = urban_run
    labels = np.array(out.situations)
    s = _mpc_s(out)
    lane = sim.world.lane
    starts = np.concatenate([[0.0], np.cumsum([seg.length_m for seg in lane.segments])[:-1]])
    for seg, s0 in zip(lane.segments, starts, strict=True):
        inside = (s >= s0) & (s < s0 + seg.length_m)
        if seg.kappa_per_m != 0:
            assert 1 / abs(seg.kappa_per_m) <= 62 and np.all(labels[inside] == "curve"), (s0, set(labels[inside]))
        else:
            v = float(np.max(sim.world.speed(np.array([s0, s0 + seg.length_m]))))
            if seg.length_m > 2 * v * sim.mpfc.config.horizon_s:
                zone = "straight_slow" if sim.world.speed.limit(s0 + seg.length_m / 2) * 3.6 < 40 else "straight"
                assert zone in set(labels[inside]), (s0, seg.length_m, set(labels[inside]))


def test_situation_objectives_recombine_to_the_whole_run(urban_run):
    sim, out = urban_run
    r = result_of(sim.default_theta, [(0, out)], 0.0, 1, sim.situations.names)
    assert sum(sit.time_share for sit in r.situations.values()) == pytest.approx(1.0)
    recombined = np.sqrt(sum(sit.time_share * np.square(sit.objectives) for sit in r.situations.values()))
    np.testing.assert_allclose(recombined, r.objectives, rtol=1e-12)
    assert r.situations["curve"].objectives[1] > r.situations["straight"].objectives[1]  # J2 is worse in curves


def test_a_finished_runs_margin_is_how_far_its_lateral_error_stayed_from_the_limit(urban_run):
    sim, out = urban_run
    limit = sim.scenario.crash.e_lat_max_m
    r = result_of(sim.default_theta, [(0, out)], 0.0, 1, (), limit)
    assert r.feasible and 0.0 < r.margin < 1.0
    assert r.margin == pytest.approx(1.0 - np.max(np.abs(out.trajectory["e_lat_m"])) / limit)
    assert result_of(sim.default_theta, [(0, out)], 0.0, 1, (), limit / 10).margin == 0.0  # beyond a tighter limit
    assert np.isnan(result_of(sim.default_theta, [(0, out)], 0.0).margin)  # no limit given: not known


def test_highway_lane_changes_and_following_are_labelled():
    sim = make_simulation(load_scenario("highway")[0])
    out = sim.run(sim.default_theta)
    labels = np.array(out.situations)
    changes = [e.k for e in sim.world.events]
    assert changes and all(labels[k] == "lane_change" for k in changes)
    assert {"lane_change", "follow", "cruise"} <= set(labels)


def test_parking_reverse_legs_are_labelled_reverse():
    sim = make_simulation(load_scenario("parking")[0])
    seen = []
    out = sim.run(sim.default_theta, hooks=[lambda ctx: seen.append((ctx.status["gear"], ctx.status["goal_distance_m"]))])
    labels = np.array(out.situations)
    gear, dist = np.array(seen).T
    assert np.any(gear == -1)
    far = dist >= 6.0  # outside the final approach's hysteresis band
    assert np.all(labels[far & (gear == -1)] == "reverse")
    assert np.all(labels[far & (gear == 1)] == "forward")
    assert np.all(labels[dist < 5.0] == "final_approach")


def test_an_evaluation_combines_its_episodes():
    sc = load_scenario("highway")[0]
    two = sc.model_copy(update={"calibration": sc.calibration.model_copy(update={"episodes": [0, 2]})})
    sim = make_simulation(two)
    r = sim.evaluate(sim.default_theta)
    assert r.feasible, r.detail
    runs = []
    for seed in (0, 2):
        sim.seed = seed
        runs.append((seed, sim.run(sim.default_theta)))
    assert r.steps == sum(o.trajectory.n for _, o in runs)
    np.testing.assert_allclose(r.objectives, result_of(sim.default_theta, runs, 0.0).objectives, rtol=1e-12)
    single = [result_of(sim.default_theta, [run], 0.0).objectives for run in runs]
    assert not np.allclose(r.objectives, single[0]) and not np.allclose(r.objectives, single[1])


def test_a_crash_in_any_episode_is_a_crash_naming_the_episode():
    sc = load_scenario("highway")[0]
    two = sc.model_copy(update={"calibration": sc.calibration.model_copy(update={"episodes": [0, 2]})})
    r = make_simulation(two).evaluate([-2.0, 2.0, 1.0, 1.0, 1.0])
    assert not r.feasible and r.detail.startswith("episode 0: lateral error")


def test_the_policy_digest_follows_the_rules_not_the_layout(tmp_path):
    text = policy_path().read_text()
    _, digest = load_policy()
    (tmp_path / "commented.toml").write_text("# another comment\n" + text.replace("\n\n", "\n\n\n"))
    assert load_policy(tmp_path / "commented.toml")[1] == digest
    (tmp_path / "moved.toml").write_text(text.replace("on = 0.015", "on = 0.02", 1))
    assert load_policy(tmp_path / "moved.toml")[1] != digest


def test_one_worlds_rules_stale_only_its_own_tables(tmp_path):
    text = policy_path().read_text()
    _, digests = load_policy()
    assert len(set(digests.values())) == len(digests)  # every world its own digest
    (tmp_path / "highway.toml").write_text(text.replace("on = 3.0", "on = 2.5", 1))
    edited = load_policy(tmp_path / "highway.toml")[1]
    assert edited["highway"] != digests["highway"]
    assert {k: v for k, v in edited.items() if k != "highway"} == {k: v for k, v in digests.items() if k != "highway"}


@pytest.mark.parametrize("old, new, fragment", [
    ('signal = "curvature_preview_max_per_m"', 'signal = "time_gap_s"', "urban.rules.0.signal: 'time_gap_s' is not"),
    ('signal = "goal_distance_m"', 'signal = "speed_limit_kmh"', "parking.rules.0.signal"),
    ("[parking]", "[parking_lot]", "parking_lot: not a world"),
])
def test_a_rule_may_watch_only_its_worlds_signals_and_every_world_needs_its_section(tmp_path, old, new, fragment):
    path = tmp_path / "situations.toml"
    path.write_text(policy_path().read_text().replace(old, new, 1))
    for load in (load_policy, load_situations):
        with pytest.raises(PolicyError) as exc:
            load(path)
        assert fragment in str(exc.value), str(exc.value)


def test_an_evaluations_situations_carry_their_spread_over_episodes(tmp_path):
    """Three parking episodes: each situation's standard error is that of the episodes' own RMS
    values, over the episodes it occurred in; it survives the archive and lands in a table row."""
    from adaptive_mpc.schedule.table import SituationObjectives
    from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES
    from adaptive_mpc.tuning.archive import Archive, _situation

    sim = make_simulation(load_scenario("parking")[0], situations=load_policy()[0].for_world("parking"))
    theta = sim.default_theta
    runs = []
    for seed in (0, 1, 2):
        sim.seed = seed
        runs.append((seed, sim.run(theta)))
    whole = sim.result(theta, runs, 0.0)
    single = [sim.result(theta, [run], 0.0) for run in runs]
    assert whole.feasible and whole.situations
    for name, sit in whole.situations.items():
        per = [s.situations[name].objectives for s in single if s.situations[name].time_share > 0]
        assert sit.episodes == len(per)
        if len(per) >= 2:
            np.testing.assert_allclose(sit.se, np.std(per, axis=0, ddof=1) / math.sqrt(len(per)), rtol=1e-12)
        else:
            assert all(math.isnan(v) for v in sit.se)
        for one in single:  # one episode has no spread
            assert all(math.isnan(v) for v in one.situations[name].se)
    assert any(s.episodes == 3 and np.all(np.asarray(s.se) > 0) for s in whole.situations.values())

    archive = Archive.create(tmp_path / "a.sqlite", {"scenario": "parking"})
    archive.begin_iteration(0, np.array([theta]), 0.0, "x", 0)
    archive.record(0, 0, whole)
    back = archive.rows()[0].result.situations
    archive.close()
    for name, sit in whole.situations.items():
        assert back[name].episodes == sit.episodes
        np.testing.assert_array_equal(back[name].se, sit.se)
        row = SituationObjectives(**sit.to_dict())
        assert row.episodes == sit.episodes and (row.se is None) == (sit.episodes < 2)
        assert row.se is None or list(row.se) == list(OBJECTIVE_NAMES)
    old = _situation([0.5, 0.1, 0.2, 0.3])  # archived before spreads were kept
    assert old.episodes is None and all(math.isnan(v) for v in old.se) and old.objectives == (0.1, 0.2, 0.3)
