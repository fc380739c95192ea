"""What the closed loop and its hooks see of a world: the ``World`` protocol and the step context.

A world is the part of an experiment outside the controller: the plant (native or highway-env),
the map, the reference path and its changes (lane changes, parking legs), the other road users and
the crash rules only it can check (leaving the road, a collision, the goal pose). The one loop in
``sim/loop.py`` drives every world the same way; viz draws every world through the same methods.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from adaptive_mpc.sim.objectives import Reason

if TYPE_CHECKING:
    from adaptive_mpc.control.mpfc import MPFC, StepResult
    from adaptive_mpc.reference import ReferencePath
    from adaptive_mpc.sim.perturbation import Perturbation
    from adaptive_mpc.sim.trajectory import Trajectory
    from adaptive_mpc.vehicle.params import VehicleParams


@dataclasses.dataclass(frozen=True)
class Box:
    """An oriented rectangle: centre, heading, length (along the heading) and width."""

    x: float
    y: float
    heading: float
    length: float
    width: float

    def distance(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Euclidean distance of points to the rectangle (0 inside)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        dx, dy = px - self.x, py - self.y
        lon, lat = np.abs(dx * c + dy * s) - self.length / 2, np.abs(-dx * s + dy * c) - self.width / 2
        return np.hypot(np.maximum(lon, 0.0), np.maximum(lat, 0.0))

    def corners(self) -> np.ndarray:
        """(4, 2) corners, counter-clockwise from the front left (in x-right, y-up terms)."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        lon = np.array([1.0, -1.0, -1.0, 1.0]) * self.length / 2
        lat = np.array([1.0, 1.0, -1.0, -1.0]) * self.width / 2
        return np.column_stack([self.x + lon * c - lat * s, self.y + lon * s + lat * c])

    @classmethod
    def of(cls, thing) -> Box:
        """The footprint of a highway-env vehicle or road object."""
        return cls(float(thing.position[0]), float(thing.position[1]), float(thing.heading), float(thing.LENGTH),
                   float(thing.WIDTH))


@dataclass(kw_only=True)
class StepContext:
    """What a hook, or an embedded scheduler, sees before MPC step ``k``.

    Built from keywords only (``StepContext(k=0, t_s=0.0, v_mps=10.0)``): given by position, a
    speed would silently become the state.

    In the project's own loop the world fills it (``World.observe``): the measured state, the path
    position, the world's own status and the controller (a hook may call ``set_weights`` on it).
    In someone else's stack none of those is needed; give by keyword what the stack measures: the
    time, the speeds, ``signals`` (the situation rules' signals by name, ``sim.situations.SIGNALS``)
    and for the supervisor ``e_lat_m`` and ``solve_ok``, e.g.
    ``StepContext(k=k, t_s=t, v_mps=v, v_des_mps=v_ref, e_lat_m=e, signals={"speed_limit_kmh": 50,
    "curvature_preview_max_per_m": kappa})``. A signal given in ``signals`` takes precedence over
    one derived from the status or the controller.

    Args:
        k: the MPC step, 0 at the start of the run.
        t_s: the time of the step [s] since the start of the run.
        state: (6,) the MPC's measured state: x [m], y [m], psi [rad], v [m/s], steering angle
            delta [rad], acceleration a [m/s^2]; None where the stack does not give it.
        s_m: the path position [m] of the tracking point on the reference in force (NaN: unknown).
        v_mps: the measured speed [m/s] (negative in reverse).
        v_des_mps: the desired speed [m/s] at ``s_m``.
        status: the world's own signals by name: ``speed_limit_mps``, ``lane_change``,
            ``time_gap_s`` [s], ``leg``, ``gear`` (+1 forward, -1 reverse), ``goal_distance_m`` [m].
        mpfc: the project's controller (``MPFC``), or None outside the project's loop.
        previous: the previous MPC step's result (None at the first step, or where a loop does not
            give it).
        signals: the situation rules' signals as the stack measures them, by name
            (``curvature_preview_max_per_m`` [1/m], ``speed_limit_kmh`` [km/h], ``time_gap_s``
            [s], ``lane_change`` (0/1), ``gear``, ``goal_distance_m`` [m], ``v_mps``,
            ``v_des_mps``).
        e_lat_m: the measured lateral error from the reference [m], left > 0, for the supervisor;
            None: computed from ``state`` and the controller's path where there are both.
        solve_ok: whether the controller's last solve succeeded, for the supervisor; None: from
            ``previous``.
    """

    k: int
    t_s: float
    state: np.ndarray | None = None
    s_m: float = math.nan
    v_mps: float = math.nan
    v_des_mps: float = math.nan
    status: dict[str, float | int | bool] = field(default_factory=dict)
    mpfc: MPFC | None = None
    _preview: np.ndarray | None = field(default=None, repr=False)
    previous: StepResult | None = field(default=None, repr=False)
    signals: dict[str, float] = field(default_factory=dict)
    e_lat_m: float | None = None
    solve_ok: bool | None = None

    def preview_reach_m(self) -> float:
        """The preview's distance: one prediction horizon at max(|v|, |v_des|, 1 m/s).

        Returns:
            The distance [m].

        Raises:
            AttributeError: the context has no controller (``mpfc`` is None).
        """
        return max(abs(self.v_mps), abs(self.v_des_mps), 1.0) * self.mpfc.config.horizon_s

    def max_curvature_ahead(self) -> float:
        """The largest |curvature| of the reference ahead, over the preview's distance from ``s_m``
        (exact: the path's segments have constant curvature).

        Returns:
            max |curvature| [1/m]; NaN without the project's controller.
        """
        if self.mpfc is None:
            return math.nan
        return self.mpfc.path.max_abs_curvature(self.s_m, self.s_m + self.preview_reach_m())

    def curvature_preview(self) -> np.ndarray:
        """The reference curvature at N + 1 points from ``s_m`` over the preview's distance
        (``preview_reach_m``; computed on first use).

        Returns:
            (N + 1,) curvature [1/m], N the controller's horizon steps.

        Raises:
            AttributeError: the context has no controller (``mpfc`` is None).
        """
        if self._preview is None:
            mpfc = self.mpfc
            s = self.s_m + np.linspace(0.0, self.preview_reach_m(), mpfc.config.horizon_steps + 1)
            path = mpfc.path
            self._preview = path.sample(s if path.closed else np.clip(s, 0.0, path.length_m)).kappa
        return self._preview


