"""Compiled CasADi functions: the same numbers as the interpreted ones, and every way compiling
can fail falls back to the interpreted function with the reason reported."""

import os
import stat

import casadi as ca
import numpy as np
import pytest

from adaptive_mpc import codegen
from adaptive_mpc.codegen import FastFunction, compiler
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import make_simulation

needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler")


def _function(name="f"):
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    y = ca.vertcat(ca.sin(x[0]) * p[0] + ca.atan(x[1] / p[1]), ca.sqrt(ca.sumsqr(x)) * ca.exp(-x[2]))
    return ca.Function(name, [x, p], [y, ca.jacobian(y, x)])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ADAPTIVE_MPC_CACHE", str(tmp_path))
    monkeypatch.delenv("ADAPTIVE_MPC_CODEGEN", raising=False)
    return tmp_path


@needs_cc
def test_compiled_equals_interpreted_bit_for_bit(cache):
    f = _function()
    fast = FastFunction(f)
    assert fast.wait(120).startswith("compiled"), fast.status
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, p = rng.normal(size=3), rng.uniform(0.5, 2.0, size=2)
        got = [r.copy() for r in fast(x, p)]
        want = [np.array(v.nonzeros()) for v in f(x, p)]
        for g, w in zip(got, want):
            assert np.array_equal(g, w)


@needs_cc
def test_a_second_instance_loads_the_cached_library(cache):
    FastFunction(_function()).wait(120)
    again = FastFunction(_function())
    assert again.status.startswith("compiled")  # found in the cache at construction, nothing to wait for


def test_switched_off_by_the_environment(cache, monkeypatch):
    monkeypatch.setenv("ADAPTIVE_MPC_CODEGEN", "0")
    fast = FastFunction(_function())
    assert fast.status == "interpreted (ADAPTIVE_MPC_CODEGEN=0)"
    assert np.allclose(fast(np.ones(3), np.ones(2))[0], np.asarray(_function()(np.ones(3), np.ones(2))[0]).ravel())
    assert not list(cache.rglob("*.so"))


def test_no_compiler_is_reported(cache, monkeypatch):
    monkeypatch.setattr(codegen, "compiler", lambda: None)
    assert FastFunction(_function()).status == "interpreted (no C compiler found)"


def test_a_failing_compiler_falls_back_with_its_message(cache, monkeypatch, tmp_path):
    bad = tmp_path / "badcc"
    bad.write_text("#!/bin/sh\necho 'fatal error: this compiler is broken' >&2\nexit 1\n")
    bad.chmod(bad.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CC", str(bad))
    f = _function("g")
    fast = FastFunction(f)
    status = fast.wait(60)
    assert status.startswith("interpreted (compiling failed") and "this compiler is broken" in status
    assert np.allclose(fast(np.ones(3), np.ones(2))[0], np.asarray(f(np.ones(3), np.ones(2))[0]).ravel())
    # the failure is remembered: the next process does not try again
    assert FastFunction(_function("g")).status.startswith("interpreted (compiling failed")


@needs_cc
def test_the_library_outlives_the_process_that_started_it(cache):
    """The compiler runs detached: a short command that exits at once still leaves the library."""
    import subprocess
    import sys

    code = ("import casadi as ca, sys; sys.path.insert(0, %r); from test_codegen import _function; "
            "from adaptive_mpc.codegen import FastFunction; FastFunction(_function('h'))") % os.path.dirname(__file__)
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "ADAPTIVE_MPC_CACHE": str(cache)},
                   capture_output=True)
    fast = FastFunction(_function("h"))
    assert fast.wait(120).startswith("compiled"), fast.status


@needs_cc
def test_an_urban_lap_is_the_same_compiled_and_interpreted(monkeypatch):
    """The default θ's objectives, margin and crash class do not depend on whether the QP data are
    compiled (the shipped tables and every archive were made with one or the other)."""
    scenario, _ = load_scenario("urban")
    sim = make_simulation(scenario)
    assert sim.mpfc.wait_compiled(300).startswith("compiled"), sim.mpfc.codegen_status
    compiled = sim.evaluate(sim.default_theta)
    monkeypatch.setenv("ADAPTIVE_MPC_CODEGEN", "0")
    from adaptive_mpc.control import mpfc as mpfc_module
    from adaptive_mpc.vehicle import plant as plant_module

    mpfc_module._build.cache_clear()
    plant_module._interval_function.cache_clear()
    try:
        sim = make_simulation(scenario)
        assert sim.mpfc.codegen_status.startswith("interpreted")
        interpreted = sim.evaluate(sim.default_theta)
    finally:
        mpfc_module._build.cache_clear()
        plant_module._interval_function.cache_clear()
    assert compiled.feasible and interpreted.feasible
    assert np.array_equal(compiled.objectives, interpreted.objectives)
    assert compiled.margin == interpreted.margin and compiled.steps == interpreted.steps
