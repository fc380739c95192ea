"""Situations: named, detectable parts of driving, and the classifier that labels each MPC step.

The policy file (``scenarios/situations.toml``) gives each world an ordered list of rules and a
default; a rule watches one step-context signal with a hysteresis band. The same classifier labels
a live run (the runtime scheduler's view) and every evaluation of a calibration (the labels behind
the situation-resolved objectives), so both see the same situations. Detection is the simulation's;
what matters in each situation (the file's ``preferences``) is the scheduler's (``schedule.policy``).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter, ValidationError, model_validator

from adaptive_mpc.errors import InputError
from adaptive_mpc.inputs import StrictModel, describe_validation_error, field_name, read_toml
from adaptive_mpc.scenario import scenario_dirs
from adaptive_mpc.sim.registry import closed_loop_kinds, world_kind
from adaptive_mpc.sim.world import StepContext

#: what every world's step context carries
COMMON_SIGNALS = ("curvature_preview_max_per_m", "v_mps", "v_des_mps", "gear")
SituationName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")]
POLICY_FILE = "situations.toml"


class PolicyError(InputError):
    """A situation policy file that cannot be used; the message names the file and the field."""


def _status(name: str, scale: float = 1.0):
    return lambda ctx: float(ctx.status[name]) * scale if name in ctx.status else math.nan


def _gear(ctx: StepContext) -> float:
    if "gear" in ctx.status:
        return float(ctx.status["gear"])
    return float(ctx.mpfc.gear) if ctx.mpfc is not None else math.nan


#: how each signal is derived in the project's own loop (a step context's ``signals`` come first)
_DERIVED = {
    "curvature_preview_max_per_m": StepContext.max_curvature_ahead,
    "speed_limit_kmh": _status("speed_limit_mps", 3.6),
    "v_mps": lambda ctx: ctx.v_mps,
    "v_des_mps": lambda ctx: ctx.v_des_mps,
    "time_gap_s": _status("time_gap_s"),
    "lane_change": _status("lane_change"),
    "gear": _gear,
    "goal_distance_m": _status("goal_distance_m"),
}
SIGNALS = tuple(_DERIVED)
#: where the project's own loop finds a signal, for messages about a missing one
DERIVED_FROM = {"curvature_preview_max_per_m": "the controller's path (StepContext.mpfc)",
                "speed_limit_kmh": "status['speed_limit_mps']", "time_gap_s": "status['time_gap_s']",
                "lane_change": "status['lane_change']", "gear": "status['gear'] or the controller's gear",
                "goal_distance_m": "status['goal_distance_m']", "v_mps": "v_mps", "v_des_mps": "v_des_mps"}


def _signal(ctx: StepContext, name: str) -> float:
    given = ctx.signals.get(name) if ctx.signals else None
    if given is not None:
        try:
            return float(given)
        except (TypeError, ValueError):
            return math.nan
    return _DERIVED[name](ctx)


class Rule(StrictModel):
    """Active while ``signal`` is beyond a hysteresis band: ``above`` enters over ``on`` and leaves
    under ``off``; ``below`` enters under ``on`` and leaves over ``off``."""

    name: SituationName
    signal: Literal[SIGNALS]  # type: ignore[valid-type]
    when: Literal["above", "below"]
    on: float = Field(ge=-1e6, le=1e6)
    off: float = Field(ge=-1e6, le=1e6)

    @model_validator(mode="after")
    def _band(self):
        if self.when == "above" and self.off > self.on:
            raise ValueError(f"rule {self.name!r}: with when = 'above', off ({self.off:g}) must not exceed on "
                             f"({self.on:g})")
        if self.when == "below" and self.off < self.on:
            raise ValueError(f"rule {self.name!r}: with when = 'below', off ({self.off:g}) must not be under on "
                             f"({self.on:g})")
        return self


class WorldSituations(StrictModel):
    """One world's situations: its rules in priority order and the default when none is active."""

    default: SituationName
    rules: list[Rule] = Field(default_factory=list, max_length=16)

    @model_validator(mode="after")
    def _distinct(self):
        names = [r.name for r in self.rules] + [self.default]
        if len(set(names)) != len(names):
            raise ValueError(f"situation names must be distinct, got {', '.join(names)}")
        return self

    @property
    def names(self) -> tuple[str, ...]:
        """Every situation of the world, the rules' in priority order, then the default."""
        return (*(r.name for r in self.rules), self.default)

    def detection_digest(self) -> str:
        """SHA-256 of what labels the steps (the default and the rules, canonical JSON): what this
        world's situation-resolved objectives and table depend on; comments, layout, preferences and
        the other worlds' rules do not."""
        rules = self.model_dump(include={"default", "rules"})
        return hashlib.sha256(json.dumps(rules, sort_keys=True).encode()).hexdigest()


