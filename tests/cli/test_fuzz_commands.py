"""Property-based fuzzing through the commands: one place of a shipped input file is mutated (a
scenario, a mission, the situation policy, a Pareto table; and a recording's bytes) and the file
is handed to the command that reads it (``simulate``, ``calibrate`` for a test problem, ``run
--mission``, ``run --policy``, ``run --tables``, ``table show``, ``review``). Every case ends with
exit status 0, or 2 and the project's one error message; never a traceback, never a hang.

The runs are short: every world's run is cut after ``CAP_MPC_STEPS`` MPC steps (the worlds'
``max_mpc_steps`` wrapped, which also fails a case whose run would be longer than
``MAX_PLANT_ROWS`` plant rows: a time limit that a load accepted but a machine cannot run). The
default suite draws a few cases per file kind; ``-m slow`` draws ``SLOW_CASES`` per kind.
"""

import copy
import importlib
import inspect
import json
import pkgutil
import shutil
import signal
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim import synthetic, worlds
from adaptive_mpc.sim.registry import closed_loop_kinds, scenario_seed
from adaptive_mpc.sim.worlds.urban import UrbanWorld
from tests.conftest import ROOT
from tests.fuzzing import VALUES, paths

CAP_MPC_STEPS = 15  # 1.5 s of a run at the shipped 10 Hz
MAX_PLANT_ROWS = 2_000_000  # longer than any scenario a machine should be asked to run uncut
CASE_TIMEOUT_S = 120  # one case (a mission's three legs, each cut short) takes seconds
FAST_CASES = 20  # per file kind in the default suite
FAST_REVIEWS = 8  # each decodes the recording in a child process (a second)
SLOW_CASES = 2000  # per file kind with -m slow

SCENARIOS = {p.stem: tomllib.loads(p.read_text()) for p in sorted((ROOT / "scenarios").glob("*.toml"))
             if p.stem != "situations"}
MISSIONS = {p.stem: tomllib.loads(p.read_text()) for p in sorted((ROOT / "scenarios" / "missions").glob("*.toml"))}
POLICY = tomllib.loads((ROOT / "scenarios" / "situations.toml").read_text())
#: the shipped scenarios whose world has episodes (``simulate --seed``)
EPISODIC = {name for name, doc in SCENARIOS.items() if doc.get("kind") != "synthetic"
            and scenario_seed(load_scenario(ROOT / "scenarios" / f"{name}.toml")[0]) is not None}
TABLES = {kind: json.loads((ROOT / "calibration" / f"{kind}.json").read_text()) for kind in closed_loop_kinds()}
#: every world module's classes that set the time limit of a run (``World.max_mpc_steps``)
WORLD_MODULES = [importlib.import_module(f"{worlds.__name__}.{m.name}") for m in pkgutil.iter_modules(worlds.__path__)]
WORLD_CLASSES = [cls for module in WORLD_MODULES for cls in vars(module).values()
                 if inspect.isclass(cls) and cls.__module__ == module.__name__
                 and isinstance(vars(cls).get("max_mpc_steps"), property)]
SCALES = (0, 1e-300, 1e-6, 1e-3, 0.1, 0.5, 0.9, 1.1, 2, 10, 1e3, 1e6, 1e300, -1, -0.5)
NO_OUTPUTS = ["--no-rerun", "--baseline", "none", "--no-progress", "--json"]


class Hang(Exception):
    pass


@pytest.fixture(autouse=True)
def _short_runs(monkeypatch):
    """Every world's run cut after CAP_MPC_STEPS (a test problem's sleep after 10 ms); a run longer
    than MAX_PLANT_ROWS fails the case."""
    assert WORLD_CLASSES
    for cls in WORLD_CLASSES:
        full = cls.max_mpc_steps.fget

        def capped(self, full=full):
            steps = full(self)
            rows = steps * self.rows_per_interval
            assert rows <= MAX_PLANT_ROWS, f"a run of {steps} MPC steps ({rows} plant rows) was started"
            return min(steps, CAP_MPC_STEPS)

        monkeypatch.setattr(cls, "max_mpc_steps", property(capped))
    # a synthetic problem's eval_time_s is a real sleep standing in for a simulation's cost
    monkeypatch.setattr(synthetic, "time", SimpleNamespace(perf_counter=time.perf_counter,
                                                           sleep=lambda s: time.sleep(min(s, 0.01))))


