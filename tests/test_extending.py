"""docs/extending.md, followed step by step: every code block of the guide runs here.

A block whose first line names a file (``# new file PATH``, ``# at the end of PATH``, ``# in PATH,
before | after | replacing the line starting "…"``) is applied to a copy of the package (src/,
scenarios/ and the shipped tables, in tmp_path); the section's other blocks then run, in order and
in one namespace, in a Python process that imports the copy. The scheduler's section edits nothing
and runs here, against the package itself.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "extending.md"
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
EDIT = re.compile(r'^# (?:new file (?P<new>\S+)|at the end of (?P<end>\S+)|in (?P<path>\S+), '
                  r'(?P<where>before|after|replacing) the line starting "(?P<anchor>.*)")$')


def sections() -> dict[str, list[tuple[str, str]]]:
    """The guide's ``## `` sections: their (language, code) blocks, in order."""
    out = {}
    for part in GUIDE.read_text(encoding="utf-8").split("\n## ")[1:]:
        title, _, body = part.partition("\n")
        out[title.strip()] = FENCE.findall(body)
    return out


def apply_edit(root: Path, block: str) -> bool:
    """Apply a block that names a file under ``root``; False for a block that does not."""
    first, _, body = block.partition("\n")
    m = EDIT.match(first)
    if m is None:
        return False
    if m["new"]:
        target = root / m["new"]
        assert not target.exists(), f"{m['new']} exists already"
        target.write_text(body, encoding="utf-8")
        return True
    if m["end"]:
        target = root / m["end"]
        target.write_text(target.read_text(encoding="utf-8").rstrip("\n") + "\n\n\n" + body, encoding="utf-8")
        return True
    target = root / m["path"]
    lines = target.read_text(encoding="utf-8").splitlines(keepends=True)
    hits = [i for i, line in enumerate(lines) if line.startswith(m["anchor"])]
    assert len(hits) == 1, f"{m['path']}: {len(hits)} lines start with {m['anchor']!r} (the guide's edit needs one)"
    i = hits[0]
    new = body.splitlines(keepends=True)
    if m["where"] == "before":
        lines[i:i] = new
    elif m["where"] == "after":
        lines[i + 1:i + 1] = new
    else:
        lines[i:i + 1] = new
    target.write_text("".join(lines), encoding="utf-8")
    return True


def test_an_edit_applies_where_its_first_line_says(tmp_path):
    (tmp_path / "a.py").write_text("one\ntwo\nthree\n")
    assert apply_edit(tmp_path, '# in a.py, before the line starting "two"\nzero\n')
    assert apply_edit(tmp_path, '# in a.py, after the line starting "thr"\nfour\n')
    assert apply_edit(tmp_path, '# in a.py, replacing the line starting "one"\nONE\n')
    assert apply_edit(tmp_path, "# at the end of a.py\nfive\n")
    assert apply_edit(tmp_path, "# new file b.py\nsix\n")
    assert not apply_edit(tmp_path, "from x import y\n")
    assert (tmp_path / "a.py").read_text() == "ONE\nzero\ntwo\nthree\nfour\n\n\nfive\n"
    assert (tmp_path / "b.py").read_text() == "six\n"
    with pytest.raises(AssertionError, match="0 lines start with 'nowhere'"):
        apply_edit(tmp_path, '# in a.py, after the line starting "nowhere"\nx\n')


def _copy_of_the_package(tmp_path: Path) -> Path:
    root = tmp_path / "copy"
    shutil.copytree(ROOT / "src" / "adaptive_mpc", root / "src" / "adaptive_mpc",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "scenarios", root / "scenarios")
    (root / "calibration").mkdir()
    for table in (ROOT / "calibration").glob("*.json"):
        shutil.copy(table, root / "calibration")
    return root


