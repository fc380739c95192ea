"""The urban loop: ego lane, road edges and the desired-speed profile built from a scenario."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from adaptive_mpc.path import ReferencePath
from adaptive_mpc.scenario import UrbanScenario

KMH = 1 / 3.6


@dataclass(frozen=True)
class SpeedPlan:
    """v_des(s): the speed limits, reached with bounded acceleration and capped in curves.

    Sampled on a grid along the lane; ``__call__`` interpolates and repeats with the lap.
    """

    s_m: np.ndarray
    v_mps: np.ndarray
    v_limit_mps: np.ndarray
    length_m: float

    def __call__(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=float) % self.length_m, self.s_m, self.v_mps)

    def limit(self, s) -> np.ndarray:
        s_in = np.asarray(s, dtype=float) % self.length_m
        i = np.clip(np.searchsorted(self.s_m, s_in, side="right") - 1, 0, len(self.s_m) - 1)
        return self.v_limit_mps[i]

    def lap_time_s(self) -> float:
        """Nominal lap time: the time to drive the loop exactly at v_des."""
        v_mid = 0.5 * (self.v_mps[1:] + self.v_mps[:-1])
        return float(np.sum(np.diff(self.s_m) / v_mid))


def plan_speed(path: ReferencePath, scenario: UrbanScenario, ds_m: float = 0.5) -> SpeedPlan:
    n = int(np.ceil(path.length_m / ds_m))
    s = np.linspace(0.0, path.length_m, n + 1)
    starts = np.array([lim.from_m for lim in scenario.speed_limits])
    kmh = np.array([lim.kmh for lim in scenario.speed_limits])
    v_lim = kmh[np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(kmh) - 1)] * KMH
    prof = scenario.speed_profile
    kappa = np.abs(path.sample(s).kappa)
    v = np.minimum(v_lim, np.sqrt(prof.lat_accel_max_mps2 / np.maximum(kappa, 1e-9)))
    h = np.diff(s)
    # two laps of forward (acceleration) and backward (deceleration) passes make the loop consistent
    for _ in range(2):
        for i in range(1, n + 1):
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * prof.accel_mps2 * h[i - 1]))
        v[0] = min(v[0], v[-1])
        for i in range(n - 1, -1, -1):
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * prof.decel_mps2 * h[i]))
        v[-1] = min(v[-1], v[0])
    return SpeedPlan(s, v, v_lim, path.length_m)


@dataclass(frozen=True)
class UrbanWorld:
    """Everything the closed loop needs from the map; right-hand traffic, ego on its lane centre."""

    centreline: ReferencePath
    lane: ReferencePath
    speed: SpeedPlan
    lane_width_m: float
    # signed lateral offsets of the road edges from the ego lane centre (left > 0)
    edge_right_m: float
    edge_left_m: float

    @classmethod
    def from_scenario(cls, scenario: UrbanScenario) -> UrbanWorld:
        centre = scenario.road.centreline()
        w = scenario.road.lane_width_m
        lane = centre.offset(-w / 2)
        return cls(centre, lane, plan_speed(lane, scenario), w, -w / 2, 1.5 * w)

    def map_lines(self, x_range=None, ds_m: float = 1.0) -> dict[str, list[np.ndarray]]:
        """Road edges and the centre line of the loop as closed polylines."""
        def line(path: ReferencePath) -> np.ndarray:
            p = path.sample(np.linspace(0.0, path.length_m, int(np.ceil(path.length_m / ds_m)) + 1))
            return np.column_stack([p.x, p.y])

        edges = [line(self.lane.offset(self.edge_right_m)), line(self.lane.offset(self.edge_left_m))]
        return {"edges": edges, "lane_lines": [line(self.centreline)]}

    def off_road(self, e_lat_m: np.ndarray) -> np.ndarray:
        return (e_lat_m < self.edge_right_m) | (e_lat_m > self.edge_left_m)
