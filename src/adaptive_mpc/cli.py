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
console = Console()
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
    seed: Annotated[int | None, typer.Option(help="highway/parking: episode seed [default: the scenario's]")] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar on stderr")] = True,
) -> None:
    """Drive one closed-loop run with the weights of theta and report objectives and crash flag."""
    from adaptive_mpc.sim.evaluate import make_simulation, result_of

    try:
        sc, _ = load_scenario(scenario)
        if sc.kind == "synthetic":
            raise ValueError(f"scenario {sc.id!r} is a synthetic test problem: it has no closed loop to simulate")
        th = parse_theta(theta) if theta is not None else validate_theta(sc.controller.default_theta)
        if solver is not None and solver not in SOLVERS:
            raise ValueError(f"--solver {solver!r} is not one of {', '.join(SOLVERS)}")
        if seed is not None and sc.kind == "urban":
            raise ValueError("--seed applies to the highway-env scenarios; the urban loop has no randomness")
    except (ScenarioError, ThetaError, ValueError) as exc:
        _fail(str(exc))
    sim = make_simulation(sc, solver=solver)
    if seed is not None:
        sim.seed = seed
    total_s = sim.duration_s
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[sim_t]:6.1f} s"),
                  TimeElapsedColumn(), console=err, transient=True, disable=not progress) as bar:
        task = bar.add_task(f"{sc.id} run", total=total_s, sim_t=0.0)

        def hook(k: int, t: float, _mpfc) -> None:
            if k % 10 == 0:
                bar.update(task, completed=min(t, total_s), sim_t=t)

        try:
            outcome = sim.run(th, on_mpc_step=hook)
        except RuntimeError as exc:  # e.g. no parking plan for this seed
            _fail(str(exc))
    res = result_of(th, outcome, time.perf_counter() - t0, sim.steps_per_record)
    summary = {
        "scenario": sc.id,
        "theta": list(res.theta),
        "feasible": res.feasible,
        "reason": res.reason,
        "objectives": res.to_dict()["objectives"],
        "steps": res.steps,
        "wall_time_s": res.wall_time_s,
        "solve_time_ms": {"median": _json_float(res.solve_time_ms_median), "p99": _json_float(res.solve_time_ms_p99)},
        "solver": sim.mpfc.config.solver,
        "detail": res.detail,
    }
    if sc.kind != "urban":
        summary["seed"] = sim.seed
        summary["sim_time_s"] = outcome.lap_time_s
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
    table.add_row("steps", f"{res.steps} ({outcome.lap_time_s:.1f} s driven)")
    table.add_row("wall time", f"{res.wall_time_s:.2f} s")
    table.add_row("MPC solve", f"median {res.solve_time_ms_median:.2f} ms, p99 {res.solve_time_ms_p99:.2f} ms "
                  f"({sim.mpfc.config.solver})")
    console.print(table)


