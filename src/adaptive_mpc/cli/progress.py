"""Progress on stderr: a bar over simulated time for runs, over a budget with a status for
calibrations and benchmarks. Off a terminal (``2>log``, a CI job) the bars become a plain line per
task every ``LINE_INTERVAL_S`` seconds and when a task completes, so long work is never silent."""

from __future__ import annotations

import time

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from adaptive_mpc.cli.present import err

LINE_INTERVAL_S = 10.0


class _Progress(Progress):
    """A rich ``Progress`` that writes plain lines where stderr is not a terminal."""

    def __init__(self, *columns, enabled: bool, unit: str, **kwargs):
        self._lines = enabled and not err.is_terminal
        super().__init__(*columns, console=err, disable=not enabled or self._lines, **kwargs)
        self._unit, self._last = unit, {}
        self._t0 = time.monotonic()

    def update(self, task_id, **kwargs) -> None:
        super().update(task_id, **kwargs)
        if self._lines:
            self._line(task_id)

    def advance(self, task_id, advance: float = 1) -> None:
        super().advance(task_id, advance)
        if self._lines:
            self._line(task_id)

    def stop(self) -> None:
        super().stop()
        if self._lines:  # where each task stands at the end
            for task_id in list(self._tasks):
                if not self._last.get(task_id, (0, False))[1]:
                    self._line(task_id, final=True)

    def _line(self, task_id, final: bool = False) -> None:
        with self._lock:
            task = self._tasks[task_id]
            now = time.monotonic()
            done = final or (task.total is not None and task.completed >= task.total)
            last = self._last.get(task_id)
            if last is not None and (last[1] or (not done and now - last[0] < LINE_INTERVAL_S)):
                return
            self._last[task_id] = (now, done)
            fmt = ".1f" if self._unit == "s simulated" else "g"
            total = f"/{task.total:{fmt}}" if task.total is not None else ""
            share = f" ({task.completed / task.total:.0%})" if task.total else ""
            status = task.fields.get("status")
            extra = f", {status}" if status else ""
            elapsed = now - self._t0
        err.print(f"{task.description}: {task.completed:{fmt}}{total} {self._unit}{share}{extra} "
                  f"[{int(elapsed // 60)} min {elapsed % 60:.0f} s]", markup=False, highlight=False)


def sim_time_bar(enabled: bool, transient: bool) -> Progress:
    """Bars whose tasks advance with a run's simulated time (field ``sim_t``)."""
    return _Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                     TimeElapsedColumn(), enabled=enabled, unit="s simulated", transient=transient)


def status_bar(enabled: bool) -> Progress:
    """A bar over a budget with a line of status (field ``status``)."""
    return _Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"),
                     TimeElapsedColumn(), enabled=enabled, unit="done", transient=False)


def sim_time_hook(bar: Progress, task, total_s: float):
    """A closed-loop hook that moves ``task`` every tenth MPC step."""
    def hook(ctx) -> None:
        if ctx.k % 10 == 0:
            bar.update(task, completed=min(ctx.t_s, total_s), sim_t=ctx.t_s)

    return hook
