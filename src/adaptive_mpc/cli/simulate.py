"""``adaptive-mpc simulate``: one closed-loop run."""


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
    sc, title = sim.scenario, sim.title
    recorder = None
    if rerun is not None or rerun_spawn:
        from adaptive_mpc.viz.recording import RunRecorder

        recorder = RunRecorder(sim)
    with sim_time_bar(progress, transient=True) as bar:
        task = bar.add_task(f"{sc.id} run", total=sim.duration_s, sim_t=0.0)
        try:
            outcome, res = sim.run_timed(th, hooks=[sim_time_hook(bar, task, sim.duration_s)]
                                         + ([recorder] if recorder is not None else []))
        except AdaptiveMPCError as exc:  # e.g. no parking plan for this seed
            fail(str(exc))
    summary = sim.summary(res, outcome)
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
