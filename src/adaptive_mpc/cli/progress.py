"""Progress on stderr: a bar over simulated time for runs, over a budget with a status for
calibrations and benchmarks."""

from __future__ import annotations

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from adaptive_mpc.cli.present import err


def sim_time_bar(enabled: bool, transient: bool) -> Progress:
    """Bars whose tasks advance with a run's simulated time (field ``sim_t``)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                    TimeElapsedColumn(), console=err, transient=transient, disable=not enabled)


def status_bar(enabled: bool) -> Progress:
    """A bar over a budget with a line of status (field ``status``)."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"),
                    TimeElapsedColumn(), console=err, transient=False, disable=not enabled)


def sim_time_hook(bar: Progress, task, total_s: float):
    """A closed-loop hook that moves ``task`` every tenth MPC step."""
    def hook(ctx) -> None:
        if ctx.k % 10 == 0:
            bar.update(task, completed=min(ctx.t_s, total_s), sim_t=ctx.t_s)

    return hook
