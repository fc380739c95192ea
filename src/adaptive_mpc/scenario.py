"""Scenario files: TOML data validated by pydantic, with errors that name the field."""

from __future__ import annotations

import functools
import hashlib
import os
import typing
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, TypeAdapter, model_validator

from adaptive_mpc.control.weights import THETA_DIM, validate_theta
from adaptive_mpc.errors import InputError
from adaptive_mpc.inputs import StrictModel, load_toml, read_toml
from adaptive_mpc.reference import KMH, ReferencePath, Segment, SpeedPlan, plan_speed

#: ids become file names (calibration/<id>.json): letters, digits, "_" and "-", no path separators
ScenarioId = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")]
MAX_SEED = 2**32 - 1  # numpy, gymnasium and pymoo seeds
DEFAULT_SCENARIO = "urban"  # the paper's loop: what simulate and calibrate take when none is named


class ScenarioError(InputError):
    """A scenario that cannot be loaded; the message names the file and the field."""


_MODELS: dict[str, type[ScenarioModel]] = {}


class ScenarioModel(StrictModel):
    """The base of every kind's scenario model. Its ``kind`` field, a one-value literal, names the
    kind in files; defining the model is what makes the loader know the kind."""

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        (kind,) = typing.get_args(cls.model_fields["kind"].annotation)
        _MODELS[kind] = cls
        _adapter.cache_clear()


def scenario_models() -> dict[str, type[ScenarioModel]]:
    """Every kind's scenario model, in the order they were defined."""
    return dict(_MODELS)


@functools.cache
def _adapter() -> TypeAdapter:
    """One validator of every kind's model, chosen by the file's ``kind``."""
    return TypeAdapter(Annotated[typing.Union[tuple(_MODELS.values())], Field(discriminator="kind")])  # noqa: UP007


class Straight(StrictModel):
    type: Literal["straight"]
    length_m: float = Field(gt=0, le=10_000)


class Arc(StrictModel):
    type: Literal["arc"]
    radius_m: float = Field(gt=0, le=10_000)
    angle_deg: float = Field(ge=-360, le=360, description="turn angle, positive = left")

    @model_validator(mode="after")
    def _nonzero(self):
        if self.angle_deg == 0:
            raise ValueError("angle_deg must not be 0 (use a straight)")
        return self


class Pose(StrictModel):
    x_m: float = Field(0.0, ge=-1e5, le=1e5)
    y_m: float = Field(0.0, ge=-1e5, le=1e5)
    psi_deg: float = Field(0.0, ge=-360, le=360)


class Road(StrictModel):
    lane_width_m: float = Field(3.5, ge=2.0, le=6.0)
    start: Pose = Pose()
    segments: list[Annotated[Straight | Arc, Field(discriminator="type")]] = Field(min_length=1)
    closure_tolerance_m: float = Field(0.05, gt=0, le=1.0)

    def centreline(self) -> ReferencePath:
        segs = []
        for seg in self.segments:
            if isinstance(seg, Straight):
                segs.append(Segment(seg.length_m))
            else:
                angle = np.deg2rad(seg.angle_deg)
                segs.append(Segment(seg.radius_m * abs(angle), np.sign(angle) / seg.radius_m))
        return ReferencePath(segs, self.start.x_m, self.start.y_m, np.deg2rad(self.start.psi_deg))

    @model_validator(mode="after")
    def _closed_loop(self):
        path = self.centreline()
        gap, dpsi = path.closure_gap_m()
        if gap > self.closure_tolerance_m or dpsi > 1e-6 or path.turns == 0:
            raise ValueError(
                f"segments do not form a closed loop: the end is {gap:.3f} m and {np.rad2deg(dpsi):.3f} deg "
                f"from the start (total turn {np.rad2deg(path.end_pose[2] - path.start_pose[2]):.1f} deg, "
                "a loop turns by +-360)"
            )
        for i, seg in enumerate(self.segments):
            if isinstance(seg, Arc) and seg.radius_m <= 1.5 * self.lane_width_m:
                raise ValueError(f"segments.{i}: radius_m {seg.radius_m} is too tight for two lanes of {self.lane_width_m} m")
        return self


class SpeedLimit(StrictModel):
    from_m: float = Field(ge=0, le=1e5, description="arc length along the ego lane where the limit starts")
    kmh: float = Field(gt=0, le=200)


class SpeedProfile(StrictModel):
    accel_mps2: float = Field(1.0, gt=0, le=10)
    decel_mps2: float = Field(1.0, gt=0, le=10)
    lat_accel_max_mps2: float = Field(4.0, gt=0, le=15)


