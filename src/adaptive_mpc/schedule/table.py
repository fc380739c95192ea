"""Pareto lookup tables: the product of a calibration and the input of the runtime scheduler."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from adaptive_mpc.scenario import describe_validation_error
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES, OBJECTIVE_UNITS

SCHEMA_VERSION = 1


class TableError(ValueError):
    """A Pareto table file that cannot be read; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ParetoRow(_Strict):
    theta: list[float] = Field(min_length=5, max_length=5)
    weights: dict[str, float]
    objectives: dict[str, float]


class Budget(_Strict):
    steps: int | None = None
    evals: int | None = None


class ParetoTable(_Strict):
    """Every Pareto-optimal evaluation of one calibration run, with its theta, weights and objectives."""

    schema_version: Literal[1] = SCHEMA_VERSION
    scenario_id: str
    scenario_hash: str
    optimizer: str
    seed: int
    budget: Budget
    objective_names: list[str] = list(OBJECTIVE_NAMES)
    objective_units: list[str] = list(OBJECTIVE_UNITS)
    ideal: list[float]
    reference: list[float]
    evaluations: int
    crashes: int
    hypervolume: float
    archive: str
    package_version: str
    rows: list[ParetoRow]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2) + "\n")
        tmp.replace(path)  # never a half-written table
        return path


def load_table(path: str | Path) -> ParetoTable:
    path = Path(path)
    try:
        return ParetoTable.model_validate_json(path.read_text())
    except FileNotFoundError:
        raise TableError(f"{path}: no such table") from None
    except ValidationError as exc:
        raise TableError(describe_validation_error(path, exc, "not a valid Pareto table")) from None
