"""``adaptive-mpc refine``: a table's schedule chosen in closed loop."""


from typing import Annotated

import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import PolicyOption
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import status_bar
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.schedule.refine import MIN_CANDIDATES, RUNS_PER_STEP
from adaptive_mpc.schedule.validate import HELD_OUT_FIRST_SEED


def refine(
    table: Annotated[str, typer.Argument(help="the Pareto table (.json) to refine, rewritten in place unless --out")],
    policy: PolicyOption = None,
    scenario: Annotated[str | None, typer.Option(help="the scenario the table was calibrated on, a name or a .toml "
                                                      "path (default: the table's scenario)")] = None,
    seeds: Annotated[str | None, typer.Option(help="training episode seeds, e.g. 0-9 (default: the table's "
                                                   "re-evaluation or calibration episodes); seeds from "
                                                   f"{HELD_OUT_FIRST_SEED} on are held out for validate")] = None,
    candidates: Annotated[int | None, typer.Option(help="rows tried per situation, the best by pessimistic "
                                                       f"achievement (default: {RUNS_PER_STEP} / episodes, at least "
                                                       f"{MIN_CANDIDATES})", min=1, max=1000)] = None,
    workers: Annotated[int | None, typer.Option(help="runs in parallel (default: one per core)", min=1)] = None,
    cache: Annotated[str | None, typer.Option(help="SQLite cache of finished runs; a rerun resumes from it "
                                                   "(default: the table's calibration archive)")] = None,
    out: Annotated[str | None, typer.Option(help="write the refined table here instead")] = None,
    perturb: Annotated[str | None, typer.Option("--perturb", help="refine on a perturbed car (default: the one the "
                                                                   "table was calibrated on)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Refine a table's schedule in closed loop.

    Each situation's row is chosen by scheduled runs on training episodes and stored in the table
    for the policy's preferences."""
    import os

    from adaptive_mpc.schedule import validate as val
    from adaptive_mpc.schedule.refine import RefineSettings

    try:
        settings = RefineSettings(table, policy, scenario, None if seeds is None else val.parse_seeds(seeds),
                                  candidates, workers=workers or os.cpu_count() or 1, cache=cache, perturb=perturb)
        result = refine_with_progress(settings, out, progress)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if result is None:
        raise typer.Exit(code=130)
    d = result.to_dict() | {"table": str(out or table)}
    if as_json:
        present.print_json(d)
    else:
        present.refinement(d)


def refine_with_progress(settings, out: str | None, progress: bool):
    """A refinement with a progress bar; None when stopped by Ctrl-C (the finished runs are cached)."""
    from adaptive_mpc.schedule.refine import refine_table

    with status_bar(progress) as bar:
        task = bar.add_task("refine schedule", total=None, status="")

        def on_done(done: int, total: int, stage: str) -> None:
            bar.update(task, completed=done, total=total, status=f"{stage}: {done}/{total} runs")

        try:
            return refine_table(settings, out, on_done)
        except KeyboardInterrupt:
            present.note("stopped: the finished runs are cached; the same command resumes from them")
            return None