class Crash(StrictModel):
    """The crash rules every world shares (the world adds its own: off the road, a collision, ...)."""

    e_lat_max_m: float = Field(1.5, gt=0, le=10)
    max_consecutive_solver_failures: int = Field(10, ge=1, le=1000)


class Simulation(StrictModel):
    plant_dt_s: float = Field(0.01, ge=1e-4, le=0.1, description="a whole fraction of the MPC sample time")
    time_limit_factor: float = Field(2.0, gt=1.0, le=100, description="time limit = factor * nominal lap time")


class Controller(StrictModel):
    sample_time_s: float = Field(0.1, gt=0, le=0.1)
    horizon_steps: int = Field(20, ge=2, le=200)
    solver: str = "rti-gn-daqp"
    default_theta: list[float] = Field(min_length=THETA_DIM, max_length=THETA_DIM)

    @model_validator(mode="after")
    def _check(self):
        from adaptive_mpc.control.mpfc import SOLVERS

        if self.solver not in SOLVERS:
            raise ValueError(f"solver {self.solver!r} is not one of {', '.join(SOLVERS)}")
        if self.sample_time_s * self.horizon_steps < 2.0 - 1e-9:
            raise ValueError("the prediction horizon sample_time_s * horizon_steps must be at least 2 s")
        validate_theta(self.default_theta)
        return self


class CalibrationSection(StrictModel):
    """Fixed objective normalization: y_n = (y - ideal) / (reference - ideal); hypervolume is measured
    against y_n = (1, 1, 1), so the reference is the worst performance that still counts."""

    ideal: list[Annotated[float, Field(ge=-1e6, le=1e6)]] = Field(min_length=3, max_length=3)
    reference: list[Annotated[float, Field(ge=-1e6, le=1e6)]] = Field(min_length=3, max_length=3)
    #: highway and parking: the episode seeds one evaluation drives (a crash on any is a crash);
    #: default: the world's own seed alone
    episodes: list[Annotated[int, Field(ge=0, le=MAX_SEED)]] | None = Field(None, min_length=1, max_length=20)

    @model_validator(mode="after")
    def _ordered(self):
        if any(r <= i for i, r in zip(self.ideal, self.reference, strict=True)):
            raise ValueError("reference must exceed ideal in every objective")
        if self.episodes is not None and len(set(self.episodes)) != len(self.episodes):
            raise ValueError("episodes must be distinct seeds")
        return self


MAX_LAP_S = 3600.0  # an urban lap at v_des
MAX_PLANT_STEPS = 1_000_000  # an urban run's time limit in plant steps (its recording's rows)


class UrbanScenario(ScenarioModel):
    """The paper's urban loop: a closed two-lane two-way road, right-hand traffic."""

    id: ScenarioId
    kind: Literal["urban"]
    description: str = Field("", max_length=1000)
    calibration: CalibrationSection
    road: Road
    speed_limits: list[SpeedLimit] = Field(min_length=1)
    speed_profile: SpeedProfile = SpeedProfile()
    simulation: Simulation = Simulation()
    crash: Crash = Crash()
    controller: Controller

    @model_validator(mode="after")
    def _limits(self):
        starts = [lim.from_m for lim in self.speed_limits]
        if starts[0] != 0:
            raise ValueError("speed_limits: the first limit must start at from_m = 0")
        if any(b <= a for a, b in zip(starts, starts[1:])):
            raise ValueError("speed_limits: from_m must increase strictly")
        if self.calibration.episodes is not None:
            raise ValueError("calibration.episodes: the urban loop has no randomness, it has one episode")
        ratio = self.controller.sample_time_s / self.simulation.plant_dt_s
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"simulation.plant_dt_s = {self.simulation.plant_dt_s:g} s must divide "
                             f"controller.sample_time_s = {self.controller.sample_time_s:g} s into whole plant steps")
        self._check_lap_time()
        return self

    def lane(self) -> ReferencePath:
        """The ego's lane: the centre of the right lane of the road."""
        return self.road.centreline().offset(-self.road.lane_width_m / 2)

    def speed_plan(self, lane: ReferencePath | None = None) -> SpeedPlan:
        """v_des along the ego lane (``lane``, default ``self.lane()``)."""
        prof = self.speed_profile
        return plan_speed(self.lane() if lane is None else lane, [lim.from_m for lim in self.speed_limits],
                          [lim.kmh for lim in self.speed_limits], prof.accel_mps2, prof.decel_mps2,
                          prof.lat_accel_max_mps2)

    def _check_lap_time(self) -> None:
        """A lap the simulation can drive: at most MAX_LAP_S at v_des, and its time limit at most
        MAX_PLANT_STEPS plant steps; the message names the limit that makes it too slow."""
        lane = self.lane()
        lap_s = self.speed_plan(lane).lap_time_s()
        if not lap_s <= MAX_LAP_S:
            ends = [lim.from_m for lim in self.speed_limits[1:]] + [lane.length_m]
            at_limits = [max(0.0, min(end, lane.length_m) - lim.from_m) / (lim.kmh * KMH)
                         for lim, end in zip(self.speed_limits, ends, strict=True)]
            i = int(np.argmax(at_limits))
            if sum(at_limits) > MAX_LAP_S / 2:  # the limits make it slow, not the curves or the ramps
                raise ValueError(f"speed_limits.{i}.kmh: at {self.speed_limits[i].kmh:g} km/h a lap of the "
                                 f"{lane.length_m:.0f} m lane takes {lap_s:.3g} s, more than the {MAX_LAP_S:.0f} s "
                                 "a lap may take")
            raise ValueError(f"speed_profile: a lap at v_des takes {lap_s:.3g} s, more than the {MAX_LAP_S:.0f} s a "
                             "lap may take (lat_accel_max_mps2 caps the speed in curves)")
        steps = self.simulation.time_limit_factor * lap_s / self.simulation.plant_dt_s
        if steps > MAX_PLANT_STEPS:
            raise ValueError(f"simulation.time_limit_factor: its time limit of {self.simulation.time_limit_factor:g} "
                             f"x {lap_s:.0f} s is {steps:.3g} plant steps of {self.simulation.plant_dt_s:g} s, more "
                             f"than {MAX_PLANT_STEPS:,}")


