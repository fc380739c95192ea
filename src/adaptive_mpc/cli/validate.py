"""``adaptive-mpc validate``: the schedule against fixed rows on held-out seeds."""


import warnings
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import (
    VAL,
    AllowStaleOption,
    LiveSelectionOption,
    MissionOption,
    PerturbOption,
    PolicyOption,
    TablesOption,
    caught_messages,
)
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import status_bar
from adaptive_mpc.cli.report import written_report
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.schedule.validate import HELD_OUT_FIRST_SEED


def validate(
    mission: MissionOption = VAL.mission,
    tables: TablesOption = None,
    policy: PolicyOption = None,
    seeds: Annotated[str | None, typer.Option(help="held-out episode seeds, e.g. 1000-1009 or 1000,1004 (default: "
                                                   f"the first --episodes seeds from {HELD_OUT_FIRST_SEED} on which "
                                                   "every leg can start); a table's calibration episodes are "
                                                   "refused")] = None,
    episodes: Annotated[int, typer.Option(help="held-out seeds to draw without --seeds", min=1,
                                          max=1000)] = VAL.episodes,
    sensitivity: Annotated[bool, typer.Option(help="also schedule at every tolerance, dwell and ramp of the "
                                                   "sensitivity grid")] = VAL.sensitivity,
    workers: Annotated[int | None, typer.Option(help="runs in parallel (default: one per core)", min=1)] = None,
    cache: Annotated[str | None, typer.Option(help="SQLite cache of finished runs; a rerun resumes from it "
                                                   "(default: <out>/runs.sqlite)")] = None,
    out: Annotated[str | None, typer.Option(help="directory of the report: report.md, report.json, gains.png "
                                                 "(default: runs/validate-<mission>)")] = None,
    allow_stale: AllowStaleOption = VAL.allow_stale,
    live_selection: LiveSelectionOption = not VAL.refined,
    perturb: PerturbOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as one JSON object")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Validate the schedule on held-out episodes.

    The mission scheduled is compared with every row of each leg's table held fixed: the gain with
    a bootstrap interval, per leg beside the gain its table predicts, and its sensitivity to the
    scheduler's settings."""
    import os

    from adaptive_mpc.schedule import validate as val
    from adaptive_mpc.viz.validate_report import markdown, write_report

    try:
        settings = val.ValidateSettings(mission, tables, policy, None if seeds is None else val.parse_seeds(seeds),
                                        episodes, workers or os.cpu_count() or 1, cache, sensitivity, allow_stale,
                                        refined=not live_selection, perturb=perturb)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            planned = val.plan(settings)
        for text in caught_messages(caught):
            present.warn(text)
        out_dir = Path(out) if out is not None else val.default_out(planned)
        with val.open_cache(planned, out_dir) as store:  # a file that is no cache is refused before any bar
            with status_bar(progress) as bar:
                task = bar.add_task(f"validate {planned.mission.name}", total=len(planned.tasks), status="")

                def on_done(done: int, total: int) -> None:
                    bar.update(task, completed=done, status=f"{done}/{total} runs, seeds {len(planned.seeds)}")

                try:
                    report = val.validate(planned, store, on_done)
                except KeyboardInterrupt:
                    report = None
        if report is None:
            present.note(f"stopped: the finished runs are cached in {escape(str(store.path))}; the same "
                         "command resumes from them")
            raise typer.Exit(code=130)
        written = write_report(report, out_dir)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    written_report(report, written, markdown(report), "report and figure", out_dir, as_json)