def policy_path() -> Path:
    for d in scenario_dirs():
        if (d / POLICY_FILE).is_file():
            return d / POLICY_FILE
    raise PolicyError(f"no {POLICY_FILE} in {', '.join(map(str, scenario_dirs())) or 'any scenario directory'}")


def validate_policy(path: Path, data: dict[str, Any], model: type[WorldSituations]) -> dict[str, Any]:
    """Each world's section of a policy file validated by ``model`` (its detection, or its detection and
    preferences); every world with a closed loop needs one, and a rule may watch only the signals its
    world's step contexts carry."""
    problems = [f"  {kind}: Field required" for kind in closed_loop_kinds() if kind not in data]
    problems += [f"  {field_name(key)}: not a world ({', '.join(closed_loop_kinds())})" for key in data
                 if key not in closed_loop_kinds()]
    if problems:
        raise PolicyError("\n".join([f"{path}: invalid situation policy", *problems]))
    try:
        worlds = TypeAdapter(dict[str, model]).validate_python(data)
    except ValidationError as exc:
        raise PolicyError(describe_validation_error(path, exc, "invalid situation policy")) from None
    for kind, situations in worlds.items():
        known = (*COMMON_SIGNALS, *world_kind(kind).signals)
        for i, rule in enumerate(situations.rules):
            if rule.signal not in known:
                raise PolicyError(f"{path}: invalid situation policy\n  {kind}.rules.{i}.signal: {rule.signal!r} is "
                                  f"not a signal of the {kind} world ({', '.join(known)})")
    return worlds


def load_situations(path: str | Path | None = None) -> dict[str, WorldSituations]:
    """Each world's situations from the policy file at ``path`` (default: ``situations.toml`` beside
    the scenarios); the preferences in it are the scheduler's to read."""
    path = Path(path) if path is not None else policy_path()
    data, _ = read_toml(path, "policy", PolicyError)
    detection = {kind: {k: v for k, v in section.items() if k != "preferences"} if isinstance(section, dict)
                 else section for kind, section in data.items()}
    return validate_policy(path, detection, WorldSituations)


class ContextSignals(Mapping):
    """The classifier's signals of a step context, each computed when a rule first reads it
    (NaN where the world has no such signal)."""

    def __init__(self, ctx: StepContext):
        self._ctx = ctx
        self._cache: dict[str, float] = {}

    def __getitem__(self, name: str) -> float:
        if name not in self._cache:
            self._cache[name] = _signal(self._ctx, name)
        return self._cache[name]

    def __iter__(self):
        return iter(SIGNALS)

    def __len__(self) -> int:
        return len(SIGNALS)


class SituationClassifier:
    """Labels successive steps by the world's rules, each with its own hysteresis state.

    A signal that is NaN (the world has no such signal, a failed measurement) holds the rule's state,
    so the label never flips on missing data; an infinite one compares as such (no leader: an
    infinite time gap).
    """

    def __init__(self, situations: WorldSituations):
        self.situations = situations
        self._active = [False] * len(situations.rules)

    def reset(self) -> None:
        self._active = [False] * len(self.situations.rules)

    def update(self, signals: Mapping[str, float]) -> str:
        for i, rule in enumerate(self.situations.rules):
            value = signals[rule.signal]
            if math.isnan(value):
                continue
            if rule.when == "above":
                self._active[i] = value > rule.off if self._active[i] else value > rule.on
            else:
                self._active[i] = value < rule.off if self._active[i] else value < rule.on
        for rule, active in zip(self.situations.rules, self._active, strict=True):
            if active:
                return rule.name
        return self.situations.default


class SituationLabeller:
    """A hook that labels every MPC step of a run (``labels[k]``), resetting at step 0."""

    def __init__(self, situations: WorldSituations):
        self.classifier = SituationClassifier(situations)
        self.names = situations.names
        self.labels: list[str] = []

    def __call__(self, ctx: StepContext) -> None:
        if ctx.k == 0:
            self.classifier.reset()
            self.labels = []
        self.labels.append(self.classifier.update(ContextSignals(ctx)))
