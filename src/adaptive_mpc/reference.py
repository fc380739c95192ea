"""Arc-length parametrized reference paths made of straights and circular arcs.

A path p(s) = (x(s), y(s)), heading psi(s) (continuous, not wrapped) and curvature kappa(s),
for s in [0, length). A closed path extends periodically: p(s + L) = p(s), psi(s + L) = psi(s) +
2 pi * turns, so an MPC horizon may run past the finish line. An open path (a lane, a parking
manoeuvre) extends straight along its end tangents instead, so a horizon may run past its end.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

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
        """Arc length and signed lateral offset (left > 0) of points near ``s_guess``.

        Newton iterations on the tangency condition, started at ``s_guess`` and kept inside
        ``s_guess +- window_m`` so a loop never snaps to the far side of the track.
        """
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        s = np.asarray(s_guess, dtype=float) + np.zeros_like(x)
        lo, hi = s - window_m, s + window_m
        for it in range(6):
            ps = self.sample(s)
            dx, dy = x - ps.x, y - ps.y
            c, sn = np.cos(ps.psi), np.sin(ps.psi)
            along = dx * c + dy * sn
            lat = -dx * sn + dy * c
            if it == 5 or np.all(np.abs(along) < 1e-9):
                break
            # d/ds of the tangential distance is -(1 - kappa * lat)
            s = np.minimum(np.maximum(s + along / np.maximum(1.0 - ps.kappa * lat, 0.1), lo), hi)
        return s, lat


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