def _alarm(signum, frame):
    raise Hang(f"no answer within {CASE_TIMEOUT_S} s")


def _invoke(args: list[str]):
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_TIMEOUT_S)
    try:
        return CliRunner().invoke(app, args)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _check(result, args: list[str], mutation: str) -> None:
    """Exit 0 (with --json: one standard JSON object), or exit 2 and one error message (a first
    line, then at most the lines naming fields)."""
    where = f"{' '.join(args)}\n  after {mutation}"
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        import traceback

        trace = "".join(traceback.format_exception(result.exception))
        raise AssertionError(f"{where}\n  escaped as {type(result.exception).__name__}:\n{trace}")
    assert result.exit_code in (0, 2), f"{where}\n  exit {result.exit_code}: {result.output[-2000:]}"
    assert "Traceback" not in result.output, f"{where}\n{result.output[-2000:]}"
    if result.exit_code == 0 and "--json" in args:  # exactly one standard JSON object (no NaN, no Infinity)
        def refuse(constant):
            raise AssertionError(f"{where}\n  {constant} in the JSON output")

        assert isinstance(json.loads(result.stdout, parse_constant=refuse), dict), f"{where}\n{result.stdout[:500]}"
    if result.exit_code == 2:
        lines = [line for line in result.stderr.splitlines() if not line.startswith("warning:")]
        errors = [i for i, line in enumerate(lines) if line.startswith("error:")]
        assert len(errors) == 1, f"{where}\n  not one error message:\n{result.stderr[-2000:]}"
        rest = lines[errors[0] + 1:]
        assert all(line.startswith("  ") for line in rest), f"{where}\n  stray lines:\n{result.stderr[-2000:]}"


def _one_leaf(data, doc: dict) -> tuple[dict, str]:
    """``doc`` with one place replaced by a drawn value, deleted, or a key added; and what was done."""
    doc = copy.deepcopy(doc)
    path = data.draw(st.sampled_from(paths(doc)))
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    action = data.draw(st.sampled_from(["replace", "replace", "replace", "scale", "scale", "delete", "add"]))
    name = ".".join(map(str, path))
    old = parent[path[-1]]
    if action == "scale" and isinstance(old, int | float) and not isinstance(old, bool):
        # an edit that often still loads: the number a little or a lot off, as a person might type it
        factor = data.draw(st.sampled_from(SCALES))
        value = type(old)(old * factor) if isinstance(old, float) or float(old * factor).is_integer() else old * factor
        parent[path[-1]] = value
        return doc, f"{name} = {value!r} ({old!r} x {factor:g})"
    if action in ("replace", "scale"):
        value = data.draw(VALUES)
        parent[path[-1]] = value
        return doc, f"{name} = {value!r}"
    if action == "delete" or not isinstance(parent, dict):
        del parent[path[-1]]
        return doc, f"{name} deleted"
    key, value = data.draw(st.text(min_size=1, max_size=8)), data.draw(VALUES)
    parent[key] = value
    return doc, f"{'.'.join(map(str, path[:-1] + (key,)))} = {value!r} added"


def _mutated_toml(data, doc: dict, path: Path) -> str | None:
    """Write ``doc`` with one place mutated to ``path``; what was done, or None where the result is
    not representable in TOML (a None, a huge int)."""
    mutated, mutation = _one_leaf(data, doc)
    try:
        path.write_text(tomli_w.dumps(mutated))
    except (TypeError, ValueError, OverflowError):
        return None
    return mutation


def _scenario_case(data, tmp: Path):
    name = data.draw(st.sampled_from(sorted(SCENARIOS)))
    path = tmp / f"{name}.toml"
    if (mutation := _mutated_toml(data, SCENARIOS[name], path)) is None:
        return None
    if SCENARIOS[name]["kind"] == "synthetic":
        args = ["calibrate", "--scenario", str(path), "--budget-evals", "2", "--backend", "serial",
                "--out", str(tmp / "out" / "t.json"), "--no-progress", "--json"]
    else:
        args = ["simulate", "--scenario", str(path), "--json", "--no-progress"]
        if data.draw(st.booleans()) and name in EPISODIC:
            args += ["--seed", str(data.draw(st.integers(0, 5)))]
    return args, f"{name}.toml: {mutation}"


