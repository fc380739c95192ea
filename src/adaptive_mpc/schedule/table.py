"""Pareto lookup tables: the product of a calibration and the input of the runtime scheduler.

The scheduler trusts what it loads, so loading validates everything: theta inside the box, the
weights equal to theta's mapping, finite objectives under the declared names, names and units and
normalization of one length, counts that add up. Every refusal names the file and the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.errors import InputError
from adaptive_mpc.scenario import ScenarioId, describe_validation_error
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES, OBJECTIVE_UNITS

SCHEMA_VERSION = 1
WEIGHT_RTOL = 1e-9


class TableError(InputError):
    """A Pareto table file that cannot be read; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


Count = Annotated[int, Field(ge=0)]


class ParetoRow(_Strict):
    theta: list[float] = Field(min_length=5, max_length=5)
    weights: dict[str, float]
    objectives: dict[str, Annotated[float, Field(ge=0)]]

    @model_validator(mode="after")
    def _weights_follow_theta(self):
        expected = theta_to_weights(self.theta).as_dict()  # ThetaError (a ValueError) names the entry
        if set(self.weights) != set(expected):
            raise ValueError(f"weights must have the entries {', '.join(expected)}")
        for key, want in expected.items():
            if not math.isclose(self.weights[key], want, rel_tol=WEIGHT_RTOL):
                raise ValueError(f"weights.{key} = {self.weights[key]:g} is not the mapping of theta ({want:g})")
        return self


class Budget(_Strict):
    steps: Annotated[int, Field(ge=1)] | None = None
    evals: Annotated[int, Field(ge=1)] | None = None


class ParetoTable(_Strict):
    """Every Pareto-optimal evaluation of one calibration run, with its theta, weights and objectives."""

    schema_version: Literal[1] = SCHEMA_VERSION
    scenario_id: ScenarioId
    scenario_hash: str = Field(pattern=r"^[0-9a-f]{64}$")
    optimizer: str = Field(min_length=1, max_length=100)
    seed: Count
    budget: Budget
    objective_names: list[str] = Field(list(OBJECTIVE_NAMES), min_length=1, max_length=10)
    objective_units: list[str] = Field(list(OBJECTIVE_UNITS), min_length=1, max_length=10)
    ideal: list[float]
    reference: list[float]
    evaluations: Count
    crashes: Count
    hypervolume: float = Field(ge=0)
    archive: str
    package_version: str
    rows: list[ParetoRow]

    @model_validator(mode="after")
    def _consistent(self):
        m = len(self.objective_names)
        if len(set(self.objective_names)) != m:
            raise ValueError("objective_names must be distinct")
        for name in ("objective_units", "ideal", "reference"):
            if len(getattr(self, name)) != m:
                raise ValueError(f"{name} must have one entry per objective ({m}), got {len(getattr(self, name))}")
        if any(r <= i for i, r in zip(self.ideal, self.reference, strict=True)):
            raise ValueError("reference must exceed ideal in every objective")
        if self.crashes > self.evaluations:
            raise ValueError(f"crashes ({self.crashes}) exceed evaluations ({self.evaluations})")
        if len(self.rows) > self.evaluations - self.crashes:
            raise ValueError(f"{len(self.rows)} rows, but only {self.evaluations - self.crashes} evaluations "
                             "did not crash")
        for i, row in enumerate(self.rows):
            if set(row.objectives) != set(self.objective_names):
                raise ValueError(f"rows.{i}.objectives must have the entries {', '.join(self.objective_names)}")
        return self

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2) + "\n")
        tmp.replace(path)  # never a half-written table
        return path


def load_table(path: str | Path) -> ParetoTable:
    path = Path(path)
    if path.is_dir():
        raise TableError(f"{path} is a directory, not a Pareto table")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise TableError(f"{path}: no such table") from None
    except OSError as exc:
        raise TableError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if raw.startswith(b"SQLite format 3\x00"):
        raise TableError(f"{path} is a calibration archive (SQLite), not a Pareto table: tables are the .json files "
                         "that calibrate writes beside it")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TableError(f"{path}: not UTF-8 text (byte {exc.start}), so not a Pareto table") from None
    try:
        return ParetoTable.model_validate_json(text)
    except ValidationError as exc:
        raise TableError(describe_validation_error(path, exc, "not a valid Pareto table")) from None
