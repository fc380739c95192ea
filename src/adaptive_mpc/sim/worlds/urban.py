"""The urban loop: ego lane, road edges, the desired-speed profile and the native plant, as a World."""

from __future__ import annotations

import numpy as np

from adaptive_mpc.reference import ReferencePath
from adaptive_mpc.scenario import UrbanScenario
from adaptive_mpc.sim.objectives import Reason
from adaptive_mpc.sim.perturbation import NOMINAL, Perturbation
from adaptive_mpc.sim.trajectory import PLANT_CHANNELS
from adaptive_mpc.sim.world import Box, Interval, StepContext, WorldEvent, first_row
from adaptive_mpc.vehicle.models import PLANT_STATES
from adaptive_mpc.vehicle.params import BMW_320I, VehicleParams
from adaptive_mpc.vehicle.plant import Plant, straight_driving_state

# the MPC's state (x, y, psi, v, delta, a) within the plant's
_MPC_STATE = np.array([PLANT_STATES.index(n) for n in ("x", "y", "psi", "v", "delta", "a")])


class UrbanWorld:
    """The urban loop as a ``World``: the map (right-hand traffic, the ego on its lane centre), the
    native plant driven from a rolling start at v_des(0), one lap. ``perturbation`` changes the
    plant (mass, inertia, tyres, a lateral force, an input delay), never the MPFC's model.

    Its map alone serves a foreign controller: ``lane`` (the ego lane's ``ReferencePath``) and
    ``speed`` (the desired-speed plan along it, ``speed(s_m)`` [m/s], ``speed.limit(s_m)`` the speed
    limit [m/s]).

    Args:
        scenario: an urban scenario (``load_scenario("urban")[0]``).
        vehicle: the plant's vehicle parameters.
    """

    perturbation: Perturbation = NOMINAL

    def __init__(self, scenario: UrbanScenario, vehicle: VehicleParams = BMW_320I):
        centre = scenario.road.centreline()
        w = scenario.road.lane_width_m
        self.scenario = scenario
        self.vehicle = vehicle
        self.centreline = centre
        self.lane = scenario.lane()
        self.speed = scenario.speed_plan(self.lane)
        self.steps_per_record = 1
        self.initial_path = self.lane
        self.nominal_duration_s = self.speed.lap_time_s()
        self.lane_width_m = w
        # signed lateral offsets of the road edges from the ego lane centre (left > 0)
        self.edge_right_m, self.edge_left_m = -w / 2, 1.5 * w
        sim = scenario.simulation
        self.dt_s = sim.plant_dt_s
        self.events: list[WorldEvent] = []
        self._plant: Plant | None = None
        self._mpfc = None
        self._s_prog = 0.0
        self._per = 1
        self._max_mpc_steps = 1

    # -- the World protocol ---------------------------------------------------------------------
    def reset(self, seed: int, mpfc) -> None:
        """Start a lap: the plant at the lane's start at v_des(0), the controller's path, gear and
        tracking point.

        Args:
            seed: unused (the loop has no randomness); the ``World`` protocol's.
            mpfc: the controller (``MPFC``); its sample time sets the plant steps per MPC step.

        Raises:
            ValueError: the MPC sample time is not a whole multiple of the plant step.
        """
        ts = mpfc.config.sample_time_s
        self._per = int(round(ts / self.dt_s))
        if abs(self._per * self.dt_s - ts) > 1e-9:
            raise ValueError(f"MPC sample time {ts} s is not a multiple of the plant step {self.dt_s} s")
        max_rows = int(np.ceil(self.scenario.simulation.time_limit_factor * self.speed.lap_time_s() / self.dt_s))
        self._max_mpc_steps = -(-max_rows // self._per)
        start = self.lane.sample(0.0)
        pert = self.perturbation
        self._plant = Plant(pert.plant_vehicle(mpfc.vehicle), self.dt_s, self._per, straight_driving_state(
            float(start.x), float(start.y), float(start.psi), float(self.speed(0.0))),
            delay_steps=round(pert.input_delay_s / self.dt_s))
        self._mpfc = mpfc
        self._s_prog = 0.0
        self.events = []
        mpfc.set_path(self.lane)
        mpfc.set_gear(1)
        mpfc.set_tracking_point(0.0)

    @property
    def max_mpc_steps(self) -> int:
        """The time limit in MPC steps (``simulation.time_limit_factor`` x the lap time at v_des)."""
        return self._max_mpc_steps

    @property
    def rows_per_interval(self) -> int:
        """Plant rows (plant steps) recorded per MPC interval."""
        return self._per

    def observe(self, k: int) -> StepContext:
        """The context of MPC step ``k``.

        Args:
            k: the MPC step.

        Returns:
            The measured state (6,), path position [m], speed and desired speed [m/s], the speed
            limit (``status["speed_limit_mps"]``) and the controller.
        """
        x = self._plant.state
        return StepContext(k=k, t_s=k * self._per * self.dt_s, state=x[_MPC_STATE], s_m=self._s_prog,
                           v_mps=float(x[3]), v_des_mps=float(self.speed(self._s_prog)),
                           status={"speed_limit_mps": float(self.speed.limit(self._s_prog))}, mpfc=self._mpfc)

    def start(self, ctx: StepContext) -> None:
        """Warm the controller up at the first step's state.

        Args:
            ctx: the first step's context.
        """
        self._mpfc.reset(ctx.state, 0.0)

    def advance(self, k: int, res) -> Interval:
        """Apply the step's input over one MPC interval of plant steps.

        Args:
            k: the MPC step.
            res: the MPC step's result (its input ``u``).

        Returns:
            The interval's plant rows (``PLANT_CHANNELS``) and events: off the road, the lap done.
        """
        per, dt = self._per, self.dt_s
        xs, acc = self._plant.advance(res.u)
        s_proj, e_lat = self.lane.project(xs[:, 0], xs[:, 1], self._s_prog)
        rows = np.empty((per, len(PLANT_CHANNELS)))
        rows[:, 0] = k * per * dt + dt * np.arange(1, per + 1)
        rows[:, 1:4] = xs[:, :3]
        rows[:, 4] = xs[:, 3]
        rows[:, 5] = self.speed(s_proj)
        rows[:, 6] = e_lat
        rows[:, 7] = s_proj
        rows[:, 8] = acc[:, 1]
        rows[:, 9] = acc[:, 0]
        rows[:, 10:12] = res.u
        rows[:, 12] = xs[:, 6]
        rows[:, 13] = k
        events = {}
        off = first_row(self.off_road(e_lat))
        if off is not None:
            events[Reason.OFF_ROAD] = (off, f"off the road: lateral error {e_lat[off]:+.2f} m at "
                                            f"t = {rows[off, 0]:.2f} s")
        done = first_row(s_proj >= self.lane.length_m)
        if done is not None:
            events[Reason.OK] = (done, "")
        self._s_prog = float(s_proj[-1])
        return Interval(rows, events)

    def time_up(self, traj) -> tuple[Reason, str]:
        """The outcome of a lap not completed within the time limit.

        Args:
            traj: the run's trajectory.

        Returns:
            ``Reason.LAP_NOT_COMPLETED`` and how far it got.
        """
        return Reason.LAP_NOT_COMPLETED, (f"{self._s_prog:.1f} of {self.lane.length_m:.1f} m driven in the time "
                                          f"limit of {self._max_mpc_steps * self._per * self.dt_s:.1f} s")

    def map_lines(self, x_range=None, ds_m: float = 1.0) -> dict[str, list[np.ndarray]]:
        """Road edges and the centre line of the loop as closed polylines.

        Args:
            x_range: unused (the loop is drawn whole); the ``World`` protocol's.
            ds_m: the spacing [m] of the polylines' points along the lane.

        Returns:
            {"edges": two (n, 2) arrays [m], "lane_lines": one (n, 2) array [m]}.
        """
        def line(path: ReferencePath) -> np.ndarray:
            p = path.sample(np.linspace(0.0, path.length_m, int(np.ceil(path.length_m / ds_m)) + 1))
            return np.column_stack([p.x, p.y])

        edges = [line(self.lane.offset(self.edge_right_m)), line(self.lane.offset(self.edge_left_m))]
        return {"edges": edges, "lane_lines": [line(self.centreline)]}

    def obstacles(self) -> dict[str, list[Box]]:
        """Static obstacles by kind.

        Returns:
            {}: none on the urban loop.
        """
        return {}

    def goal(self) -> Box | None:
        """The target pose to reach.

        Returns:
            None: a lap ends where it started.
        """
        return None

    def traffic(self) -> list[Box]:
        """Footprints of the other moving road users now.

        Returns:
            []: none on the urban loop.
        """
        return []

    # -- the map ----------------------------------------------------------------------------------
    def off_road(self, e_lat_m: np.ndarray) -> np.ndarray:
        """Whether lateral errors lie beyond the road's edges.

        Args:
            e_lat_m: (n,) lateral errors [m] from the ego lane centre, left > 0.

        Returns:
            (n,) bool.
        """
        return (e_lat_m < self.edge_right_m) | (e_lat_m > self.edge_left_m)
