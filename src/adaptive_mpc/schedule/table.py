"""Pareto lookup tables: the product of a calibration and the input of the runtime scheduler.

Schema v3: per row theta, its weights (the one mapping's, checked), the whole-run objectives, the
objectives and time share of each situation with their spread (the standard error over the
episodes the situation occurred in, and their number), and the fronts the row lies on ("run" and
situation names: a row dominated over the whole run can be the best in curves); per table the
controller and vehicle it was made with, the scenario and situation-policy hashes and the episode
seeds. A v2 table (no spreads) is upgraded on load: its spreads are unknown (null).

The scheduler trusts what it loads, so loading validates everything: theta inside the box, the
weights equal to theta's mapping, finite objectives under the declared names, names and units and
normalization of one length, counts that add up. Every refusal names the file and the field.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from adaptive_mpc.control.weights import theta_to_weights
from adaptive_mpc.errors import InputError
from adaptive_mpc.inputs import StrictModel, describe_validation_error
from adaptive_mpc.scenario import ScenarioId
from adaptive_mpc.sim.objectives import OBJECTIVE_NAMES, OBJECTIVE_UNITS

SCHEMA_VERSION = 3
UPGRADED_VERSIONS = (2,)  # read and upgraded on load
TABLES_DIR_ENV = "ADAPTIVE_MPC_TABLES"
WEIGHT_RTOL = 1e-9
RUN_FRONT = "run"  # the whole-run front's name in ``ParetoRow.fronts``


class TableError(InputError):
    """A Pareto table file that cannot be read; the message names the file and the field."""


Count = Annotated[int, Field(ge=0)]


Objectives = dict[str, Annotated[float, Field(ge=0)]]


class SituationObjectives(StrictModel):
    """A situation's share of the run's time and the objectives over its steps (None: it never
    occurred); their standard error over the episodes it occurred in (None: fewer than two, or
    unknown) and that number of episodes (None: unknown, a table before v3)."""

    time_share: float = Field(ge=0, le=1)
    objectives: Objectives | None
    se: Objectives | None = None
    episodes: Count | None = None


class RowRobustness(StrictModel):
    """A row held throughout on a perturbed car: how many of the ``episodes`` crashed, and the
    worst lateral margin (1 - max |e_lat| / the crash limit) of those that finished (None: none)."""

    episodes: Annotated[int, Field(ge=1)]
    crashed: Count
    margin: float | None = Field(None, ge=0, le=1)


def worst_margin(robustness: dict[str, RowRobustness] | None) -> float | None:
    """A row's worst lateral margin under the perturbations it was measured under: 0 where it
    crashed under one; None where it was not measured."""
    if not robustness:
        return None
    if any(v.crashed for v in robustness.values()):
        return 0.0
    return min(v.margin for v in robustness.values() if v.margin is not None)


class ParetoRow(StrictModel):
    theta: list[float] = Field(min_length=5, max_length=5)
    weights: dict[str, float]
    objectives: Objectives
    situations: dict[str, SituationObjectives] = Field(default_factory=dict)
    fronts: list[str] = Field(min_length=1)
    #: by perturbation name (``sim.perturbation.STANDARD``), the row under it; None: not measured
    robustness: dict[str, RowRobustness] | None = None

    @model_validator(mode="after")
    def _weights_follow_theta(self):
        expected = theta_to_weights(self.theta).as_dict()  # ThetaError (a ValueError) names the entry
        if set(self.weights) != set(expected):
            raise ValueError(f"weights must have the entries {', '.join(expected)}")
        for key, want in expected.items():
            if not math.isclose(self.weights[key], want, rel_tol=WEIGHT_RTOL):
                raise ValueError(f"weights.{key} = {self.weights[key]:g} is not the mapping of theta ({want:g})")
        return self


class Budget(StrictModel):
    steps: Annotated[int, Field(ge=1)] | None = None
    evals: Annotated[int, Field(ge=1)] | None = None


class ControllerInfo(StrictModel):
    """The MPFC a table's weights were tuned for."""

    sample_time_s: float = Field(gt=0)
    horizon_steps: int = Field(ge=1)
    solver: str