def _mission_case(data, tmp: Path):
    name = data.draw(st.sampled_from(sorted(MISSIONS)))
    path = tmp / f"{name}.toml"
    if (mutation := _mutated_toml(data, MISSIONS[name], path)) is None:
        return None
    return ["run", "--mission", str(path), *NO_OUTPUTS], f"missions/{name}.toml: {mutation}"


def _policy_case(data, tmp: Path):
    path = tmp / "situations.toml"
    if (mutation := _mutated_toml(data, POLICY, path)) is None:
        return None
    mission = data.draw(st.sampled_from(["tour", "tracks-unseen"]))
    extra = data.draw(st.sampled_from([[], ["--allow-stale"], ["--allow-stale", "--live-selection"]]))
    return ["run", "--mission", mission, "--policy", str(path), *extra, *NO_OUTPUTS], f"situations.toml: {mutation}"


def _table_case(data, tmp: Path):
    kind = data.draw(st.sampled_from(sorted(TABLES)))
    doc, mutation = _one_leaf(data, TABLES[kind])
    tables = tmp / "tables"
    tables.mkdir(exist_ok=True)
    for other in TABLES:
        shutil.copy(ROOT / "calibration" / f"{other}.json", tables / f"{other}.json")
    path = tables / f"{kind}.json"
    path.write_text(json.dumps(doc))  # NaN and Infinity included, as Python writes them
    how = data.draw(st.sampled_from(["show", "situation", "run", "run-stale"]))
    if how == "show":
        args = ["table", "show", str(path)]
    elif how == "situation":
        situations = doc.get("situations") if isinstance(doc, dict) else None
        name = situations[0] if isinstance(situations, list) and situations and isinstance(situations[0], str) \
            else "curve"
        args = ["table", "show", str(path), "--situation", name]
    else:
        args = ["run", "--scenario", kind, "--tables", str(tables), *(["--allow-stale"] if how == "run-stale" else []),
                *NO_OUTPUTS]
    return args, f"calibration/{kind}.json: {mutation}"


KINDS = {"scenario": _scenario_case, "mission": _mission_case, "policy": _policy_case, "table": _table_case}


def _fuzz(kind: str, data, tmp_path_factory) -> None:
    tmp = tmp_path_factory.mktemp(kind)
    case = KINDS[kind](data, tmp)
    if case is None:
        return
    args, mutation = case
    _check(_invoke(args), args, mutation)


def _settings(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                           HealthCheck.data_too_large])


@pytest.mark.parametrize("kind", sorted(KINDS))
@_settings(FAST_CASES)
@given(data=st.data())
def test_a_mutated_file_through_its_command_runs_or_is_refused_in_one_message(kind, data, tmp_path_factory):
    _fuzz(kind, data, tmp_path_factory)


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(KINDS))
@_settings(SLOW_CASES)
@given(data=st.data())
def test_many_mutated_files_through_their_commands(kind, data, tmp_path_factory):
    _fuzz(kind, data, tmp_path_factory)


def test_the_shipped_files_run_through_their_commands(tmp_path):
    """The unmutated bases pass the same checks with exit 0 (the harness itself works)."""
    for args in (["simulate", "--scenario", "urban", "--json", "--no-progress"],
                 ["run", "--mission", "tour", *NO_OUTPUTS],
                 ["table", "show", str(ROOT / "calibration" / "urban.json")]):
        result = _invoke(args)
        _check(result, args, "nothing")
        assert result.exit_code == 0, result.output


def test_a_run_longer_than_a_machine_can_run_fails_the_case(monkeypatch):
    """The harness catches what the loader let through and the run would choke on."""
    monkeypatch.setattr(UrbanWorld, "rows_per_interval", property(lambda self: MAX_PLANT_ROWS + 1))
    args = ["simulate", "--scenario", "urban", "--json", "--no-progress"]
    with pytest.raises(AssertionError, match="escaped as AssertionError"):
        _check(_invoke(args), args, "nothing")


def _recording(tmp: Path) -> Path:
    path = tmp / "run.rrd"
    result = _invoke(["simulate", "--scenario", "urban", "--json", "--no-progress", "--rerun", str(path)])
    assert result.exit_code == 0, result.output
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    # the cut is the autouse fixture's, which is function-scoped: cut this one by hand
    with pytest.MonkeyPatch.context() as mp:
        full = UrbanWorld.max_mpc_steps.fget
        mp.setattr(UrbanWorld, "max_mpc_steps", property(lambda self: min(full(self), CAP_MPC_STEPS)))
        return _recording(tmp_path_factory.mktemp("rrd")).read_bytes()