#: called before each MPC step; hooks run in list order (a scheduler before the recorder)
Hook = Callable[[StepContext], None]


@dataclass
class Interval:
    """One MPC interval of a world: its plant rows (``PLANT_CHANNELS``) and the world's own events,
    each the row index where it happened and a detail (``Reason.OK`` for reaching the goal)."""

    rows: np.ndarray
    events: dict[Reason, tuple[int, str]] = field(default_factory=dict)


def first_row(mask: np.ndarray) -> int | None:
    """Index of the first True row of an interval's mask (where an event happened), or None."""
    if not mask.size:
        return None
    row = int(mask.argmax())  # the first maximum: the first True, or 0 where none is
    return row if mask[row] else None


@dataclass(frozen=True)
class WorldEvent:
    """Something the world did at MPC step ``k`` that a reviewer wants in the log."""

    k: int
    text: str


class World(Protocol):
    """One experiment's world, driven by ``sim.loop.run_closed_loop``."""

    vehicle: VehicleParams
    #: the desired speed [m/s] along the reference (the MPFC is built with it)
    speed: Callable
    #: simulator steps behind one recorded plant row
    steps_per_record: int
    #: the simulated time of one nominal run [s]: a lap, an episode
    nominal_duration_s: float
    #: the reference the MPFC is built with: a world's fixed map (the urban lane), or None where the
    #: reference comes with each episode (highway traffic, a parking plan) and ``reset`` sets it
    initial_path: ReferencePath | None
    #: what the world did during the episode (lane changes, parking legs), for the event log
    events: list[WorldEvent]
    #: how the plant differs from the MPFC's model (``sim.perturbation``; the registry's
    #: ``check_perturbation`` refuses what the world cannot model); set before ``reset``
    perturbation: Perturbation

    def reset(self, seed: int, mpfc: MPFC) -> None:
        """Start an episode: the plant's initial state, the controller's reference, gear and
        tracking point (not yet its warm start: ``start`` does that after the first hooks)."""
        ...

    @property
    def max_mpc_steps(self) -> int:
        """The time limit in MPC steps."""
        ...

    @property
    def rows_per_interval(self) -> int:
        """Plant rows recorded per MPC interval."""
        ...

    def observe(self, k: int) -> StepContext:
        """The context of MPC step k; the world's own decisions come first (e.g. a lane change)."""
        ...

    def start(self, ctx: StepContext) -> None:
        """Warm the controller up at the first step's state, with the weights then in force."""
        ...

    def advance(self, k: int, res: StepResult) -> Interval:
        """Apply the step's input over one MPC interval."""
        ...

    def time_up(self, traj: Trajectory) -> tuple[Reason, str]:
        """The outcome of an episode that reached the time limit without an event."""
        ...

    def map_lines(self, x_range: tuple[float, float]) -> dict[str, list[np.ndarray]]:
        """Lines of the map as polylines by kind (edges, lane_lines, spots)."""
        ...

    def obstacles(self) -> dict[str, list[Box]]:
        """Static obstacles by kind (walls, parked cars)."""
        ...

    def goal(self) -> Box | None:
        """The target pose to reach, if any."""
        ...

    def traffic(self) -> list[Box]:
        """Footprints of the other moving road users now."""
        ...