@app.command()
def calibrate(
    scenario: Annotated[str, typer.Option(help="scenario name or path to a .toml file")] = "urban",
    optimizer: Annotated[str, typer.Option(help="Rand, Grid, NSGA-II, MOPSO, TSEMO-1-C, TSEMO-A-C, TSEMO-1-VDP, "
                                                "TSEMO-A-VDP, EIM-1-VDP or qLogNEHVI-A-VDP")] = "TSEMO-A-VDP",
    seed: Annotated[int, typer.Option(help="random seed of the optimizer")] = 0,
    budget_evals: Annotated[int | None, typer.Option(help="stop after this many evaluations [default: 200 "
                                                          "when no --budget-steps is given]")] = None,
    budget_steps: Annotated[int | None, typer.Option(help="stop after this many simulation steps, overhead "
                                                          "included (the paper's measure)")] = None,
    out: Annotated[str | None, typer.Option(help="Pareto table path [default: calibration/<scenario>.json]")] = None,
    archive: Annotated[str | None, typer.Option(help="SQLite archive [default: beside the table, .sqlite]")] = None,
    resume: Annotated[bool, typer.Option(help="continue the run stored in the archive")] = False,
    backend: Annotated[str, typer.Option(help="process (one worker per core), serial or ray")] = "process",
    workers: Annotated[int | None, typer.Option(help="number of workers [default: one per core]")] = None,
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray)")] = None,
    levels: Annotated[int, typer.Option(help="Grid: levels per dimension")] = 6,
    batch_size: Annotated[int | None, typer.Option(help="Rand/Grid: points per iteration [default: 4 per worker]")]
    = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON summary object on stdout")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Calibrate a scenario: multi-objective optimization of theta into a Pareto lookup table."""
    from adaptive_mpc.tuning.archive import ArchiveError
    from adaptive_mpc.tuning.calibrate import Calibration, CalibrationConfig
    from adaptive_mpc.tuning.executors import BACKENDS
    from adaptive_mpc.tuning.optimizers import OPTIMIZERS

    if budget_evals is None and budget_steps is None:
        budget_evals = 200
    try:
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"--optimizer {optimizer!r} is not one of {', '.join(OPTIMIZERS)}")
        if backend not in BACKENDS:
            raise ValueError(f"--backend {backend!r} is not one of {', '.join(BACKENDS)}")
        cfg = CalibrationConfig(scenario=scenario, optimizer=optimizer, seed=seed, budget_evals=budget_evals,
                                budget_steps=budget_steps, out=out, archive=archive, resume=resume, backend=backend,
                                workers=workers, address=address, levels=levels, batch_size=batch_size)
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                      console=err, transient=False, disable=not progress) as bar:
            task = bar.add_task(f"calibrate {optimizer}", total=budget_evals or budget_steps, status="")

            def on_progress(p: dict) -> None:
                done = p["evaluations"] if p["budget_evals"] else p["steps_used"]
                bar.update(task, completed=done, status=(
                    f"{p['evaluations']} evals, {p['crashes']} crashed, HV {p['hypervolume']:.4f}, "
                    f"batch {p['batch_size']}, overhead {p['overhead_share']:.1%}"))

            summary = Calibration(cfg, on_progress).run()
    except (ScenarioError, ArchiveError, ValueError, RuntimeError) as exc:
        _fail(str(exc))
    if as_json:
        d = summary.to_dict()
        d.pop("history")
        print(json.dumps(d))
        return
    table = Table(title=f"calibrate {summary.scenario} with {summary.optimizer}", show_header=False)
    for key in ("evaluations", "crashes", "pareto_points", "iterations"):
        table.add_row(key, str(getattr(summary, key)))
    table.add_row("hypervolume", f"{summary.hypervolume:.4f}")
    table.add_row("steps used", f"{summary.steps_used:.4g} (overhead {summary.overhead_share:.1%})")
    table.add_row("table", summary.table)
    table.add_row("archive", summary.archive)
    console.print(table)


table_app = typer.Typer(no_args_is_help=True, help="Pareto lookup tables.")
app.add_typer(table_app, name="table")


@table_app.command("show")
def table_show(
    file: Annotated[str, typer.Argument(help="a Pareto table written by calibrate")],
    as_json: Annotated[bool, typer.Option("--json", help="print the table as one JSON object")] = False,
) -> None:
    """Print a Pareto table: one row per Pareto-optimal theta, with weights and objectives."""
    from adaptive_mpc.schedule.table import TableError, load_table

    try:
        t = load_table(file)
    except TableError as exc:
        _fail(str(exc))
    if as_json:
        print(t.model_dump_json())
        return
    table = Table(title=f"{t.scenario_id}: {len(t.rows)} Pareto-optimal of {t.evaluations} evaluations "
                        f"({t.crashes} crashed), {t.optimizer} seed {t.seed}, HV {t.hypervolume:.4f}")
    for name in ("θ1", "θ2", "θ3", "θ4", "θ5"):
        table.add_column(name, justify="right")
    for name, unit in zip(t.objective_names, t.objective_units, strict=True):
        table.add_column(f"{name} [{unit}]", justify="right")
    for row in t.rows:
        table.add_row(*(f"{v:.2f}" for v in row.theta), *(f"{row.objectives[n]:.4f}" for n in t.objective_names))
    console.print(table)


if __name__ == "__main__":
    app()
