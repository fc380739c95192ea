"""``adaptive-mpc benchmark``: optimizers compared as the paper does."""


from typing import Annotated

import typer
from rich.markup import escape

from adaptive_mpc.cli import present
from adaptive_mpc.cli.options import BATCH_RULE_HELP, SCENARIO_HELP, TimeModelOption, time_model_value
from adaptive_mpc.cli.present import fail
from adaptive_mpc.cli.progress import status_bar
from adaptive_mpc.cli.report import written_report
from adaptive_mpc.errors import AdaptiveMPCError
from adaptive_mpc.scenario import DEFAULT_SCENARIO, load_scenario
from adaptive_mpc.tuning.benchmark.run import DEFAULT_PRESET, DEFAULT_SEEDS


def benchmark(
    scenario: Annotated[str, typer.Option(help=SCENARIO_HELP)] = DEFAULT_SCENARIO,
    optimizers: Annotated[str, typer.Option(help="comma-separated optimizer names, or a preset: paper-bo, "
                                                 "paper-all, peers")] = DEFAULT_PRESET,
    seeds: Annotated[str, typer.Option(help="N: seeds 0..N-1 of every optimizer; or the seeds, e.g. 20-29 or "
                                            "11,12,13 (fresh seeds for a report)")] = str(DEFAULT_SEEDS),
    budget_evals: Annotated[int | None, typer.Option(help="evaluations per run", min=1)] = None,
    budget_steps: Annotated[int | None, typer.Option(help="simulation steps per run, overhead included "
                                                          "(default: the preset's, as in the paper)", min=1)] = None,
    out: Annotated[str | None, typer.Option(help="directory of the runs and the report (default: "
                                                 "runs/benchmark-<scenario>)")] = None,
    workers: Annotated[int | None, typer.Option(help="runs in parallel, each evaluating serially (default: one "
                                                     "per core)", min=1)] = None,
    backend: Annotated[str, typer.Option(help="process (runs on this machine) or ray (every run a task on the "
                                              "cluster at --address; --out on storage all nodes see)")] = "process",
    address: Annotated[str | None, typer.Option(help="Ray cluster address (with --backend ray)")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Rand/Grid/peers: points per iteration", min=1)] = None,
    time_model: TimeModelOption = "measured",
    batch_rule: Annotated[str | None, typer.Option(help=BATCH_RULE_HELP + " (default: paper for the paper presets, "
                                                        "robust otherwise)")] = None,
    start_from_default: Annotated[bool, typer.Option(help="MOBO variants and peers: open every run's initial "
                                                         "design with the scenario's default theta (the other "
                                                         "optimizers draw theirs as always)")] = False,
    analyse_only: Annotated[bool, typer.Option("--analyse-only", help="report on the archives under --out "
                                               "without running anything")] = False,
    show_plan: Annotated[bool, typer.Option("--plan", help="print what would run and the estimated CPU and wall "
                                            "time (one evaluation timed here), then exit")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as one JSON object")] = False,
    progress: Annotated[bool, typer.Option(help="show progress on stderr")] = True,
) -> None:
    """Compare optimizers as the paper does.

    Every (optimizer, seed) calibration goes to its own archive under --out (rerunning resumes
    them), then HV over steps, medians, quartiles, one-sided tests and figures."""
    from adaptive_mpc.tuning import benchmark as bm
    from adaptive_mpc.viz.benchmark_report import markdown, write_report

    try:
        cfg = bm.BenchmarkSettings.asked(scenario, optimizers, seeds, out, budget_evals, budget_steps, workers,
                                       batch_rule, batch_size=batch_size, backend=backend, address=address,
                                       time_model=time_model_value(time_model), start_from_default=start_from_default)
        stopped = False
        if show_plan or not analyse_only:
            the_plan = bm.plan(cfg)
            if show_plan:
                if as_json:
                    present.print_json(the_plan)
                else:
                    present.console.print(escape(bm.describe_plan(the_plan)), highlight=False)
                return
            present.note(escape(bm.describe_plan(the_plan)) + "; Ctrl-C stops after the runs in flight and the "
                         "same command resumes")
        if not analyse_only:
            stopped = _run_benchmark(cfg, progress)
        if stopped and not any((cfg.out / "runs").glob("*.sqlite")):
            raise typer.Exit(code=130)
        report = bm.analyse(cfg)
        written = write_report(report, cfg.out)
    except AdaptiveMPCError as exc:
        fail(str(exc))
    if stopped:
        present.note(f"stopped: the report covers what is archived under {escape(str(cfg.out / 'runs'))}; "
                     f"the same command resumes every unfinished run")
    report.pop("_curves", None)
    written_report(report, written, markdown(report), "report and figures", cfg.out, as_json)
    if stopped:
        raise typer.Exit(code=130)


def _run_benchmark(cfg, progress: bool) -> bool:
    """Every run of the benchmark under a progress bar over the whole budget (every run's evaluations
    or steps); True if Ctrl-C stopped it."""
    from adaptive_mpc.tuning import benchmark as bm

    runs, budget = len(cfg.optimizers) * len(cfg.seeds), cfg.budget_evals or cfg.budget_steps
    unit = "evaluations" if cfg.budget_evals else "steps_used"
    with status_bar(progress) as bar:
        name = load_scenario(cfg.scenario)[0].id
        task = bar.add_task(f"benchmark {name}", total=runs * budget, status=f"0/{runs} runs")
        spent: dict[tuple[str, int], float] = {}
        finished: list[dict] = []

        def show(latest: str) -> None:
            bar.update(task, completed=sum(spent.values()), status=f"{len(finished)}/{runs} runs; {latest}")

        def on_progress(p: dict) -> None:
            spent[p["optimizer"], p["seed"]] = min(float(p[unit]), budget)
            show(f"{p['optimizer']} seed {p['seed']}: {p['evaluations']} evals, HV {p['hypervolume']:.4f}")

        def on_run(r: dict) -> None:
            finished.append(r)
            spent[r["optimizer"], r["seed"]] = budget
            show(f"finished {r['optimizer']} seed {r['seed']}: HV {r['hypervolume']:.4f}")

        try:
            bm.run_benchmark(cfg, on_run, on_progress)
        except KeyboardInterrupt:
            return True
    return False
