"""Situations: named, detectable parts of driving, and the classifier that labels each MPC step.

The policy file (``scenarios/situations.toml``) gives each world an ordered list of rules and a
default; a rule watches one step-context signal with a hysteresis band. The same classifier labels
a live run (a hook: the runtime scheduler's view) and every evaluation of a calibration (the labels
behind the situation-resolved objectives), so both see the same situations.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from adaptive_mpc.errors import InputError
from adaptive_mpc.scenario import describe_validation_error, scenario_dirs
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES
from adaptive_mpc.sim.world import StepContext

SIGNALS = ("curvature_preview_max_per_m", "speed_limit_kmh", "v_mps", "v_des_mps", "time_gap_s", "lane_change",
           "gear", "goal_distance_m")
WORLDS = ("urban", "highway", "parking")
SituationName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")]
POLICY_FILE = "situations.toml"


class PolicyError(InputError):
    """A situation policy file that cannot be used; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class Rule(_Strict):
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


class Preference(_Strict):
    """What matters in a situation: importance weights on the normalized objectives (J1 speed error,
    J2 lateral error, J3 acceleration; larger = matters more), optionally an aspiration point in
    the front's normalized objectives (0 = the front's best, 1 = its worst), and optionally
    reservation levels: the worst acceptable value of an objective in its own unit (e.g.
    ``{ J1 = 1.0 }``: at most 1 m/s RMS speed error); rows beyond them are not chosen while any
    row of the front meets them all, and the front is normalized over the rows that do."""

    importance: list[Annotated[float, Field(ge=0, le=1e6)]] = Field(min_length=3, max_length=3)
    aspiration: list[Annotated[float, Field(ge=-10, le=10)]] | None = Field(None, min_length=3, max_length=3)
    reservation: dict[str, Annotated[float, Field(gt=0, le=1e6)]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _some_weight(self):
        if sum(self.importance) <= 0:
            raise ValueError("importance must not be all 0")
        unknown = sorted(set(self.reservation) - set(OBJECTIVE_NAMES))
        if unknown:
            raise ValueError(f"reservation names {', '.join(map(repr, unknown))}: not an objective "
                             f"({', '.join(OBJECTIVE_NAMES)})")
        return self

    def reservation_vector(self, names) -> np.ndarray:
        """The reservation levels in the order of ``names`` (inf where none is set)."""
        return np.array([self.reservation.get(n, np.inf) for n in names], dtype=float)


class WorldSituations(_Strict):
    default: SituationName
    rules: list[Rule] = Field(default_factory=list, max_length=16)
    #: the scheduler's preference per situation (every situation needs one to be scheduled)
    preferences: dict[str, Preference] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _distinct(self):
        names = [r.name for r in self.rules] + [self.default]
        if len(set(names)) != len(names):
            raise ValueError(f"situation names must be distinct, got {', '.join(names)}")
        unknown = sorted(set(self.preferences) - set(names))
        if unknown:
            raise ValueError(f"preferences for {', '.join(unknown)}: not a situation of this world "
                             f"({', '.join(names)})")
        return self

    @property
    def names(self) -> tuple[str, ...]:
        """Every situation of the world, the rules' in priority order, then the default."""
        return (*(r.name for r in self.rules), self.default)


class SituationPolicy(_Strict):
    urban: WorldSituations
    highway: WorldSituations
    parking: WorldSituations

    def for_world(self, kind: str) -> WorldSituations:
        return getattr(self, kind)

    def detection_digest(self) -> str:
        """SHA-256 of what labels the steps (each world's default and rules, canonical JSON): what
        situation-resolved objectives and tables depend on; comments and layout of the file do not."""
        rules = {w: self.for_world(w).model_dump(include={"default", "rules"}) for w in WORLDS}
        return hashlib.sha256(json.dumps(rules, sort_keys=True).encode()).hexdigest()


def policy_path() -> Path:
    for d in scenario_dirs():
        if (d / POLICY_FILE).is_file():
            return d / POLICY_FILE
    raise PolicyError(f"no {POLICY_FILE} in {', '.join(map(str, scenario_dirs())) or 'any scenario directory'}")


def load_policy(path: str | Path | None = None) -> tuple[SituationPolicy, str]:
    """The situation policy at ``path`` (default: ``situations.toml`` beside the scenarios) and its
    ``detection_digest``."""
    path = Path(path) if path is not None else policy_path()
    try:
        raw = path.read_bytes()
        data = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise PolicyError(f"{path}: no such policy file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, IsADirectoryError) as exc:
        raise PolicyError(f"{path}: not a valid TOML file: {exc}") from None
    try:
        policy = SituationPolicy.model_validate(data)
    except ValidationError as exc:
        raise PolicyError(describe_validation_error(path, exc, "invalid situation policy")) from None
    return policy, policy.detection_digest()


def _status(name: str, scale: float = 1.0):
    return lambda ctx: float(ctx.status[name]) * scale if name in ctx.status else math.nan


_GETTERS = {
    "curvature_preview_max_per_m": StepContext.max_curvature_ahead,
    "speed_limit_kmh": _status("speed_limit_mps", 3.6),
    "v_mps": lambda ctx: ctx.v_mps,
    "v_des_mps": lambda ctx: ctx.v_des_mps,
    "time_gap_s": _status("time_gap_s"),
    "lane_change": _status("lane_change"),
    "gear": lambda ctx: float(ctx.status.get("gear", ctx.mpfc.gear)),
    "goal_distance_m": _status("goal_distance_m"),
}


class ContextSignals(Mapping):
    """The classifier's signals of a step context, each computed when a rule first reads it
    (NaN where the world has no such signal)."""

    def __init__(self, ctx: StepContext):
        self._ctx = ctx
        self._cache: dict[str, float] = {}

    def __getitem__(self, name: str) -> float:
        if name not in self._cache:
            self._cache[name] = _GETTERS[name](self._ctx)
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