def follow(section: str, tmp_path: Path, checks: str = "") -> dict:
    """Apply a section's edits to a copy of the package, then run its other blocks and ``checks``
    (code that sets ``out``, a JSON-ready dict) in a process that imports the copy; ``out`` and
    what the blocks printed (``out["printed"]``)."""
    blocks = sections()[section]
    assert blocks, section
    root = _copy_of_the_package(tmp_path)
    code = []
    for lang, body in blocks:
        if lang in ("python", "toml") and not apply_edit(root, body):
            assert lang == "python", f"{section}: a TOML block that names no file:\n{body}"
            code.append(body)
    assert code, f"{section}: no block to run"
    work = tmp_path / "work"
    work.mkdir()
    script = "\n".join([*code, "out = {}", checks,
                        "import adaptive_mpc, json",
                        "out['package'] = adaptive_mpc.__file__",
                        "print('@@' + json.dumps(out))"])
    env = {k: v for k, v in os.environ.items() if not k.startswith("ADAPTIVE_MPC_") and k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(root / "src")
    done = subprocess.run([sys.executable, "-c", script], cwd=work, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    printed, _, result = done.stdout.rpartition("@@")
    out = json.loads(result)
    assert out["package"].startswith(str(root)), out["package"]  # the copy ran, not the package
    out["printed"] = printed.splitlines()
    return out


def test_a_new_world_runs_through_the_closed_loop_with_its_situations(tmp_path):
    out = follow("A new world", tmp_path, checks="\n".join([
        "out['reason'] = outcome.reason.value",
        "out['situations'] = sorted(set(outcome.situations))",
        "out['feasible'] = result.feasible",
        "out['s_end'] = float(outcome.trajectory['s_m'][-1])",
        "out['length'] = sim.world.initial_path.length_m",
        "from adaptive_mpc.sim.registry import closed_loop_kinds",
        "out['kinds'] = list(closed_loop_kinds())",
        "out['table_rows'] = len(scheduler.tables['toy'].rows)",
        "out['table_situations'] = scheduler.tables['toy'].situations",
        "out['scheduled'] = scheduled.reason.value",
        "out['rows_used'] = len({tuple(w) for w in scheduled.trajectory.weights_timeline})",
    ]))
    assert out["reason"] == "ok" and out["feasible"]
    assert out["situations"] == ["bend", "straight"]
    assert out["s_end"] >= out["length"]
    assert out["kinds"] == ["urban", "highway", "parking", "toy"]
    assert out["printed"][0].startswith("ok ") and out["printed"][0].endswith("['bend', 'straight']")
    # calibrated into a table with the toy world's situations, and scheduled from it
    assert out["table_rows"] >= 1 and out["table_situations"] == ["bend", "straight"]
    assert out["scheduled"] == "ok" and out["rows_used"] >= 1


def test_a_new_signal_labels_steps_and_the_old_table_is_refused(tmp_path):
    out = follow("A new situation signal", tmp_path, checks="out['labels'] = labels")
    assert out["labels"] == ["straight", "lagging", "lagging", "straight"]
    assert out["printed"][0] == "['straight', 'lagging', 'lagging', 'straight']"
    assert "urban.json was calibrated with other urban situation rules than the policy" in out["printed"][1]


def test_a_new_optimizer_calibrates_through_ask_and_tell_into_the_archive(tmp_path):
    out = follow("A new optimizer", tmp_path, checks="\n".join([
        "import sqlite3",
        "out['evaluations'] = summary.evaluations",
        "out['optimizer'] = table.optimizer",
        "out['rows'] = len(table.rows)",
        "out['archived'] = sqlite3.connect(summary.archive).execute('select count(*) from evaluations').fetchone()[0]",
    ]))
    assert out["evaluations"] == 24 and out["optimizer"] == "Toy" and out["rows"] > 0
    assert out["archived"] == 24


def test_a_new_scheduler_swaps_weights_as_a_hook_and_behind_the_schedulers_interface(capsys):
    (first, second) = [body for lang, body in sections()["A new scheduler"] if lang == "python"]
    scope: dict = {}
    exec(compile(first, "extending.md: a scheduler as a hook", "exec"), scope)
    outcome, bands, rows = scope["outcome"], scope["bands"], scope["rows"]
    assert outcome.reason.value == "ok", outcome.detail
    assert {band for _, band in bands.switches} == {"slow", "fast"} and len(bands.switches) >= 3
    expected = {tuple(np.round(bands.weights[b].as_vector(), 12)) for b in ("slow", "fast")}
    in_force = {tuple(np.round(w, 12)) for w in scope["weights_in_force"]}
    assert in_force == expected  # every step ran with one of the two rows' weights, both used
    exec(compile(second, "extending.md: behind the Scheduler's interface", "exec"), scope)
    assert scope["handed_over"] == [bands.weights["slow"].as_dict(), bands.weights["fast"].as_dict()]
    printed = capsys.readouterr().out.splitlines()
    assert printed[-2:] == [f"0.0 s v_des 8.0 m/s: slow: row {rows['straight_slow']}",
                            f"0.5 s v_des 13.9 m/s: fast: row {rows['straight']}"]
