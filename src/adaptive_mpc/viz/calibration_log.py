"""rerun recording of a calibration: every evaluation in objective space, the front, the cost.

Timelines: ``evaluation`` (finished evaluations so far) and ``iteration``. Entity paths:

    objectives/feasible     one 3-D point per feasible evaluation, in objectives normalized by the
                            scenario's ideal and reference point (the hypervolume's unit cube),
                            coloured by progress through the budget (viridis: early dark, late
                            yellow), labelled with theta and J1-J3 in their units
    objectives/crashed      one point per crashed evaluation; crashed runs have no objective values
                            (the paper's NaN), so they sit at the reference point (1, 1, 1), in red,
                            labelled with their reason
    objectives/pareto       the Pareto front after each iteration
    objectives/reference    the unit cube between ideal and reference point
    metrics/*               hypervolume, batch size, overhead share, crashes, steps used per iteration
    events                  one line per iteration
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from matplotlib import colormaps

from adaptive_mpc.sim.objectives import N_OBJECTIVES
from adaptive_mpc.tuning.indicators import normalize_objectives

CRASH_COLOUR = (230, 40, 40)
FRONT_COLOUR = (255, 255, 255)


def calibration_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="objectives", name="objective space (J1, J2, J3)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics/hypervolume", name="hypervolume"),
                rrb.TimeSeriesView(origin="metrics/batch_size", name="batch size"),
                rrb.TimeSeriesView(origin="metrics/overhead_share", name="overhead share"),
                rrb.TextLogView(origin="events", name="iterations"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="evaluation"),
        collapse_panels=True,
    )


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    corners = np.array([[hi[i] if (c >> i) & 1 else lo[i] for i in range(3)] for c in range(8)])
    return [corners[[a, b]] for a in range(8) for b in range(a + 1, 8) if (a ^ b).bit_count() == 1]


class CalibrationRecorder:
    """A ``CalibrationObserver`` that logs into a rerun stream as the calibration runs."""

    def __init__(self, rec: rr.RecordingStream, ideal, reference, budget_evals: int | None,
                 budget_steps: int | None, title: str):
        self.rec = rec
        self.ideal, self.reference = np.asarray(ideal, dtype=float), np.asarray(reference, dtype=float)
        self.budget_evals, self.budget_steps = budget_evals, budget_steps
        self._viridis = colormaps["viridis"]
        rec.log("objectives/reference", rr.LineStrips3D(_box_edges(np.zeros(3), np.ones(3)),
                                                        colors=[(120, 120, 120)], radii=[0.003]), static=True)
        rec.log("objectives", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("events", rr.TextLog(f"calibration: {title}"), static=True)
        self.evaluations = 0

    def normalize(self, y) -> np.ndarray:
        return normalize_objectives(y, self.ideal, self.reference)

    def _progress_fraction(self, cost) -> float:
        if self.budget_evals:
            return min(1.0, cost.evaluations / self.budget_evals)
        return min(1.0, cost.steps_used / self.budget_steps) if self.budget_steps else 0.0

    def _at(self, k: int | None = None) -> None:
        self.rec.set_time("evaluation", sequence=self.evaluations)
        if k is not None:
            self.rec.set_time("iteration", sequence=k)

    def evaluation(self, row, cost) -> None:
        self.evaluations += 1
        self._at(row.iteration)
        res = row.result
        label = f"it {row.iteration} #{row.batch_index}: θ = ({', '.join(f'{v:.2f}' for v in row.theta)})"
        if res.feasible:
            colour = (np.array(self._viridis(self._progress_fraction(cost))[:3]) * 255).astype(np.uint8)
            label += " J = (" + ", ".join(f"{j:.4g}" for j in res.objectives) + ")"
            self.rec.log("objectives/feasible", rr.Points3D([self.normalize(res.objectives)], colors=[colour],
                                                           radii=[0.01], labels=[label], show_labels=False))
        else:
            self.rec.log("objectives/crashed", rr.Points3D([np.ones(3)], colors=[CRASH_COLOUR], radii=[0.012],
                                                          labels=[f"{label} crashed: {res.reason}"],
                                                          show_labels=False))

    def iteration(self, k: int, progress: dict, front: np.ndarray) -> None:
        self._at(k)
        rec = self.rec
        rec.log("objectives/pareto", rr.Points3D(self.normalize(front.reshape(-1, N_OBJECTIVES)), colors=[FRONT_COLOUR],
                                                 radii=[0.014]))
        for name, value in (("hypervolume", progress["hypervolume"]), ("batch_size", progress["batch_size"]),
                            ("overhead_share", progress["overhead_share"]), ("crashes", progress["crashes"]),
                            ("steps_used", progress["steps_used"])):
            rec.log(f"metrics/{name}", rr.Scalars(float(value)))
        rec.log("events", rr.TextLog(
            f"iteration {k}: {progress['evaluations']} evaluations, {progress['crashes']} crashed, "
            f"HV {progress['hypervolume']:.4f}, batch {progress['batch_size']}, "
            f"overhead {progress['overhead_share']:.1%}, front {len(front)}"))