class Reevaluation(StrictModel):
    """The re-evaluation stage a table's rows rest on: every row of the optimizer's table driven
    again on ``episodes``; ``crashed`` of the ``candidates`` crashed there and were left out."""

    episodes: list[Annotated[int, Field(ge=0)]] = Field(min_length=1)
    candidates: Count
    crashed: Count


class RefinedSchedule(StrictModel):
    """Each situation's row as chosen in closed loop (``schedule.refine``): scheduled runs of the
    table's world on training ``episodes`` (none: a world without randomness, its one run), by
    coordinate descent over each situation's best candidates, starting from the better of the live
    selection (with the ``caution`` chosen on the same runs) and the best single row held
    throughout. Valid for the preferences whose digest it records
    (``WorldPolicy.preferences_digest``); other preferences select live."""

    preferences: str = Field(pattern=r"^[0-9a-f]{64}$")
    rows: dict[str, Count] = Field(min_length=1)
    caution: float = Field(ge=0, le=100)
    episodes: list[Annotated[int, Field(ge=0)]]
    #: the scheduler's settings the runs used
    tolerance: float = Field(ge=0, lt=1)
    dwell_s: float = Field(ge=0)
    ramp_s: float = Field(gt=0)
    #: mean leg score on the training episodes: of the live selection at each caution tried, of the
    #: refinement's start and of the refined rows (lower is better; None: a run crashed)
    caution_scores: dict[str, float | None]
    start_score: float | None = Field(ge=0)
    score: float = Field(ge=0)
    runs: Count
    #: the best single row held throughout among those tried on the same episodes, and its score
    #: (None: not tried, a table refined before the descent could start from one)
    fixed_row: Count | None = None
    fixed_score: float | None = Field(None, ge=0)