def _review_case(data, raw: bytes, tmp: Path):
    how = data.draw(st.sampled_from(["truncate", "flip", "splice"]))
    if how == "truncate":
        cut = data.draw(st.integers(0, len(raw)))
        out, mutation = raw[:cut], f"cut at byte {cut} of {len(raw)}"
    elif how == "flip":
        at = data.draw(st.integers(0, len(raw) - 1))
        out, mutation = raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:], f"byte {at} flipped"
    else:
        junk = data.draw(st.binary(max_size=64))
        at = data.draw(st.integers(0, len(raw)))
        out, mutation = raw[:at] + junk + raw[at:], f"{len(junk)} bytes inserted at {at}"
    path = tmp / "run.rrd"
    path.write_bytes(out)
    return ["review", str(path), "--json", "--no-open"], f"run.rrd: {mutation}"


@_settings(FAST_REVIEWS)
@given(data=st.data())
def test_a_damaged_recording_is_reviewed_or_refused_in_one_message(recording, data, tmp_path_factory):
    args, mutation = _review_case(data, recording, tmp_path_factory.mktemp("review"))
    _check(_invoke(args), args, mutation)


@pytest.mark.slow
@_settings(SLOW_CASES)
@given(data=st.data())
def test_many_damaged_recordings(recording, data, tmp_path_factory):
    args, mutation = _review_case(data, recording, tmp_path_factory.mktemp("review"))
    _check(_invoke(args), args, mutation)


def test_a_scenario_whose_lap_never_ends_is_refused_at_load_naming_the_field(tmp_path):
    """``speed_limits.1.kmh = 1e-300``: the lap at that limit would take longer than a lap may."""
    doc = json.loads(json.dumps(SCENARIOS["urban"]))
    doc["speed_limits"][1]["kmh"] = 1e-300
    path = tmp_path / "slow.toml"
    path.write_text(tomli_w.dumps(doc))
    result = _invoke(["simulate", "--scenario", str(path), "--json", "--no-progress"])
    assert result.exit_code == 2 and "speed_limits.1.kmh" in result.stderr, result.output


def test_a_recording_whose_decoder_aborts_is_refused_in_one_message(recording, tmp_path, monkeypatch):
    """rerun's decoder can panic in a thread of its own on a damaged file, which aborts the process:
    the recording is decoded in a child, whose death is the file's refusal, not the command's."""
    import subprocess

    from adaptive_mpc.viz import review

    path = tmp_path / "run.rrd"
    path.write_bytes(recording)
    real_run = subprocess.run

    def aborting(cmd, **kwargs):
        return real_run([cmd[0], "-c", "import os; os.abort()"], **kwargs)

    monkeypatch.setattr(review.subprocess, "run", aborting)
    args = ["review", str(path), "--json", "--no-open"]
    result = _invoke(args)
    _check(result, args, "a decoder that aborts")
    assert result.exit_code == 2 and "its decoder crashed" in result.stderr


def test_a_control_character_in_a_policy_key_is_quoted_in_the_message(tmp_path):
    """A key such as '\\x1e' (a record separator, a line break to ``str.splitlines``) is named
    quoted, so the message stays one message."""
    doc = json.loads(json.dumps(POLICY))
    doc["\x1e"] = []
    path = tmp_path / "situations.toml"
    path.write_text(tomli_w.dumps(doc))
    args = ["run", "--mission", "tour", "--policy", str(path), *NO_OUTPUTS]
    result = _invoke(args)
    _check(result, args, "a key '\\x1e' added")
    assert result.exit_code == 2 and "'\\x1e': not a world" in result.stderr, result.stderr


def test_a_time_limit_of_more_plant_steps_than_a_run_may_take_is_refused_at_load(tmp_path):
    doc = json.loads(json.dumps(SCENARIOS["urban"]))
    doc["simulation"] = {"plant_dt_s": 1e-4, "time_limit_factor": 100.0}
    doc["controller"]["sample_time_s"] = 0.1
    path = tmp_path / "long.toml"
    path.write_text(tomli_w.dumps(doc))
    result = _invoke(["simulate", "--scenario", str(path), "--json", "--no-progress"])
    assert result.exit_code == 2 and "simulation.time_limit_factor" in result.stderr, result.output
