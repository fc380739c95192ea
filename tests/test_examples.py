"""The examples run as documented: a controller the project did not write, scheduled."""

import ast
import importlib.util
from pathlib import Path

import numpy as np

EXAMPLES = Path(__file__).parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_foreign_casadi_mpc_is_scheduled_through_the_weights_callback(capsys):
    ex = _load("foreign_mpc")
    # nothing of the project's controller in it: its own model, cost, solver and plant
    tree = ast.parse((EXAMPLES / "foreign_mpc.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | \
        {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert {m for m in imported if m and m.startswith("adaptive_mpc")} == {"adaptive_mpc"}  # the top level only
    runs = ex.main(45.0)  # past the first curves and the 30 km/h zone
    printed = capsys.readouterr().out
    scheduled, held = runs["scheduled"], next(v for k, v in runs.items() if k != "scheduled")
    for r in (scheduled, held):
        assert r["steps"] == 450 and r["s_m"] > 400.0  # it drove the lap's first 45 s
        assert r["e_lat_max_m"] < 0.5 and np.isfinite(r["score"])
    assert set(scheduled["measured"]) == {"curve", "straight", "straight_slow"}
    assert scheduled["weight_updates"] > held["weight_updates"] == 1  # switches and ramps reached the MPC
    assert "score" in printed and printed.count("\n") == 2
