"""Arc-length parametrized reference paths made of straights and circular arcs, and the desired
speed along one (``plan_speed``).

A path p(s) = (x(s), y(s)), heading psi(s) (continuous, not wrapped) and curvature kappa(s),
for s in [0, length). A closed path extends periodically: p(s + L) = p(s), psi(s + L) = psi(s) +
2 pi * turns, so an MPC horizon may run past the finish line. An open path (a lane, a parking
manoeuvre) extends straight along its end tangents instead, so a horizon may run past its end.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class Segment:
    """A straight (curvature 0) or an arc of signed curvature ``kappa`` (left turn > 0)."""

    length_m: float
    kappa_per_m: float = 0.0


@dataclass(frozen=True)
class PathSample:
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray


class ReferencePath:
    """Straights and arcs joined with continuous position and heading."""

    def __init__(self, segments: list[Segment], x0: float = 0.0, y0: float = 0.0, psi0: float = 0.0,
                 closed: bool = True):
        if not segments:
            raise ValueError("a path needs at least one segment")
        self.segments = list(segments)
        self.closed = closed
        lengths = np.array([seg.length_m for seg in segments], dtype=float)
        self._kappa = np.array([seg.kappa_per_m for seg in segments], dtype=float)
        self._s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self._starts = self._s0.tolist()  # plain floats for scalar look-ups
        self._abs_kappa = np.abs(self._kappa).tolist()
        self._len = lengths
        self.length_m = float(lengths.sum())
        n = len(segments)
        self._x0, self._y0, self._psi0 = np.zeros(n), np.zeros(n), np.zeros(n)
        x, y, psi = x0, y0, psi0
        for i, seg in enumerate(segments):
            self._x0[i], self._y0[i], self._psi0[i] = x, y, psi
            x, y, psi = _advance(x, y, psi, seg.kappa_per_m, seg.length_m)
        self.end_pose = (x, y, psi)
        self.start_pose = (x0, y0, psi0)
        self.turns = round((psi - psi0) / (2 * np.pi))
        self._pieces = _pieces(self)
        self._piece_starts = self._pieces.s_start.tolist()
        self._windows: dict[tuple[int, int, int], _Window] = {}

    def closure_gap_m(self) -> tuple[float, float]:
        """Distance and heading mismatch (mod 2 pi) between the end and the start of the path."""
        (xe, ye, pe), (xs, ys, ps) = self.end_pose, self.start_pose
        d_psi = (pe - ps + np.pi) % (2 * np.pi) - np.pi
        return float(np.hypot(xe - xs, ye - ys)), float(abs(d_psi))

    def offset(self, d_m: float) -> ReferencePath:
        """The parallel path at lateral offset ``d_m`` (left positive), e.g. a lane centre."""
        segs = []
        for seg in self.segments:
            scale = 1.0 - seg.kappa_per_m * d_m
            if scale <= 0:
                raise ValueError(f"offset {d_m} m exceeds the radius {1 / abs(seg.kappa_per_m):.2f} m of an arc")
            segs.append(Segment(seg.length_m * scale, seg.kappa_per_m / scale))
        x0, y0, psi0 = self.start_pose
        return ReferencePath(segs, x0 - d_m * np.sin(psi0), y0 + d_m * np.cos(psi0), psi0, self.closed)

    def _locate(self, s):
        s = np.asarray(s, dtype=float)
        lap = np.floor(s / self.length_m)
        s_in = s - lap * self.length_m
        i = np.maximum(self._s0.searchsorted(s_in, side="right") - 1, 0)  # <= n - 1; -1 only below 0
        return i, s_in - self._s0[i], lap

    def sample(self, s) -> PathSample:
        """Position, continuous heading and curvature at arc lengths ``s`` (any real values)."""
        if not self.closed:
            s = np.asarray(s, dtype=float)
            inside = np.clip(s, 0.0, self.length_m)
            i, ds, _ = self._locate(np.minimum(inside, np.nextafter(self.length_m, 0.0)))
            ds = ds + (inside - np.minimum(inside, np.nextafter(self.length_m, 0.0)))
            x, y, psi = _advance(self._x0[i], self._y0[i], self._psi0[i], self._kappa[i], ds)
            beyond = s - inside
            kappa = np.where(beyond != 0.0, 0.0, self._kappa[i])
            return PathSample(x + beyond * np.cos(psi), y + beyond * np.sin(psi), psi, kappa)
        i, ds, lap = self._locate(s)
        kappa = self._kappa[i]
        x, y, psi = _advance(self._x0[i], self._y0[i], self._psi0[i], kappa, ds)
        return PathSample(x, y, psi + 2 * np.pi * self.turns * lap if self.turns else psi, kappa)

    def max_abs_curvature(self, s0: float, s1: float) -> float:
        """max |curvature| over the arc lengths [s0, s1] (s1 >= s0): the segments' own constants, so
        a window of any length costs a few index look-ups. An open path is straight beyond its ends."""
        if not self.closed:
            if s1 < 0.0 or s0 > self.length_m:
                return 0.0
            s0, s1 = max(s0, 0.0), min(s1, np.nextafter(self.length_m, 0.0))
        elif s1 - s0 >= self.length_m:
            return max(self._abs_kappa)
        lap0, lap1 = s0 // self.length_m, s1 // self.length_m
        i0 = bisect.bisect_right(self._starts, s0 - lap0 * self.length_m) - 1
        i1 = bisect.bisect_right(self._starts, s1 - lap1 * self.length_m) - 1
        k = self._abs_kappa
        if lap1 > lap0:  # the window wraps past the end of a closed path
            return max(max(k[i0:]), max(k[: i1 + 1]))
        return max(k[i0 : i1 + 1])

    def project(self, x, y, s_guess, window_m: float = 25.0):
        """Arc length and signed lateral offset (left > 0) of points: s = argmin |p - p(s)| over
        s in ``s_guess +- window_m``, lat = (p - p(s)) . (-sin psi(s), cos psi(s)).

        Closed form on each segment the window touches: a straight's clamped orthogonal projection,
        an arc's angle of the point about its centre clamped to the arc. The window keeps a loop from
        snapping to the far side of the track; an open path's straight extensions take part.
        """
        x, y, s_guess = np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(s_guess, dtype=float)
        if x.shape == y.shape and not s_guess.shape:  # the simulation's case: one window for all points
            shape, z = x.shape, (x + 1j * y).reshape(1, -1)
            lo, hi = float(s_guess) - window_m, float(s_guess) + window_m
            pc, s_start = self._window_pieces(lo, hi, z.shape[1])
        else:  # a window per point; the pieces are those of the windows' union
            shape = np.broadcast_shapes(x.shape, y.shape, s_guess.shape)
            z = np.broadcast_to(x + 1j * y, shape).reshape(1, -1)
            guess = np.broadcast_to(s_guess, shape).reshape(1, -1)
            lo, hi = guess - window_m, guess + window_m
            pc, s_start = self._window_pieces(float(lo.min()), float(hi.max()), z.shape[1])
        # all below on (pieces, points) arrays: the window's constants come repeated per point, as
        # numpy's broadcasting costs more than the arithmetic on arrays this small
        u_lo = np.maximum(lo - s_start, pc.u_min)
        u_hi = np.minimum(hi - s_start, pc.u_max)
        w = (z - pc.z0) * pc.heading_conj  # the point in each piece's start frame: along + 1j * normal
        along = w.real
        # an arc: u = (angle of the point about its centre, from the start) / kappa; a straight: along
        u = np.arctan2(pc.kappa * along, 1.0 - pc.kappa * w.imag) / pc.kappa_safe + pc.straight * along
        # the turn of the circle centred on the clamped range: outside it, the nearer end is the clamp
        u = np.minimum(np.maximum(u - pc.turn_m * np.rint((u - 0.5 * (u_lo + u_hi)) * pc.turns_per_m), u_lo), u_hi)
        half_angle = pc.kappa_half * u
        half_turn = np.exp(1j * half_angle)
        # p(u) - p(0) = 2 e^(i kappa u / 2) sin(kappa u / 2) / kappa (no cancellation for small kappa
        # u), u on a straight
        off = w - (half_turn * (np.sin(half_angle) / pc.kappa_half_safe) + pc.straight * u)
        dist = np.abs(off)
        if s_guess.shape:
            dist[u_lo > u_hi] = np.inf  # pieces outside a point's own window
        best = dist.argmin(axis=0) * dist.shape[1] + pc.points  # flat indices
        s = np.take(s_start + u, best)
        lat = np.take(off * half_turn.conjugate() ** 2, best).imag  # the offset in the frame at s
        return s.reshape(shape), lat.reshape(shape)

    def _window_pieces(self, lo: float, hi: float, n_points: int) -> tuple[_Window, np.ndarray]:
        """The pieces that touch the arc lengths [lo, hi], their constants repeated for ``n_points``
        points, and their start arc lengths."""
        starts = self._piece_starts
        if not self.closed:
            first, last = max(bisect.bisect_right(starts, lo) - 1, 0), max(bisect.bisect_right(starts, hi) - 1, 0)
            lap_m = 0.0
        else:
            # pieces numbered on from lo's lap: piece j is segment j mod n of lap j // n
            n, lap_m = len(starts), lo // self.length_m * self.length_m
            first = bisect.bisect_right(starts, lo - lap_m) - 1
            laps, rest = divmod(hi - lap_m, self.length_m)
            last = int(laps) * n + bisect.bisect_right(starts, rest) - 1
        key = (first, last, n_points)
        window = self._windows.get(key)
        if window is None:  # a lap meets a few windows: built once each
            window = self._windows[key] = _window(self._pieces, first, last, self.length_m, n_points)
        return window, window.s_start + lap_m


class _Pieces(NamedTuple):
    """Constant-curvature pieces: start arc length, position x + 1j y and e^(-1j psi) of the start
    heading, curvature, and the range of the arc length u from the start."""

    s_start: np.ndarray
    z0: np.ndarray
    heading_conj: np.ndarray
    kappa: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray


class _Window(NamedTuple):
    """The pieces a projection window touches, one row each, with the constants of the closed form
    repeated for each point (column)."""

    s_start: np.ndarray
    z0: np.ndarray
    heading_conj: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    straight: np.ndarray  # 1.0 on straights, 0.0 on arcs
    kappa: np.ndarray
    kappa_safe: np.ndarray  # kappa, 1 on straights
    kappa_half: np.ndarray
    kappa_half_safe: np.ndarray  # kappa / 2, 1 on straights
    turn_m: np.ndarray  # an arc's full circle 2 pi / |kappa|, 0 on straights
    turns_per_m: np.ndarray
    points: np.ndarray  # 0, 1, ... per point


def _pieces(path: ReferencePath) -> _Pieces:
    """One lap's pieces of ``path``; an open path's add its straight extensions before and after."""
    s_start, x, y, psi = path._s0, path._x0, path._y0, path._psi0
    kappa, u_min, u_max = path._kappa, np.zeros_like(path._len), path._len
    if not path.closed:
        (xs, ys, ps), (xe, ye, pe) = path.start_pose, path.end_pose
        s_start = np.concatenate([[0.0], s_start, [path.length_m]])
        x, y, psi = np.concatenate([[xs], x, [xe]]), np.concatenate([[ys], y, [ye]]), np.concatenate([[ps], psi, [pe]])
        kappa = np.concatenate([[0.0], kappa, [0.0]])
        u_min = np.concatenate([[-np.inf], u_min, [0.0]])
        u_max = np.concatenate([[0.0], u_max, [np.inf]])
    return _Pieces(s_start, x + 1j * y, np.exp(-1j * psi), kappa, u_min, u_max)


def _window(pieces: _Pieces, first: int, last: int, period_m: float, n_points: int) -> _Window:
    """Pieces ``first..last`` (piece j is piece j mod n of the period j // n) for ``n_points`` points."""
    j = np.arange(first, last + 1)
    period, i = np.divmod(j, len(pieces.s_start))
    kappa = pieces.kappa[i]
    arc = kappa != 0.0
    k_abs = np.abs(kappa)
    columns = (pieces.s_start[i] + period_m * period, pieces.z0[i], pieces.heading_conj[i], pieces.u_min[i],
               pieces.u_max[i], np.where(arc, 0.0, 1.0), kappa, np.where(arc, kappa, 1.0), 0.5 * kappa,
               np.where(arc, 0.5 * kappa, 1.0), np.divide(2 * np.pi, k_abs, out=np.zeros_like(k_abs), where=arc),
               k_abs / (2 * np.pi))
    return _Window(*(np.repeat(c.reshape(-1, 1), n_points, axis=1) for c in columns), np.arange(n_points))


def _advance(x, y, psi, kappa, ds):
    """Pose after driving ``ds`` along a constant-curvature arc (straight if kappa == 0)."""
    dpsi = np.multiply(kappa, ds)
    half = np.asarray(dpsi / 2)
    straight = np.abs(dpsi) < 1e-9
    # chord form: exact for arcs, the limit for straights
    sinc = np.sin(half, where=~straight, out=np.ones_like(half))
    np.divide(sinc, half, where=~straight, out=sinc)
    chord = ds * sinc
    mid = psi + half
    return x + chord * np.cos(mid), y + chord * np.sin(mid), psi + dpsi


KMH = 1 / 3.6  # m/s per km/h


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
        # np.clip's checks of its integer bounds cost more than the look-up itself
        i = np.minimum(np.maximum(np.searchsorted(self.s_m, s_in, side="right") - 1, 0), len(self.s_m) - 1)
        return self.v_limit_mps[i]

    def lap_time_s(self) -> float:
        """Nominal lap time: the time to drive the loop exactly at v_des."""
        v_mid = 0.5 * (self.v_mps[1:] + self.v_mps[:-1])
        return float(np.sum(np.diff(self.s_m) / v_mid))


def plan_speed(path: ReferencePath, limits_from_m, limits_kmh, accel_mps2: float, decel_mps2: float,
               lat_accel_max_mps2: float, ds_m: float = 0.5) -> SpeedPlan:
    """v_des along ``path``: each limit from its start on (``limits_from_m`` increasing from 0),
    reached with ``accel_mps2`` and left with ``decel_mps2``, capped to ``lat_accel_max_mps2`` in
    curves; consistent over the lap's end."""
    n = int(np.ceil(path.length_m / ds_m))
    s = np.linspace(0.0, path.length_m, n + 1)
    starts, kmh = np.asarray(limits_from_m, dtype=float), np.asarray(limits_kmh, dtype=float)
    v_lim = kmh[np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(kmh) - 1)] * KMH
    kappa = np.abs(path.sample(s).kappa)
    v = np.minimum(v_lim, np.sqrt(lat_accel_max_mps2 / np.maximum(kappa, 1e-9)))
    h = np.diff(s)
    # two laps of forward (acceleration) and backward (deceleration) passes make the loop consistent
    for _ in range(2):
        for i in range(1, n + 1):
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel_mps2 * h[i - 1]))
        v[0] = min(v[0], v[-1])
        for i in range(n - 1, -1, -1):
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * decel_mps2 * h[i]))
        v[-1] = min(v[-1], v[0])
    return SpeedPlan(s, v, v_lim, path.length_m)
