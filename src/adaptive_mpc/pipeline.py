"""Work that spans calibration and scheduling: a calibrated table's refinement in closed loop.

``tuning`` calibrates and ``schedule`` refines, and neither imports the other (DESIGN.md, floors);
what chains them lives here, above both and below the CLI and the viewers.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.schedule.refine import RefineSettings, refine_table
from adaptive_mpc.schedule.table import load_table
from adaptive_mpc.sim.registry import has_world
from adaptive_mpc.tuning.calibrate import CalibrationSettings, CalibrationSummary


@dataclass(frozen=True)
class RefineStage:
    """What became of a calibration's refinement stage.

    ``status``: ``"refined"`` (``refinement`` holds its summary and the table's path), ``"skipped"``
    (``note`` says why; the table keeps live selection) or ``"stopped"`` (by Ctrl-C; the finished
    runs are cached and ``note`` says how to resume).
    """

    status: str
    note: str = ""
    refinement: dict | None = None


def refines(scenario, summary: CalibrationSummary, refine: bool = True) -> bool:
    """Whether a calibration goes on to refine its table: asked to, not stopped, a driving scenario.

    Args:
        scenario: the calibrated scenario (``Calibration.scenario``, as loaded when it started).
        summary: what ``Calibration.run`` returned.
        refine: whether the user asked for the stage (``--refine/--no-refine``).

    Returns:
        True where ``refine_after_calibration`` should run.
    """
    return refine and not summary.stopped and has_world(scenario)


def refine_after_calibration(settings: CalibrationSettings, table_path: str,
                             on_done: Callable[[int, int, str], None] | None = None) -> RefineStage:
    """Refine the table a calibration wrote, on its training episodes, with its workers and car.

    Args:
        settings: the calibration's settings (scenario, backend and workers, perturbation).
        table_path: the table the calibration wrote (rewritten in place with its schedule).
        on_done: ``on_done(done, total, stage)`` after each closed-loop run.

    Returns:
        The stage's outcome; a table without rows or with nothing to refine is skipped with a note,
        a Ctrl-C stops the stage (its finished runs stay cached).
    """
    if not load_table(table_path).rows:
        return RefineStage("skipped", "no row to refine: the table keeps live selection")
    workers = 1 if settings.backend == "serial" else settings.workers or os.cpu_count() or 1
    refine_settings = RefineSettings(table_path, scenario=settings.scenario, workers=workers, perturb=settings.perturb)
    try:
        result = refine_table(refine_settings, None, on_done)
    except AdaptiveMPCError as exc:  # e.g. every schedule crashed, or the scenario file was edited meanwhile
        return RefineStage("skipped", f"refinement skipped: {exc}")
    except KeyboardInterrupt:
        return RefineStage("stopped", "the table is written without a refined schedule; the same command with "
                                      "--resume refines it")
    return RefineStage("refined", refinement=result.to_dict() | {"table": table_path})
