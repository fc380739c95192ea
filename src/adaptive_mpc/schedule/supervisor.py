"""The runtime supervisor: watches the controller every step and calls for the world's safe row.

Checked at every MPC step, before the scheduler decides (``Supervisor.check``), in this order:

==========================  ==============================================  ========
anomaly                     rule                                            severity
==========================  ==============================================  ========
non-finite state            the measured state holds NaN or inf             severe
non-finite solution         the previous MPC solution holds NaN or inf      severe
solver failures             ``max_failures`` failed solves in a row         severe
lateral error               |e_lat| > ``severe_share`` x the crash limit,   severe
                            or > ``warn_share`` x it and growing by more
                            than ``drift_m`` since the step before
                            |e_lat| > ``warn_share`` x the crash limit      mild
plan leaves the lane        the previous plan's predicted |e_lat| exceeds   severe
                            ``severe_share`` x the crash limit within the
                            horizon
frozen localization         the measured (x, y, psi, v) identical to the    mild
                            previous step's while the car moves
prediction gap              within ``after_switch_s`` of a switch, the      mild
                            measured lateral error differs from the one the
                            previous plan predicted for now by > ``gap_m``
==========================  ==============================================  ========

On an anomaly the scheduler reverts to the table's safe row (``safe_row``): at once for a severe
one, ramped for a mild one, and holds it for ``hold_s`` after the last anomaly; then the situation's
own row again, through the normal switch. The supervisor never raises: a check that cannot be made
(no path, no previous solution) is skipped.

The safe row is the table's ``safe_row`` (the robustness step of the refinement: the best
worst-case margin under the standard perturbations among the rows that never crashed under any),
and for a table without it the row with the smallest whole-run lateral error (J2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.schedule.table import ParetoTable
from adaptive_mpc.sim.world import StepContext

WARN_SHARE = 0.6
SEVERE_SHARE = 0.85
MAX_FAILURES = 2
GAP_M = 0.5
AFTER_SWITCH_S = 3.0
HOLD_S = 3.0
MOVING_MPS = 0.5
DRIFT_M = 0.05  # per MPC step: 0.5 m/s towards the limit


@dataclass(frozen=True)
class Anomaly:
    reason: str
    severe: bool


def safe_row(table: ParetoTable) -> int:
    """The table's safe row (``ParetoTable.safe_row``: the best worst-case margin under the
    standard perturbations among the rows that never crashed under any), else the row with the
    smallest whole-run lateral error (J2; ties: the first)."""
    if table.safe_row is not None:
        return table.safe_row
    j2 = table.objective_names.index("J2") if "J2" in table.objective_names else 0
    name = table.objective_names[j2]
    return int(np.argmin([row.objectives[name] for row in table.rows]))


class Supervisor:
    """Per-step checks of the controller (see the module's docstring); one per scheduler."""

    def __init__(self, e_lat_max_m: float = 1.5, warn_share: float = WARN_SHARE, severe_share: float = SEVERE_SHARE,
                 max_failures: int = MAX_FAILURES, gap_m: float = GAP_M, after_switch_s: float = AFTER_SWITCH_S,
                 hold_s: float = HOLD_S):
        if not (e_lat_max_m > 0 and 0 < warn_share <= severe_share and max_failures >= 1 and gap_m > 0
                and hold_s >= 0):
            raise ValueError("supervisor limits must be positive, warn_share <= severe_share")
        self.e_lat_max_m, self.warn_share, self.severe_share = e_lat_max_m, warn_share, severe_share
        self.max_failures, self.gap_m, self.after_switch_s, self.hold_s = max_failures, gap_m, after_switch_s, hold_s
        self.reset()

    def reset(self) -> None:
        """Forget the previous steps (a new leg)."""
        self._failures = 0
        self._last_state: np.ndarray | None = None
        self._last_e: float | None = None

    def check(self, ctx: StepContext, since_switch_s: float) -> Anomaly | None:
        """The first anomaly at this step, or None."""
        state = None if ctx.state is None else np.asarray(ctx.state, dtype=float)
        prev = ctx.previous
        last, self._last_state = self._last_state, (None if state is None else state.copy())
        if state is not None and not np.all(np.isfinite(state)):
            return Anomaly("non-finite state", True)
        if ctx.e_lat_m is not None and not math.isfinite(ctx.e_lat_m):
            return Anomaly("non-finite lateral error", True)
        if prev is None and ctx.solve_ok is not None:  # a foreign controller's solve, as its stack reports it
            self._failures = 0 if ctx.solve_ok else self._failures + 1
            if self._failures >= self.max_failures:
                return Anomaly(f"{self._failures} failed MPC solves in a row", True)
        if prev is not None:
            self._failures = 0 if prev.success else self._failures + 1
            if not np.all(np.isfinite(prev.predicted_states)) or not np.all(np.isfinite(prev.u)):
                return Anomaly("non-finite MPC solution", True)
            if self._failures >= self.max_failures:
                return Anomaly(f"{self._failures} failed MPC solves in a row", True)
            planned = self._plan_lateral_error(ctx, prev.predicted_states)
            if planned is not None and abs(planned) > self.severe_share * self.e_lat_max_m:
                return Anomaly(f"the plan leaves the lane: {planned:+.2f} m predicted (limit "
                               f"{self.e_lat_max_m:g} m)", True)
        e_lat = ctx.e_lat_m if ctx.e_lat_m is not None else \
            (self._lateral_error(ctx, state[0], state[1]) if state is not None else None)
        last_e, self._last_e = self._last_e, e_lat
        if e_lat is not None:
            growing = last_e is not None and abs(e_lat) - abs(last_e) > DRIFT_M
            if abs(e_lat) > self.severe_share * self.e_lat_max_m:
                return Anomaly(f"lateral error {e_lat:+.2f} m (limit {self.e_lat_max_m:g} m)", True)
            if abs(e_lat) > self.warn_share * self.e_lat_max_m:
                return Anomaly(f"lateral error {e_lat:+.2f} m (limit {self.e_lat_max_m:g} m)"
                               + (", growing" if growing else ""), bool(growing))
        if last is not None and state is not None and abs(state[3]) > MOVING_MPS \
                and np.array_equal(last[:4], state[:4]):
            return Anomaly("localization frozen (the same pose and speed as the step before)", False)
        if prev is not None and e_lat is not None and since_switch_s <= self.after_switch_s \
                and len(prev.predicted_states) > 1:
            predicted = self._lateral_error(ctx, prev.predicted_states[1, 0], prev.predicted_states[1, 1])
            if predicted is not None and abs(e_lat - predicted) > self.gap_m:
                return Anomaly(f"lateral error {e_lat:+.2f} m, {predicted:+.2f} m predicted after the switch", False)
        return None

    @staticmethod
    def _plan_lateral_error(ctx: StepContext, predicted: np.ndarray) -> float | None:
        """The largest predicted lateral offset of a plan (rows x, y, psi, v, delta, a, s) from the
        reference at each point's own path parameter, signed, over the points on an open path's
        extent; None where it cannot be computed."""
        try:
            path = ctx.mpfc.path
            s = predicted[:, 6]
            inside = np.ones(len(s), dtype=bool) if path.closed else (s >= 0.0) & (s <= path.length_m)
            if not inside.any():  # an open path's plan beyond its end (a parking leg's last metres)
                return None
            p = path.sample(s[inside])
            e = -np.sin(p.psi) * (predicted[inside, 0] - p.x) + np.cos(p.psi) * (predicted[inside, 1] - p.y)
        except (AttributeError, IndexError, TypeError, ValueError):
            return None
        if not np.all(np.isfinite(e)):
            return None
        return float(e[int(np.argmax(np.abs(e)))])

    @staticmethod
    def _lateral_error(ctx: StepContext, x: float, y: float) -> float | None:
        """The signed lateral offset of (x, y) from the reference at the tracking point (left > 0)."""
        try:
            p = ctx.mpfc.path.sample(ctx.s_m)
            px, py, psi = float(np.asarray(p.x).ravel()[0]), float(np.asarray(p.y).ravel()[0]), \
                float(np.asarray(p.psi).ravel()[0])
        except (AttributeError, IndexError, TypeError, ValueError):  # no path in the project's terms: skipped
            return None
        e = -math.sin(psi) * (x - px) + math.cos(psi) * (y - py)
        return e if math.isfinite(e) else None