class CrashRegion(StrictModel):
    """Points of the unit box within ``radius`` of ``centre`` crash, standing in for failed simulations."""

    centre: list[Annotated[float, Field(ge=0, le=1)]] = Field(min_length=5, max_length=5)
    radius: float = Field(gt=0, le=3)
    #: a crashed run ends early, as a simulation does: after (distance from the centre / radius) of
    #: its steps, so that a point near the edge of the region crashes late and one at its centre at once
    ends_early: bool = False


class SyntheticScenario(ScenarioModel):
    """A cheap test problem on the same theta box (mapped to the unit box), e.g. DTLZ2 with 3 objectives.

    ``steps_per_evaluation`` and ``eval_time_s`` (a real sleep) stand in for the cost of a simulation
    so that budgets, overhead accounting and adaptive batch sizes behave as they do on a real scenario.
    ``modelled_eval_time_s`` declares such a cost without spending it: it is added to each
    evaluation's reported wall time (as the simulation it stands in for would have taken), so that
    the adaptive batch size sees a realistic ratio of overhead to simulation time in a fast test.
    ``fail_radius`` puts a small ball around the crash-region centre where the evaluation raises
    (``fail_mode = "raise"``) or kills its worker process (``"exit"``): fault injection for executors.
    """

    id: ScenarioId
    kind: Literal["synthetic"]
    description: str = Field("", max_length=1000)
    problem: Literal["dtlz2", "spheres"] = "dtlz2"
    crash_region: CrashRegion | None = None
    steps_per_evaluation: int = Field(8400, ge=1, le=10**8)
    eval_time_s: float = Field(0.0, ge=0.0, le=3600)
    modelled_eval_time_s: float = Field(0.0, ge=0.0, le=3600)
    fail_mode: Literal["none", "raise", "exit"] = "none"
    fail_radius: float = Field(0.0, ge=0.0, le=3)
    calibration: CalibrationSection

    @model_validator(mode="after")
    def _one_episode(self):
        if self.calibration.episodes is not None:
            raise ValueError("calibration.episodes: a synthetic problem has no episodes")
        return self


class Frequencies(StrictModel):
    """highway-env's two clocks: the MPC acts at the policy rate, traffic and ego integrate at the
    simulation rate (a whole multiple of it)."""

    policy_frequency_hz: int = Field(10, ge=10, le=1000, description="MPC rate; the MPC sample time is its inverse")
    simulation_frequency_hz: int = Field(10, ge=10, le=1000)

    @model_validator(mode="after")
    def _multiple(self):
        if self.simulation_frequency_hz % self.policy_frequency_hz:
            raise ValueError("simulation_frequency_hz must be a whole multiple of policy_frequency_hz")
        return self


