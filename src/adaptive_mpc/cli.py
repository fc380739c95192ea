"""Command-line interface: parses, calls the library, prints (results on stdout, progress on stderr)."""

from __future__ import annotations

import json
import math
import time
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from adaptive_mpc.control.mpfc import SOLVERS
from adaptive_mpc.control.weights import ThetaError, theta_to_weights, validate_theta
from adaptive_mpc.scenario import ScenarioError, load_scenario

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)
out = Console()
err = Console(stderr=True)


@app.callback()
def _main() -> None:
    """Tune and schedule the cost weights of a path-following MPC for automated vehicles."""


def _fail(message: str) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code=2)


def parse_theta(text: str) -> np.ndarray:
    """'t1,t2,t3,t4,t5' -> validated theta."""
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise ThetaError(f"--theta must be 5 comma-separated numbers, got {text!r}") from None
    return validate_theta(values)


def _json_float(x: float) -> float | None:
    return None if not math.isfinite(x) else x


@app.command()
def simulate(
    scenario: Annotated[str, typer.Option(help="scenario name (scenarios/NAME.toml) or path to a .toml file")] = "urban",
    theta: Annotated[str | None, typer.Option(help="five exponents t1,...,t5 in [-3, 4]; default: the scenario's")] = None,
    solver: Annotated[str | None, typer.Option(help=f"MPC solver: {', '.join(SOLVERS)}; default: the scenario's")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show a progress bar on stderr")] = True,
) -> None:
    """Drive one closed-loop run with the weights of theta and report objectives and crash flag."""
    from adaptive_mpc.sim.evaluate import UrbanSimulation, result_of

    try:
        sc, _ = load_scenario(scenario)
        th = parse_theta(theta) if theta is not None else validate_theta(sc.controller.default_theta)
        if solver is not None and solver not in SOLVERS:
            raise ValueError(f"--solver {solver!r} is not one of {', '.join(SOLVERS)}")
    except (ScenarioError, ThetaError, ValueError) as exc:
        _fail(str(exc))
    sim = UrbanSimulation(sc, solver=solver)
    lap_s = sim.world.speed.lap_time_s()
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                  TimeElapsedColumn(), console=err, transient=True, disable=not progress) as bar:
        task = bar.add_task(f"{sc.id} lap", total=lap_s, sim_t=0.0)

        def hook(k: int, t: float, _mpfc) -> None:
            if k % 10 == 0:
                bar.update(task, completed=min(t, lap_s), sim_t=t)

        outcome = sim.run(th, on_mpc_step=hook)
    res = result_of(th, outcome, time.perf_counter() - t0)
    summary = {
        "scenario": sc.id,
        "theta": list(res.theta),
        "feasible": res.feasible,
        "reason": res.reason,
        "objectives": res.to_dict()["objectives"],
        "steps": res.steps,
        "wall_time_s": res.wall_time_s,
        "solve_time_ms": {"median": _json_float(res.solve_time_ms_median), "p99": _json_float(res.solve_time_ms_p99)},
        "solver": sim.config.solver,
        "detail": res.detail,
    }
    if as_json:
        print(json.dumps(summary))
        return
    table = Table(title=f"simulate {sc.id}", show_header=False)
    table.add_row("theta", ", ".join(f"{t:g}" for t in res.theta))
    w = theta_to_weights(th)
    table.add_row("weights", ", ".join(f"{k}={v:.3g}" for k, v in w.as_dict().items()))
    table.add_row("feasible", "[green]yes[/]" if res.feasible else f"[red]no[/] ({res.reason}: {res.detail})")
    if res.feasible:
        for name, unit, val in zip(("J1 speed RMS", "J2 lateral RMS", "J3 accel RMS"), ("m/s", "m", "m/s²"),
                                   res.objectives):
            table.add_row(name, f"{val:.4f} {unit}")
    table.add_row("steps", f"{res.steps} ({res.steps * sc.simulation.plant_dt_s:.1f} s driven)")
    table.add_row("wall time", f"{res.wall_time_s:.2f} s")
    table.add_row("MPC solve", f"median {res.solve_time_ms_median:.2f} ms, p99 {res.solve_time_ms_p99:.2f} ms "
                  f"({sim.config.solver})")
    out.print(table)


if __name__ == "__main__":
    app()
