"""A mission's file: legs of different scenarios run back to back by one scheduler on one time line.

A mission file (``scenarios/missions/<name>.toml``)::

    name = "tour"
    [[legs]]
    scenario = "urban"        # a scenario name, or a .toml path relative to the mission file
    [[legs]]
    scenario = "highway"
    seed = 3                  # highway-env legs: the episode (default: the scenario's seed)

Here the file's schema (``MissionSpec``), the loaded mission (``Mission`` of ``Leg``), the lookup of
missions by name, and the legs held fixed on a command line (``parse_fixed``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

from pydantic import Field

from adaptive_mpc.control.weights import parse_theta
from adaptive_mpc.errors import ConfigError, InputError
from adaptive_mpc.inputs import StrictModel, load_toml
from adaptive_mpc.scenario import MAX_SEED, ScenarioError, find_toml, load_scenario, scenario_dirs
from adaptive_mpc.sim.registry import has_world, scenario_seed

MISSION_DIR = "missions"
DEFAULT_MISSION = "tour"
LegName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")]


class MissionError(InputError):
    """A mission file, or a request on a mission, that cannot be used; the message names the field."""


class LegSpec(StrictModel):
    scenario: str = Field(min_length=1, max_length=300)
    #: how the leg is called in reports and on the command line (default: the scenario's id)
    name: LegName | None = None
    #: highway-env legs: the episode seed (default: the scenario's own)
    seed: Annotated[int, Field(ge=0, le=MAX_SEED)] | None = None
    #: schedule this leg from the table of its kind although the table was made for another scenario
    #: (another track of the same kind) or another version of its file
    allow_stale: bool = False


class MissionSpec(StrictModel):
    name: LegName
    description: str = Field("", max_length=500)
    legs: list[LegSpec] = Field(min_length=1, max_length=20)


@dataclass(frozen=True)
class Leg:
    """A leg with its scenario loaded."""

    name: str
    scenario: object  # UrbanScenario | HighwayScenario | ParkingScenario
    scenario_hash: str
    seed: int | None  # None for the urban loop, which has no randomness
    allow_stale: bool
    path: str | None = None  # the scenario file (for messages)

    @property
    def kind(self) -> str:
        return self.scenario.kind


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    legs: tuple[Leg, ...]
    path: Path | None = None

    def leg(self, name: str) -> Leg:
        for leg in self.legs:
            if leg.name == name:
                return leg
        raise MissionError(f"mission {self.name!r} has no leg {name!r}; its legs: "
                           f"{', '.join(leg.name for leg in self.legs)}")

    def with_seed(self, seed: int) -> Mission:
        """The same mission with every highway-env leg on episode ``seed``."""
        legs = tuple(replace(g, seed=None if g.seed is None else seed) for g in self.legs)
        return Mission(self.name, self.description, legs, self.path)


def mission_names() -> list[str]:
    """The missions known by name (``missions/`` of the scenario directories)."""
    dirs = [d / MISSION_DIR for d in scenario_dirs() if (d / MISSION_DIR).is_dir()]
    return sorted({f.stem for d in dirs for f in d.glob("*.toml")})


def mission_path(name_or_path: str | Path) -> Path:
    """A mission file: a path to a .toml file, or a name looked up in ``missions/`` of the scenario
    directories."""
    path, known, as_path = find_toml(name_or_path, MISSION_DIR)
    if path is not None:
        return path
    if as_path:
        raise MissionError(f"{Path(name_or_path)}: no such mission file")
    raise MissionError(f"no mission {str(name_or_path)!r}; known missions: {', '.join(known) or '(none)'}")


def load_mission(name_or_path: str | Path = DEFAULT_MISSION) -> Mission:
    """The validated mission with every leg's scenario loaded; refusals name the file and the field."""
    path = mission_path(name_or_path)
    spec, _ = load_toml(path, MissionSpec, "mission", MissionError)
    legs, names = [], set()
    for i, ls in enumerate(spec.legs):
        target = ls.scenario
        if target.endswith(".toml") and not Path(target).is_absolute():
            target = str(path.parent / target)
        try:
            scenario, digest = load_scenario(target)
        except ScenarioError as exc:
            raise MissionError(f"{path}: legs.{i}.scenario: {exc}") from None
        if not has_world(scenario):
            raise MissionError(f"{path}: legs.{i}.scenario: {scenario.id!r} is a {scenario.kind} test problem, "
                               "not a driving scenario")
        own_seed = scenario_seed(scenario)
        if ls.seed is not None and own_seed is None:
            raise MissionError(f"{path}: legs.{i}.seed: the {scenario.kind} loop has no randomness (seeds are for "
                               "the legs whose world has episodes)")
        name = ls.name or scenario.id
        if name in names:
            raise MissionError(f"{path}: legs.{i}.name: {name!r} names two legs; give each leg its own name")
        names.add(name)
        seed = None if own_seed is None else (ls.seed if ls.seed is not None else own_seed)
        legs.append(Leg(name, scenario, digest, seed, ls.allow_stale, _scenario_file(target)))
    return Mission(spec.name, spec.description, tuple(legs), path)


def _scenario_file(name_or_path: str) -> str:
    """How to name a leg's scenario on a command line: its name, or its file's path."""
    return name_or_path if not name_or_path.endswith(".toml") else str(Path(name_or_path))


def scenario_mission(name_or_path: str, seed: int | None = None) -> Mission:
    """A mission of one leg: the scenario ``name_or_path`` (``adaptive-mpc run --scenario``)."""
    try:
        scenario, digest = load_scenario(name_or_path)
    except ScenarioError as exc:
        raise MissionError(f"--scenario: {exc}") from None
    if not has_world(scenario):
        raise MissionError(f"--scenario: {scenario.id!r} is a {scenario.kind} test problem, not a driving scenario")
    own_seed = scenario_seed(scenario)
    leg_seed = None if own_seed is None else (seed if seed is not None else own_seed)
    leg = Leg(scenario.id, scenario, digest, leg_seed, False, _scenario_file(str(name_or_path)))
    return Mission(scenario.id, scenario.description, (leg,), None)



def parse_fixed(rows: Sequence[str], thetas: Sequence[str], leg_names: Sequence[str]) -> dict:
    """'LEG=ROW' and '[LEG=]t1,...,t5' (``--fixed-row``, ``--fixed-theta``) -> {leg: row index or
    theta}; a theta without a leg holds for every leg."""
    fixed: dict = {}
    for text in rows:
        leg, sep, row = text.partition("=")
        if not sep or not row.strip().lstrip("-").isdigit():
            raise ConfigError(f"--fixed-row must be LEG=ROW (a leg of the mission and a row index), got {text!r}")
        fixed[leg.strip()] = int(row)
    for text in thetas:
        leg, sep, values = text.rpartition("=")
        for name in [leg.strip()] if sep else leg_names:
            if name in fixed:
                raise ConfigError(f"leg {name!r} is given both a fixed row and a fixed theta")
            fixed[name] = parse_theta(values, "--fixed-theta")
    for name in fixed:
        if name not in leg_names:
            raise ConfigError(f"--fixed-row/--fixed-theta: the mission has no leg {name!r}; its legs: "
                              f"{', '.join(leg_names)}")
    return fixed