class HighwayWorldSection(Frequencies):
    seed: int = Field(0, ge=0, le=MAX_SEED)
    lanes: int = Field(4, ge=2, le=6)
    vehicles: int = Field(25, ge=0, le=200, description="other vehicles, placed ahead of the ego")
    vehicles_density: float = Field(1.0, gt=0, le=10)
    initial_lane: int | None = Field(None, ge=0, description="the ego's start lane; None: seeded random")
    episode_s: float = Field(60.0, gt=0, le=3600)
    set_speed_mps: float = Field(30.0, gt=0, le=40)
    traffic_speed_mps: list[Annotated[float, Field(gt=0, le=60)]] = Field([18.0, 28.0], min_length=2, max_length=2,
                                                                       description="desired speeds of the others")
    min_mean_speed_mps: float = Field(15.0, ge=0, le=40, description="below this mean speed the episode is a timeout")

    @model_validator(mode="after")
    def _lane(self):
        if self.traffic_speed_mps[0] > self.traffic_speed_mps[1]:
            raise ValueError("traffic_speed_mps must be [low, high] with low <= high")
        if self.initial_lane is not None and self.initial_lane >= self.lanes:
            raise ValueError(f"initial_lane {self.initial_lane} does not exist on a road of {self.lanes} lanes")
        return self


class Behaviour(StrictModel):
    """Car following by a constant time gap and overtaking on free adjacent lanes."""

    time_gap_s: float = Field(1.5, gt=0, le=10)
    standstill_gap_m: float = Field(10.0, gt=0, le=100)
    gap_time_constant_s: float = Field(2.0, gt=0, le=60)
    overtake_speed_margin_mps: float = Field(2.0, ge=0, le=20)
    overtake_lookahead_m: float = Field(80.0, gt=0, le=1000)
    lane_change_time_gap_s: float = Field(1.0, gt=0, le=10)
    lane_change_s: float = Field(4.0, ge=1.0, le=30, description="duration of the lateral transition")
    lane_change_delay_s: float = Field(0.5, ge=0.0, le=10, description="the S-curve starts this far ahead of the ego")
    lane_change_cooldown_s: float = Field(3.0, ge=0.0, le=600)


def _check_rate(controller: Controller, world: Frequencies) -> None:
    if abs(controller.sample_time_s * world.policy_frequency_hz - 1.0) > 1e-9:
        raise ValueError(f"controller.sample_time_s must be 1 / policy_frequency_hz = "
                         f"{1.0 / world.policy_frequency_hz:g} s: the MPC acts once per highway-env step")


class HighwayScenario(ScenarioModel):
    """highway-env's highway-v0: straight multi-lane road, seeded traffic, behaviour layer on top."""

    id: ScenarioId
    kind: Literal["highway"]
    description: str = Field("", max_length=1000)
    calibration: CalibrationSection
    highway: HighwayWorldSection = HighwayWorldSection()
    behaviour: Behaviour = Behaviour()
    crash: Crash = Crash()
    controller: Controller

    @model_validator(mode="after")
    def _rate(self):
        _check_rate(self.controller, self.highway)
        return self


class ParkingWorldSection(Frequencies):
    seed: int = Field(0, ge=0, le=MAX_SEED)
    parked_vehicles: int = Field(10, ge=0, le=26, description="the lot has 28 spots, two taken by ego and goal")
    episode_s: float = Field(60.0, gt=0, le=3600)
    cruise_speed_mps: float = Field(2.0, gt=0, le=5)
    decel_mps2: float = Field(0.5, gt=0, le=5)
    turn_radii_m: list[Annotated[float, Field(ge=3, le=50)]] = Field([7.0, 8.5, 10.0], min_length=1, max_length=10)
    runways_m: list[Annotated[float, Field(gt=0, le=30)]] = Field([4.0, 6.0], min_length=1, max_length=10,
                                                                   description="final straight into the spot")
    clearance_m: float = Field(0.3, ge=0, le=2, description="planned distance kept from parked cars and walls")
    cusp_cost_m: float = Field(10.0, ge=0, le=1000, description="plan cost of a change of gear, in metres of path")
    min_leg_m: float = Field(2.0, ge=0, le=20, description="plans with a shorter forward or reverse leg are dropped")
    position_tolerance_m: float = Field(0.3, gt=0, le=5)
    heading_tolerance_rad: float = Field(0.1, gt=0, le=3.15)
    stop_speed_mps: float = Field(0.05, gt=0, le=1)
    cusp_tolerance_m: float = Field(0.5, gt=0, le=5)


