"""The scenarios and missions a user can name, and a copy of one to make one's own
(``adaptive-mpc scenario list``, ``adaptive-mpc scenario copy``)."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from adaptive_mpc.errors import ConfigError, InputError
from adaptive_mpc.output_files import check_output_file
from adaptive_mpc.scenario import NOT_SCENARIOS, ScenarioError, load_scenario, resolve_scenario_path, scenario_dirs
from adaptive_mpc.sim.registry import has_world

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
ID_LINE = re.compile(r'^id\s*=\s*"[^"]*"\s*$', re.MULTILINE)

#: what to edit, by kind, in the note a copy starts with
EDIT = {
    "urban": "the track: `start`, `[[segments]]` (straights and arcs; they must close the loop) and "
             "`[[speed_limits]]`; the lane, `[crash]` limits and `[controller]` as needed",
    "highway": "`[highway]`: lanes, traffic density and speeds, the episode length and seed",
    "parking": "`[parking]`: parked cars, the plan's turning radii and runways, the goal tolerances",
    "synthetic": "the test problem's parameters",
}


def catalogue(tables_dir: str | None = None) -> dict:
    """Every scenario known by name (id, kind, description, file) with the table of its kind in
    ``tables_dir`` (default: the shipped tables) and whether that table was made from the file as
    it is now; every mission known by name with its legs."""
    from adaptive_mpc.schedule.mission import MISSION_DIR, load_mission
    from adaptive_mpc.schedule.table import TableError, load_table, shipped_tables_dir

    tdir = Path(tables_dir) if tables_dir is not None else shipped_tables_dir()
    if not tdir.is_dir():
        raise ConfigError(f"--tables {tdir}: no such directory of Pareto tables")
    scenarios, missions, seen = [], [], set()
    for d in scenario_dirs():
        for f in sorted(d.glob("*.toml")):
            if f.stem in NOT_SCENARIOS or f.stem in seen:
                continue
            seen.add(f.stem)
            try:
                sc, digest = load_scenario(f)
            except ScenarioError as exc:
                scenarios.append({"name": f.stem, "file": str(f), "error": str(exc)})
                continue
            entry = {"name": f.stem, "id": sc.id, "kind": sc.kind, "description": sc.description, "file": str(f),
                     "driving": has_world(sc), "table": None, "table_fresh": None}
            table_path = tdir / f"{sc.kind}.json"
            if table_path.is_file():
                try:
                    t = load_table(table_path)
                    entry["table"] = str(table_path)
                    entry["table_fresh"] = t.scenario_id == sc.id and t.scenario_hash == digest
                    entry["table_scenario"] = t.scenario_id
                except TableError:
                    entry["table"] = f"{table_path} (unreadable)"
            scenarios.append(entry)
    seen_m = set()
    for d in scenario_dirs():
        for f in sorted((d / MISSION_DIR).glob("*.toml")) if (d / MISSION_DIR).is_dir() else []:
            if f.stem in seen_m:
                continue
            seen_m.add(f.stem)
            try:
                m = load_mission(f)
                missions.append({"name": f.stem, "description": m.description, "file": str(f),
                                 "legs": [g.scenario.id for g in m.legs]})
            except InputError as exc:
                missions.append({"name": f.stem, "file": str(f), "error": str(exc)})
    return {"scenarios": scenarios, "missions": missions, "tables": str(tdir)}


def copy_scenario(source: str, dest: str, new_id: str | None = None, force: bool = False):
    """Write ``source`` (a name or a .toml file) to ``dest`` with ``id`` = ``new_id`` (default:
    ``dest``'s stem) and a note on what to edit; the copy is loaded back before this returns.
    Refuses an existing ``dest`` (unless ``force``), an id that is not one, and the source's own
    id (a table of the source would then seem to fit the copy)."""
    src = resolve_scenario_path(source)
    scenario, _ = load_scenario(src)
    out = Path(dest)
    if out.suffix != ".toml":
        raise ConfigError(f"{out}: the copy must be a .toml file")
    if out.exists() and not force:
        raise ConfigError(f"{out} exists; give --force to overwrite it")
    check_output_file(out, "DEST", ".toml")  # a read-only or missing place is refused before anything is written
    if out.resolve() == src.resolve():
        raise ConfigError(f"{out} is the source file itself")
    ident = new_id if new_id is not None else out.stem
    if not ID_PATTERN.match(ident):
        raise ConfigError(f"--id {ident!r}: an id is a letter or digit, then up to 63 letters, digits, '_' or '-' "
                          "(give one with --id)")
    if ident == scenario.id:
        raise ConfigError(f"--id {ident!r} is the source's own id: give the copy its own")
    text = src.read_text(encoding="utf-8")
    if len(ID_LINE.findall(text)) != 1:
        raise ConfigError(f"{src}: expected one top-level `id = \"...\"` line to replace")
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:12]
    note = (f"# A copy of scenario {scenario.id!r} ({src.name}, sha256 {digest}...), made by `adaptive-mpc scenario "
            f"copy`.\n# Edit {EDIT.get(scenario.kind, 'its sections')}.\n"
            f"# Then: adaptive-mpc simulate --scenario {out.name}; adaptive-mpc calibrate --scenario {out.name} "
            f"--out my-tables/{scenario.kind}.json;\n# and schedule it: adaptive-mpc run --scenario {out.name} "
            "--tables my-tables.\n\n")
    body = ID_LINE.sub(f'id = "{ident}"', text, count=1)
    tmp = out.with_suffix(".toml.tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(note + body, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"DEST {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        copy, _ = load_scenario(tmp)
    except ScenarioError:
        tmp.unlink()
        raise
    tmp.replace(out)
    return out, copy
