"""The wheel: the package, the scenario files and every shipped table (``calibration/*.json``,
installed as ``adaptive_mpc/calibration/`` where ``schedule.table.shipped_tables_dir`` finds them),
never the large ``.sqlite`` archives beside them. Built from a copy of the project with one table
more than it ships, so a hand-written list of tables in pyproject.toml fails here."""

import shutil
import subprocess
import sys
import zipfile

from tests.conftest import ROOT

CALIBRATION = ROOT / "calibration"
NEW_TABLE = "a_new_world.json"


def _copy_of_the_project(dest):
    """What the wheel is built from (pyproject.toml, README, .gitignore, src/, scenarios/) and
    calibration/ with its tables, a table the project does not ship yet, and small stand-ins for
    the archives."""
    for name in ("pyproject.toml", "README.md", ".gitignore"):
        shutil.copy(ROOT / name, dest / name)
    junk = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "src", dest / "src", ignore=junk)
    shutil.copytree(ROOT / "scenarios", dest / "scenarios", ignore=junk)
    (dest / "calibration").mkdir()
    for path in CALIBRATION.iterdir():
        if path.suffix == ".json":
            shutil.copy(path, dest / "calibration" / path.name)
        elif path.suffix == ".sqlite":
            (dest / "calibration" / path.name).write_bytes(b"stands in for an archive")
        else:
            shutil.copy(path, dest / "calibration" / path.name)
    shutil.copy(CALIBRATION / "urban.json", dest / "calibration" / NEW_TABLE)
    (dest / "calibration" / "a_new_world.sqlite").write_bytes(b"stands in for an archive")


def test_the_wheel_ships_every_table_in_calibration_and_no_archive(tmp_path):
    project, out = tmp_path / "project", tmp_path / "wheel"
    project.mkdir()
    _copy_of_the_project(project)
    tables = sorted(p.name for p in (project / "calibration").glob("*.json"))
    assert NEW_TABLE in tables and {"urban.json", "highway.json", "parking.json"} <= set(tables)

    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", str(project),
                            "-w", str(out)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = out.glob("adaptive_mpc-*.whl")
    names = zipfile.ZipFile(wheel).namelist()

    shipped = sorted(n.removeprefix("adaptive_mpc/calibration/") for n in names
                     if n.startswith("adaptive_mpc/calibration/"))
    assert shipped == tables  # every table, the new one included, and nothing else of calibration/
    assert not [n for n in names if n.endswith(".sqlite")]
    assert "adaptive_mpc/schedule/table.py" in names and "adaptive_mpc/__init__.py" in names
    assert not [n for n in names if n.startswith(("src/", "calibration/", "tests/"))]
    scenarios = sorted(p.relative_to(ROOT / "scenarios").as_posix() for p in (ROOT / "scenarios").rglob("*.toml"))
    assert scenarios and all(f"adaptive_mpc/scenarios/{s}" in names for s in scenarios)