class ParkingScenario(ScenarioModel):
    """highway-env's parking-v0 with walls and parked vehicles; Reeds-Shepp plan, MPFC per gear."""

    id: ScenarioId
    kind: Literal["parking"]
    description: str = Field("", max_length=1000)
    calibration: CalibrationSection
    parking: ParkingWorldSection = ParkingWorldSection()
    crash: Crash = Crash()
    controller: Controller

    @model_validator(mode="after")
    def _rate(self):
        _check_rate(self.controller, self.parking)
        return self



SCENARIO_DIR_ENV = "ADAPTIVE_MPC_SCENARIOS"


def scenario_dirs() -> list[Path]:
    """Where scenario names are looked up: $ADAPTIVE_MPC_SCENARIOS, the installed copy, the source tree."""
    dirs = []
    if os.environ.get(SCENARIO_DIR_ENV):
        dirs.append(Path(os.environ[SCENARIO_DIR_ENV]))
    here = Path(__file__).resolve().parent
    dirs += [here / "scenarios", here.parents[1] / "scenarios"]
    return [d for d in dirs if d.is_dir()]


def find_toml(name_or_path: str | os.PathLike, subdir: str = "") -> tuple[Path | None, list[str], bool]:
    """A .toml file given by path, or by name as ``SUBDIR/NAME.toml`` in the scenario directories:
    (the path or None, the names known there, whether it was given as a path). A name means the
    known file even where the working directory has a folder of that name (``validate --out tour``
    leaves one); it is a path only when it ends in .toml or is a file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file():
        return (p if p.is_file() else None), [], True
    dirs = [d / subdir for d in scenario_dirs() if (d / subdir).is_dir()]
    for d in dirs:
        if (d / f"{name_or_path}.toml").is_file():
            return d / f"{name_or_path}.toml", [], False
    return None, sorted({f.stem for d in dirs for f in d.glob("*.toml")}), False


#: files beside the scenarios that are not scenarios: the situation policy (``sim.situations.POLICY_FILE``)
NOT_SCENARIOS = ("situations",)


def scenario_names() -> list[str]:
    """The scenarios known by name (the scenario directories' .toml files, not the policy)."""
    return sorted({f.stem for d in scenario_dirs() for f in d.glob("*.toml") if f.stem not in NOT_SCENARIOS})


def resolve_scenario_path(name_or_path: str | os.PathLike) -> Path:
    path, known, as_path = find_toml(name_or_path)
    if path is not None and not as_path and path.stem in NOT_SCENARIOS:
        raise ScenarioError(f"{str(name_or_path)!r} is the situation policy ({path}), not a scenario: give it as "
                            f"--policy; scenarios: {', '.join(scenario_names())}")
    if path is not None:
        return path
    if as_path:
        raise ScenarioError(f"{Path(name_or_path)}: no such scenario file")
    known = [k for k in known if k not in NOT_SCENARIOS]
    raise ScenarioError(f"unknown scenario {str(name_or_path)!r}; known: {', '.join(known) or 'none'}")


def load_scenario(name_or_path: str | os.PathLike) -> tuple[ScenarioModel, str]:
    """A scenario file, validated: by name (``"urban"``, ``"highway"``, ``"parking"``, ... from
    the scenario directories) or by path.

    Args:
        name_or_path: a scenario's name (``scenarios/<name>.toml``, also the installed copy, and
            ``$ADAPTIVE_MPC_SCENARIOS`` first) or a path to a ``.toml`` file.

    Returns:
        The scenario (the model of its ``kind``: ``UrbanScenario``, ``HighwayScenario``, ...) and
        the SHA-256 hex digest of the file's bytes (what a table made from it records as its
        ``scenario_hash``).

    Raises:
        ScenarioError: an unknown name (the message lists the known ones), no such file, the
            situation policy given as a scenario, not TOML, or a field that does not validate
            (the message names the file and the field).
    """
    path = resolve_scenario_path(name_or_path)
    try:
        scenario, raw = load_toml(path, _adapter(), "scenario", ScenarioError, "kind")
    except ScenarioError:
        data, _ = read_toml(path, "scenario", ScenarioError)  # refused: say so plainly where it has no kind
        if "kind" not in data:
            what = ("the situation policy, not a scenario (give it as --policy)" if {"rules", "preferences"} & {
                k for v in data.values() if isinstance(v, dict) for k in v} else "invalid scenario")
            raise ScenarioError(f"{path}: {what}\n  kind: Field required (a scenario names its kind at the top "
                                f"level, one of {', '.join(scenario_models())})") from None
        raise
    return scenario, hashlib.sha256(raw).hexdigest()


def scenario_from_json(text: str) -> ScenarioModel:
    """A scenario sent as JSON (e.g. to a remote worker that has no copy of the file)."""
    return _adapter().validate_json(text)