class ParetoTable(StrictModel):
    """Every Pareto-optimal evaluation of one calibration run, with its theta, weights and objectives.

    What ``calibrate`` writes and the ``Scheduler`` reads; build one with ``load_table`` or
    ``shipped_table`` (construction validates every field, ``pydantic.ValidationError`` naming it).
    ``rows`` are the Pareto rows (``ParetoRow``: ``theta`` (5,) in [-3, 4], ``weights`` by name,
    whole-run ``objectives`` by ``objective_names`` — J1 RMS speed error [m/s], J2 RMS lateral
    error [m], J3 RMS acceleration [m/s^2] — and per situation); ``situations`` the situations of
    the policy the rows were labelled with (``policy_hash``); ``scenario_hash`` the SHA-256 of the
    scenario file; ``controller`` the MPFC (sample time, horizon, solver) the weights were tuned
    for; ``ideal`` and ``reference`` the objective normalization of the hypervolume; ``schedule``
    each situation's row chosen in closed loop (``None``: selected live); ``safe_row`` the
    supervisor's fallback row.
    """

    schema_version: Literal[3] = SCHEMA_VERSION
    scenario_id: ScenarioId
    scenario_hash: str = Field(pattern=r"^[0-9a-f]{64}$")
    policy_hash: str | None = Field(pattern=r"^[0-9a-f]{64}$")
    controller: ControllerInfo | None  # None for a synthetic problem
    vehicle: dict[str, float] | None
    episodes: list[Annotated[int, Field(ge=0)]]
    situations: list[str] = Field(max_length=32)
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
    #: None: the rows rest on the optimizer's own evaluations (no re-evaluation stage)
    reevaluation: Reevaluation | None = None
    #: None: no closed-loop refinement; the scheduler selects live for every preference
    schedule: RefinedSchedule | None = None
    #: the perturbation (``sim.perturbation.Perturbation`` fields) of the car it was calibrated on;
    #: None: the nominal car
    perturbation: dict[str, float | int | str] | None = None
    #: the supervisor's fallback: the row with the best worst-case margin under the perturbations
    #: among those that never crashed under any (``schedule.robustness``); None: not measured
    safe_row: Count | None = None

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
        fronts = {RUN_FRONT, *self.situations}
        for i, row in enumerate(self.rows):
            if set(row.objectives) != set(self.objective_names):
                raise ValueError(f"rows.{i}.objectives must have the entries {', '.join(self.objective_names)}")
            if set(row.situations) != set(self.situations):
                raise ValueError(f"rows.{i}.situations must have the entries {', '.join(self.situations) or '(none)'}")
            for name, sit in row.situations.items():
                for field_name in ("objectives", "se"):
                    values = getattr(sit, field_name)
                    if values is not None and set(values) != set(self.objective_names):
                        raise ValueError(f"rows.{i}.situations.{name}.{field_name} must have the entries "
                                         f"{', '.join(self.objective_names)}")
            if not set(row.fronts) <= fronts:
                raise ValueError(f"rows.{i}.fronts: {', '.join(sorted(set(row.fronts) - fronts))} is neither "
                                 f"'{RUN_FRONT}' nor a situation of the table")
        if self.safe_row is not None and self.safe_row >= len(self.rows):
            raise ValueError(f"safe_row {self.safe_row} is not a row of the table (rows 0..{len(self.rows) - 1})")
        if self.schedule is not None:
            for name, r in self.schedule.rows.items():
                if name not in self.situations:
                    raise ValueError(f"schedule.rows.{name}: not a situation of the table")
                if r >= len(self.rows) or self.rows[r].situations[name].objectives is None:
                    raise ValueError(f"schedule.rows.{name}: row {r} is not a row of the table with objectives in "
                                     f"{name!r}")
        return self

    def situation_front(self, situation: str) -> tuple[list[int], np.ndarray]:
        """The rows whose evaluation saw ``situation``, and their objectives there.

        Args:
            situation: one of ``self.situations``.

        Returns:
            The n row indices and their objectives in that situation, an (n, m) array in
            ``objective_names`` order and units (none: an empty list and a (0, m) array).
        """
        rows = [i for i, r in enumerate(self.rows)
                if situation in r.situations and r.situations[situation].objectives is not None]
        y = np.array([[self.rows[i].situations[situation].objectives[n] for n in self.objective_names]
                      for i in rows], dtype=float).reshape(len(rows), len(self.objective_names))
        return rows, y

    def situation_se(self, situation: str, rows: list[int]) -> np.ndarray:
        """The standard errors of some rows' objectives in a situation, over the calibration episodes.

        Args:
            situation: one of ``self.situations``.
            rows: n row indices whose objectives in ``situation`` are known (``situation_front``'s).

        Returns:
            (n, m) standard errors in the objectives' units, ``objective_names`` order; 0 where
            unknown (fewer than two episodes, or a v2 table).
        """
        out = np.zeros((len(rows), len(self.objective_names)))
        for j, i in enumerate(rows):
            se = self.rows[i].situations[situation].se
            if se is not None:
                out[j] = [se[n] for n in self.objective_names]
        return out

    def save(self, path: str | Path) -> Path:
        """Write the table as JSON, atomically (never a half-written table); parent directories are made.

        Args:
            path: the file to write (``<scenario>.json`` by convention).

        Returns:
            ``path`` as a ``Path``.

        Raises:
            OSError: the file cannot be written.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2) + "\n")
        tmp.replace(path)  # never a half-written table
        return path


def shipped_tables_dir() -> Path:
    """The directory of the shipped Pareto tables (``urban.json``, ``highway.json``,
    ``parking.json``), wherever the package is installed and whatever the working directory.

    Returns:
        ``$ADAPTIVE_MPC_TABLES`` where it is set; else the copy installed inside the package
        (``adaptive_mpc/calibration/``); else the source tree's ``calibration/``.

    Raises:
        TableError: none of them exists.
    """
    if os.environ.get(TABLES_DIR_ENV):
        return Path(os.environ[TABLES_DIR_ENV])
    package = Path(__file__).resolve().parents[1]
    for d in (package / "calibration", package.parents[1] / "calibration"):
        if d.is_dir():
            return d
    raise TableError("no shipped tables (calibration/) beside the package; give the tables' directory")


def shipped_table(kind: str, scenario_hash: str | None = None) -> ParetoTable:
    """The shipped Pareto table of a scenario kind, ``shipped_tables_dir() / f"{kind}.json"``,
    validated (``load_table``).

    Args:
        kind: the scenario kind whose table is wanted: ``"urban"``, ``"highway"`` or ``"parking"``.
        scenario_hash: the SHA-256 (64 hex digits) of the scenario file the table must have been
            made from (``load_scenario``'s second value); None: not checked.

    Returns:
        The validated table.

    Raises:
        TableError: no shipped tables, no table for ``kind`` (the message names the kinds that
            have one), a table that does not validate, or one made from another scenario file.
    """
    directory = shipped_tables_dir()
    path = directory / f"{kind}.json"
    if not path.is_file():
        known = sorted(p.stem for p in directory.glob("*.json"))
        raise TableError(f"no shipped table for {kind!r} in {directory}; shipped: {', '.join(known) or 'none'}")
    return load_table(path, scenario_hash)


def load_table(path: str | Path, scenario_hash: str | None = None) -> ParetoTable:
    """The validated Pareto table in the file at ``path`` (a v2 table is upgraded to v3 on load).

    Args:
        path: a table's JSON file, as ``calibrate`` writes it (``shipped_table`` finds the shipped
            ones wherever the package is installed).
        scenario_hash: the SHA-256 (64 hex digits) of the scenario file the table must have been
            made from (``load_scenario``'s second value); None: not checked.

    Returns:
        The validated table.

    Raises:
        TableError: no such file, a directory, a calibration archive (SQLite) instead of its
            table, not UTF-8, another schema version, a field that does not validate (the message
            names the file and the field), or a table made from another version of the scenario
            file than ``scenario_hash``.
    """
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
    version = _schema_version(text)
    if version in UPGRADED_VERSIONS:
        text = _upgraded(text)
    try:
        table = ParetoTable.model_validate_json(text)
    except ValidationError as exc:
        if version is not None and version != SCHEMA_VERSION and version not in UPGRADED_VERSIONS:
            # another version's table: say so, not its fields
            raise TableError(f"{path}: a schema v{version} table; this version reads v{SCHEMA_VERSION} "
                             f"(and v{', v'.join(map(str, UPGRADED_VERSIONS))}, upgraded): calibrate the scenario "
                             "again") from None
        raise TableError(describe_validation_error(path, exc, "not a valid Pareto table")) from None
    if scenario_hash is not None and table.scenario_hash != scenario_hash:
        raise TableError(f"{path} was made from another version of scenario {table.scenario_id!r}: its scenario_hash "
                         f"is {table.scenario_hash[:12]}…, the scenario file's is {scenario_hash[:12]}…")
    return table


def _schema_version(text: str) -> int | None:
    """The declared schema version, when the text is a JSON object with a whole-number one."""
    try:
        data = json.loads(text)
    except ValueError:
        return None
    version = data.get("schema_version") if isinstance(data, dict) else None
    return version if isinstance(version, int) and not isinstance(version, bool) and 0 < version < 100 else None


def _upgraded(text: str) -> str:
    """A v2 table's text as v3: the same rows, their spreads unknown (the fields' defaults)."""
    data = json.loads(text)
    data["schema_version"] = SCHEMA_VERSION
    return json.dumps(data)
