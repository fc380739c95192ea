"""``adaptive-mpc simulate``: one closed-loop run."""


import time
from typing import Annotated

import typer

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import (
    DRIVEN_SCENARIO_HELP,
    SIM,
    PerturbOption,
    PlotOption,
    RerunOption,
    RerunSpawnOption,
    check_outputs,
)
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import sim_time_bar, sim_time_hook
from adaptive_mpc.control.mpfc import SOLVERS
from adaptive_mpc.control.weights import parse_theta
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.scenario import MAX_SEED
from adaptive_mpc.sim.objectives import finite_or_none
from adaptive_mpc.sim.simulation import SimulationSettings


def simulate(
    scenario: Annotated[str, typer.Option(help=DRIVEN_SCENARIO_HELP)] = SIM.scenario,
    theta: Annotated[str | None, typer.Option(help="five exponents t1,...,t5 in [-3, 4]; default: the "
                                                   "scenario's")] = None,
    solver: Annotated[str | None, typer.Option(help=f"MPC solver: {', '.join(SOLVERS)}; default: the "
                                                    "scenario's")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print exactly one JSON object on stdout")] = False,
    seed: Annotated[int | None, typer.Option(help="highway/parking: episode seed (default: the scenario's)",
                                             min=0, max=MAX_SEED)] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar on stderr")] = True,
    perturb: PerturbOption = None,
    rerun: RerunOption = None,
    rerun_spawn: RerunSpawnOption = False,
    plot: PlotOption = None,
) -> None:
    """Drive one closed-loop run: its objectives and crash flag.

    The MPC's weights are those of --theta."""
    try:
        settings = SimulationSettings(scenario, None if theta is None else parse_theta(theta, "--theta"), solver, seed,
                                      perturb)
        check_outputs(rerun, rerun_spawn, plot)
        sim, th = settings.build()
    except AdaptiveMPCError as exc:
        fail(str(exc))
    sc = sim.scenario
    title = f"{sc.id}" + (f" seed {sim.seed}" if sim.episodic else "") + f", {sim.mpfc.config.solver}" + \
        ("" if sim.perturbation.nominal else f", perturbed: {sim.perturbation.name}")
    recorder = None
    if rerun is not None or rerun_spawn:
        from adaptive_mpc.viz.recording import RunRecorder

        recorder = RunRecorder(sim)
    t0 = time.perf_counter()
    with sim_time_bar(progress, transient=True) as bar:
        task = bar.add_task(f"{sc.id} run", total=sim.duration_s, sim_t=0.0)
        try:
            outcome = sim.run(th, hooks=[sim_time_hook(bar, task, sim.duration_s)]
                              + ([recorder] if recorder is not None else []))
        except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
            fail(str(exc))
    res = sim.result(th, [(sim.seed, outcome)], time.perf_counter() - t0)
    d = res.to_dict()
    summary = {
        "scenario": sc.id, "theta": list(res.theta), "feasible": res.feasible, "reason": res.reason,
        "objectives": d["objectives"], "steps": res.steps, "wall_time_s": res.wall_time_s,
        "solve_time_ms": {"median": finite_or_none(res.solve_time_ms_median),
                          "p99": finite_or_none(res.solve_time_ms_p99)},
        "solver": sim.mpfc.config.solver, "codegen": sim.mpfc.codegen_status, "detail": res.detail,
        "margin": d["margin"], "situations": d["situations"], "perturbation": sim.perturbation.name,
    }
    if sim.episodic:
        summary["seed"] = sim.seed
        summary["sim_time_s"] = outcome.duration_s
    if recorder is not None:
        from adaptive_mpc.viz.recording import log_run, log_summary, open_recording, run_blueprint

        rec = open_recording(f"simulate {title}", rerun, rerun_spawn, run_blueprint())
        log_run(rec, recorder, outcome, th, title)
        log_summary(rec, summary)
        rec.disconnect()
    if plot is not None:
        from adaptive_mpc.viz.plots import plot_run

        plot_run(plot, outcome, sim.world, f"simulate {title}, θ = ({', '.join(f'{v:g}' for v in th)})")
    if not present.json_out(summary, rerun, plot, as_json):
        present.simulation(summary, res, outcome, sc.crash.e_lat_max_m)
