"""The code's shape: the floors of DESIGN.md (nothing imports upward) and one registry of worlds
(no module outside it, the worlds and their scenario models names a scenario kind)."""

import ast
from pathlib import Path

import pytest

from adaptive_mpc.sim.registry import KINDS

PACKAGE = Path(__file__).parents[1] / "src" / "adaptive_mpc"
#: each floor may import the ones below it, never those above or beside it (but for ``may_import``)
FLOORS = {
    "ground": ["errors", "inputs", "codegen", "reference", "output_files", "vehicle"],
    "control": ["control", "scenario"],
    "sim": ["sim"],
    "schedule": ["schedule"],
    "tuning": ["tuning"],
    "pipeline": ["pipeline"],  # what chains tuning and schedule (a calibration's refinement)
    "viz": ["viz"],
    "cli": ["cli", "__init__", "__main__"],
}
ORDER = list(FLOORS)
#: tuning may read schedule's table schema (DESIGN.md, Floors)
MAY_IMPORT = {("tuning", "schedule")}
#: where a kind may be named: the registry, the worlds and the scenario models
KIND_HOMES = ("sim/registry.py", "sim/worlds/", "sim/synthetic.py", "scenario.py")


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path, path.relative_to(PACKAGE).as_posix(), ast.parse(path.read_text(), str(path))


def _floor(rel: str) -> str:
    top = rel.split("/")[0].removesuffix(".py")
    return next(floor for floor, tops in FLOORS.items() if top in tops)


def _imports(tree) -> list[str]:
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("adaptive_mpc"):
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names += [a.name for a in node.names if a.name.startswith("adaptive_mpc")]
    return names


def _floor_of_module(module: str) -> str | None:
    parts = module.split(".")
    return _floor(parts[1] + ".py") if len(parts) > 1 else None


def test_floors_are_known():
    assert {_floor(rel) for _, rel, _ in _modules()} <= set(FLOORS)


@pytest.mark.parametrize("path, rel, tree", list(_modules()), ids=lambda v: v if isinstance(v, str) else "")
def test_nothing_imports_upward_or_sideways(path, rel, tree):
    mine = _floor(rel)
    for module in _imports(tree):
        theirs = _floor_of_module(module)
        if theirs is None or theirs == mine or (mine, theirs) in MAY_IMPORT:
            continue
        assert ORDER.index(theirs) < ORDER.index(mine) and {mine, theirs} != {"schedule", "tuning"}, \
            f"{rel} ({mine}) imports {module} ({theirs})"


def _kind_strings(node) -> list[str]:
    values = node.elts if isinstance(node, ast.Tuple | ast.List | ast.Set) else [node]
    return [v.value for v in values if isinstance(v, ast.Constant) and v.value in KINDS]


def kind_names(tree) -> list[str]:
    """Where a module names a scenario kind: a comparison with a kind's name, an isinstance test on
    a kind's scenario model, an import of a world module or a kind's scenario model."""
    models = {entry.scenario.__name__ for entry in KINDS.values()}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            for operand in [node.left, *node.comparators]:
                found += [f"line {node.lineno}: compares with {k!r}" for k in _kind_strings(operand)]
        elif isinstance(node, ast.Name) and node.id in models:
            found.append(f"line {node.lineno}: uses {node.id}")
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module.startswith("adaptive_mpc.sim.worlds"):
                found.append(f"line {node.lineno}: imports {node.module}")
            found += [f"line {node.lineno}: imports {a.name}" for a in node.names if a.name in models]
    return found


def test_the_kind_scan_finds_what_it_looks_for():
    tree = ast.parse("from adaptive_mpc.scenario import UrbanScenario\n"
                     "from adaptive_mpc.sim.worlds.highway import HighwayWorld\n"
                     "if scenario.kind in ('urban', 'parking') or kind != 'highway': pass\n"
                     "isinstance(s, UrbanScenario)\n"
                     "default = 'urban'  # a scenario's name, not a comparison\n")
    assert len(kind_names(tree)) == 6


@pytest.mark.parametrize("path, rel, tree", [m for m in _modules() if not m[1].startswith(KIND_HOMES)],
                         ids=lambda v: v if isinstance(v, str) else "")
def test_no_module_outside_the_registry_names_a_kind(path, rel, tree):
    assert kind_names(tree) == []
