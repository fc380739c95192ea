"""The library as a new user meets it: the stable names of ``adaptive_mpc``, the shipped tables
found from any working directory, and a step context that cannot be built by position."""

import dataclasses

import pytest

import adaptive_mpc


def test_the_situation_policy_and_the_shipped_tables_are_stable_names():
    for name in ("SituationPolicy", "load_policy", "shipped_table", "shipped_tables_dir"):
        assert name in adaptive_mpc.__all__, name
    policy, digests = adaptive_mpc.load_policy()
    assert isinstance(policy, adaptive_mpc.SituationPolicy)
    assert set(digests) >= {"urban", "highway", "parking"}


def test_the_shipped_tables_are_found_outside_the_repository(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ADAPTIVE_MPC_TABLES", raising=False)
    _, scenario_hash = adaptive_mpc.load_scenario("urban")
    table = adaptive_mpc.shipped_table("urban", scenario_hash)
    assert table.scenario_id == "urban" and table.rows
    assert (adaptive_mpc.shipped_tables_dir() / "urban.json").is_file()
    assert adaptive_mpc.shipped_tables_dir().is_absolute()


def test_a_kind_without_a_shipped_table_is_refused_naming_those_there_are():
    from adaptive_mpc.schedule.table import TableError

    with pytest.raises(TableError, match=r"no shipped table for 'nowhere'.*shipped: highway, parking, urban"):
        adaptive_mpc.shipped_table("nowhere")
    with pytest.raises(TableError, match="another version of scenario 'urban'"):
        adaptive_mpc.shipped_table("urban", "0" * 64)


def test_a_step_context_is_built_from_keywords_only():
    with pytest.raises(TypeError):
        adaptive_mpc.StepContext(0, 0.0, 10.0)  # once: 10.0 became the state, not a speed
    ctx = adaptive_mpc.StepContext(k=0, t_s=0.0, v_mps=10.0)
    assert ctx.v_mps == 10.0 and ctx.state is None
    assert all(f.kw_only for f in dataclasses.fields(adaptive_mpc.StepContext))
