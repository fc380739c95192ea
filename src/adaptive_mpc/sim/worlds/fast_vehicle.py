"""highway-env's IDM vehicles in plain floats: the vehicles of the fast traffic path (``fast_road``).

highway-env's IDM vehicles do their scalar arithmetic through numpy: ``np.clip``, ``np.power``,
``np.arcsin``, ``np.arctan``, ``np.tan``, ``np.cos``, ``np.sin``, ``np.dot`` of 2-vectors and numpy
scalars, each a Python-level call, tens per vehicle and step. ``FastIDMVehicle`` evaluates the same
equations of IDM, MOBIL's accelerations, the steering controller and the kinematic bicycle in plain
floats with ``math`` (a clip by comparisons returns one of its inputs, the same value). ``math``'s
transcendental functions differ from numpy's in the last bit of some results (on one machine 1 in 12
``arcsin``s, 1 in 19 ``power``s): this is the one place where the fast path's numbers are not the
plain path's bit for bit.

The last bits stay last bits: over whole episodes of 10 highway seeds and 3 θ the largest difference
of any vehicle's position, heading or speed is 4.3e-11, and every lane change, collision and episode
ending is the plain path's (tests/sim/test_fast_traffic.py compares every vehicle at every step with
the plain path, the discrete states exactly, the continuous to 1e-9).
"""

from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from adaptive_mpc.sim.worlds.hwenv import clip_scalar as _clip

_VELOCITIES = (RoadObject.velocity, Vehicle.velocity)


def _power(x: float, y: float) -> float:
    """``np.power`` of two scalars in ``math``: its last bit may differ; an overflow is inf as there."""
    try:
        return math.pow(x, y)
    except OverflowError:
        return math.inf
    except ValueError:  # a negative base with a fractional exponent
        return math.nan


class FastIDMVehicle(IDMVehicle):
    """highway-env's ``IDMVehicle``, its hot methods in plain floats: ``np.clip`` as ``_clip`` and
    numpy's scalar functions as ``math``'s, every other operation and its order those of the method
    it mirrors (the last bits of a transcendental function may differ). Installed on an existing
    vehicle by swapping its class after the reset (``install``): its constructor and
    ``randomize_behavior`` have drawn from the random generator as highway-env's, and nothing here
    draws."""

    def act(self, action: dict | str | None = None) -> None:
        """``IDMVehicle.act``: MOBIL, the steering controller, then IDM on the current (and the target)
        lane."""
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = _clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                         self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(self, front_vehicle, rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(self, front_vehicle, rear_vehicle))
        Vehicle.act(self, {"steering": steering,
                           "acceleration": _clip(acceleration, -self.ACC_MAX, self.ACC_MAX)})

    def acceleration(self, ego_vehicle: Vehicle | None, front_vehicle: Vehicle | None = None,
                     rear_vehicle: Vehicle | None = None) -> float:
        """``IDMVehicle.acceleration``: IDM's free-road term, less the gap term behind a leader."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - _power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            ratio = self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d)
            acceleration -= self.COMFORT_ACC_MAX * (ratio * ratio)
        return acceleration

    def desired_gap(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True) -> float:
        """``IDMVehicle.desired_gap``: the velocities' difference along the ego's heading in plain floats."""
        d0 = self.DISTANCE_WANTED
        tau = self.TIME_WANTED
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        ego_speed = ego_vehicle.speed
        if projected and not (_plain_velocity(ego_vehicle) and _plain_velocity(front_vehicle)):
            return IDMVehicle.desired_gap(self, ego_vehicle, front_vehicle, projected)
        if projected:
            ex, ey = math.cos(ego_vehicle.heading), math.sin(ego_vehicle.heading)
            front_speed, front_heading = front_vehicle.speed, front_vehicle.heading
            fx, fy = front_speed * math.cos(front_heading), front_speed * math.sin(front_heading)
            dv = (ego_speed * ex - fx) * ex + (ego_speed * ey - fy) * ey
        else:
            dv = ego_speed - front_vehicle.speed
        return d0 + ego_speed * tau + ego_speed * dv / (2 * math.sqrt(ab))

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """``ControlledVehicle.steering_control``: lateral offset to heading, heading to steering
        (``math``'s arcsin, arctan and tan)."""
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_future_heading = target_lane.heading_at(lane_coords[0] + self.speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = math.asin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = math.asin(
            _clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = math.atan(2 * math.tan(slip_angle))
        return float(_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def step(self, dt: float) -> None:
        """``IDMVehicle.step``: the timer, then ``Vehicle.step``'s kinematic bicycle in plain floats
        (``math``'s arctan, tan, cos and sin; the position updated in place as there)."""
        self.timer += dt
        self.clip_actions()
        delta_f = self.action["steering"]
        beta = math.atan(1 / 2 * math.tan(delta_f))
        speed, heading = float(self.speed), float(self.heading)
        position = self.position
        position[0] += speed * math.cos(heading + beta) * dt
        position[1] += speed * math.sin(heading + beta) * dt
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading = heading + speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed = speed + self.action["acceleration"] * dt
        self.on_state_update()


def _plain_velocity(vehicle) -> bool:
    """Whether ``vehicle``'s velocity is highway-env's speed * (cos heading, sin heading)."""
    cls = type(vehicle)
    return cls.direction is RoadObject.direction and cls.velocity in _VELOCITIES
