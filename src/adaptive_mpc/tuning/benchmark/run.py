"""Running a benchmark: every (optimizer, seed) run is one ``Calibration`` with its own table and
archive under ``OUT/runs/``, so rerunning resumes each run from its archive (a finished run costs
nothing, a stopped one continues). Runs go ``workers`` at a time on a process pool of this machine,
or each as a one-CPU Ray task on a cluster.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.inputs import parse_seeds
from adaptive_mpc.scenario import DEFAULT_SCENARIO, load_scenario
from adaptive_mpc.sim.runner import worker_pool
from adaptive_mpc.tuning.batch import BATCH_RULES
from adaptive_mpc.tuning.executors import available_cores, ray_as_completed, start_ray
from adaptive_mpc.tuning.optimizers import DEFAULT, OPTIMIZERS, PEERS, STARTABLE
from adaptive_mpc.tuning.run_files import RunFiles

PRESETS = {
    # the paper's Fig. 2: the five BO variants to 1e7 steps
    "paper-bo": ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP"),
    # the paper's Fig. 4: the best BO variant against the metaheuristics and the baselines to 3.25e7 steps;
    # MOPSO with the settings of the MATLAB implementation the paper ran (MOPSO-MC), not Coello's
    "paper-all": ("TSEMO-A-VDP", "NSGA-II", "MOPSO-MC", "Rand", "Grid"),
    # the default against what a user would pick instead, each peer told crashes as its docs say
    "peers": (DEFAULT, *PEERS),
}
PRESET_BUDGET_STEPS = {"paper-bo": 10_000_000, "paper-all": 32_500_000}
DEFAULT_PRESET = "paper-all"  # the paper's Fig. 4 comparison: what benchmark runs when no optimizers are named
DEFAULT_SEEDS = 10  # the paper's
MAX_SEEDS = 1000


def benchmark_seeds(spec: int | str) -> tuple[int, ...]:
    """A count N (seeds 0..N-1, the paper's protocol) or seeds as ranges and lists ('20-29',
    '11,12,13'), in order, each once: fresh seeds report on runs nothing was chosen on."""
    text = str(spec).strip()
    if text.isdigit():
        n = int(text)
        if not 1 <= n <= MAX_SEEDS:
            raise ConfigError(f"--seeds: a count of seeds is 1 to {MAX_SEEDS}, got {n}")
        return tuple(range(n))
    return tuple(dict.fromkeys(parse_seeds(text, ConfigError)))


def resolve_optimizers(spec: str) -> tuple[tuple[str, ...], str | None]:
    """'paper-bo', 'paper-all', 'peers' or comma-separated names (a preset may be one of them) ->
    (optimizer names in order, the preset named alone or None)."""
    names: list[str] = []
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    if not parts:
        raise ConfigError("--optimizers needs at least one optimizer or preset")
    for part in parts:
        if part in PRESETS:
            names += [n for n in PRESETS[part] if n not in names]
        elif part in OPTIMIZERS:
            if part not in names:
                names.append(part)
        else:
            raise ConfigError(f"--optimizers: {part!r} is neither an optimizer ({', '.join(OPTIMIZERS)}) nor a "
                              f"preset ({', '.join(PRESETS)})")
    return tuple(names), (parts[0] if len(parts) == 1 and parts[0] in PRESETS else None)


@dataclass(frozen=True)
class BenchmarkSettings:
    scenario: str
    optimizers: tuple[str, ...]
    seeds: tuple[int, ...]
    out: Path
    budget_evals: int | None = None
    budget_steps: int | None = None
    workers: int = 1  # runs in parallel, each evaluating serially
    #: "process" (a process pool on this machine) or "ray": every run a Ray task on a cluster at
    #: ``address`` (a local Ray instance without one); OUT must then be on storage every node sees
    backend: str = "process"
    address: str | None = None
    batch_size: int | None = None
    declared_overhead_s: float | None = None  # tests: batch sizes that do not depend on the machine
    time_model: str | float = "measured"  # CalibrationSettings.time_model of every run
    batch_rule: str = "robust"  # CalibrationSettings.batch_rule of every run
    start_from_default: bool = False  # CalibrationSettings.start_from_default of every run that can take it

    def __post_init__(self):
        if (self.budget_evals is None) == (self.budget_steps is None):
            raise ConfigError("give exactly one budget: --budget-evals or --budget-steps")
        if not self.optimizers:
            raise ConfigError("no optimizer to compare")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct and at least one, got {self.seeds}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.backend not in ("process", "ray"):
            raise ConfigError(f"a benchmark runs on the process or the ray backend, not {self.backend!r}")
        if self.batch_rule not in BATCH_RULES:
            raise ConfigError(f"--batch-rule must be one of {', '.join(BATCH_RULES)}, got {self.batch_rule!r}")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("an address is a Ray cluster's: it needs the ray backend")

    @classmethod
    def asked(cls, scenario: str = DEFAULT_SCENARIO, optimizers: str = DEFAULT_PRESET, seeds: int | str = DEFAULT_SEEDS,
              out: str | Path | None = None, budget_evals: int | None = None, budget_steps: int | None = None,
              workers: int | None = None, batch_rule: str | None = None, **options) -> BenchmarkSettings:
        """The config of a command line (``adaptive-mpc benchmark``): optimizers by name or a preset,
        seeds by ``benchmark_seeds``; a paper preset's budget in steps and the paper's batch rule unless given;
        the runs under ``runs/benchmark-<scenario id>``; one run per core."""
        names, preset = resolve_optimizers(optimizers)
        if budget_evals is not None and budget_steps is not None:
            raise ConfigError("give either --budget-evals or --budget-steps, not both")
        if budget_evals is None and budget_steps is None:
            if preset not in PRESET_BUDGET_STEPS:
                raise ConfigError("give --budget-evals or --budget-steps (only the paper presets have a default)")
            budget_steps = PRESET_BUDGET_STEPS[preset]
        scenario_id = load_scenario(scenario)[0].id  # a bad file is refused before any run starts
        directory = Path(out) if out is not None else Path("runs") / f"benchmark-{scenario_id}"
        if directory.exists() and not directory.is_dir():
            raise ConfigError(f"--out {directory} is a file, not a directory")
        return cls(scenario=scenario, optimizers=names, seeds=benchmark_seeds(seeds), out=directory,
                   budget_evals=budget_evals, budget_steps=budget_steps, workers=workers or available_cores(),
                   batch_rule=batch_rule or ("paper" if preset in PRESET_BUDGET_STEPS else "robust"), **options)


def _seed_text(seeds) -> str:
    """' (seeds 20-29)' where they are not 0..N-1."""
    seeds = list(seeds)
    if seeds == list(range(len(seeds))):
        return ""
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))) and len(seeds) > 2:
        return f" ({seeds[0]}-{seeds[-1]})"
    return f" ({', '.join(map(str, seeds))})"


def plan(cfg: BenchmarkSettings) -> dict:
    """What ``cfg`` asks for and what it will cost: its runs, their budget, and the CPU and wall
    time estimated from one evaluation of the scenario's default theta, timed here after one that
    pays the builds. A budget in steps costs about its steps at this machine's seconds per step,
    the optimizers' overhead included as the time model counts it; a budget in evaluations that
    many evaluations plus the optimizers' overhead, which this leaves out. The wall time is the CPU
    time over the runs in parallel: the workers here, or on Ray the cluster's CPUs (one run each)."""
    import time

    import numpy as np

    from adaptive_mpc.sim.evaluator import make_evaluator

    scenario = load_scenario(cfg.scenario)[0]
    theta = np.asarray(scenario.controller.default_theta if getattr(scenario, "controller", None) is not None
                       else [0.5] * 5, dtype=float)
    evaluator = make_evaluator(scenario)
    evaluator.evaluate(theta)  # the first pays the builds (a world, the solver's code)
    t0 = time.perf_counter()
    result = evaluator.evaluate(theta)
    eval_s = time.perf_counter() - t0
    runs = len(cfg.optimizers) * len(cfg.seeds)
    per_step = eval_s / max(result.steps, 1)
    cpu_s = runs * (cfg.budget_steps * per_step if cfg.budget_steps else cfg.budget_evals * eval_s)
    cpus = cfg.workers
    if cfg.backend == "ray":  # the cluster at hand: its CPUs (a local instance: this machine's workers)
        ray = start_ray(cfg.address, cfg.workers)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    parallel = min(cpus, runs)
    return {"scenario": scenario.id, "optimizers": list(cfg.optimizers), "seeds": list(cfg.seeds), "runs": runs,
            "budget_steps": cfg.budget_steps, "budget_evals": cfg.budget_evals, "evaluation_s": eval_s,
            "steps_per_evaluation": result.steps, "seconds_per_step": per_step, "cpu_hours": cpu_s / 3600,
            "workers": parallel, "backend": cfg.backend, "wall_hours": cpu_s / 3600 / parallel,
            "overhead_included": cfg.budget_steps is not None}


def describe_plan(p: dict) -> str:
    """One paragraph for a person: what runs and roughly how long."""
    budget = (f"{p['budget_steps']:.3g} steps" if p["budget_steps"] else f"{p['budget_evals']} evaluations")
    where = (f"{p['workers']} worker(s) on this machine" if p["backend"] == "process" else
             f"the Ray cluster's {p['workers']} CPU(s) in use (one run each; evaluations timed on this machine)")
    rest = "" if p["overhead_included"] else " plus the optimizers' own time"
    return (f"benchmark {p['scenario']}: {len(p['optimizers'])} optimizer(s) ({', '.join(p['optimizers'])}) x "
            f"{len(p['seeds'])} seed(s){_seed_text(p['seeds'])} = {p['runs']} runs of {budget} each; one evaluation takes "
            f"{p['evaluation_s']:.2f} s here ({p['steps_per_evaluation']} steps), so about {_hours(p['cpu_hours'])} "
            f"of CPU{rest}: about {_hours(p['wall_hours'])} on {where}")


def _hours(h: float) -> str:
    return f"{h * 60:.0f} min" if h < 1 else f"{h:.1f} h" if h < 48 else f"{h / 24:.1f} days"


_progress_queue = None  # a pool worker's queue to the parent's progress display
_current = None  # the calibration a pool worker runs now
_interrupted = threading.Event()  # a pool worker got SIGINT: it stops its run and starts no other


def _init_worker(queue) -> None:
    """A benchmark worker's setup, after ``worker_pool``'s: progress to ``queue``, and SIGINT taken
    back to stop its run after the evaluation in flight."""
    global _progress_queue
    _progress_queue = queue
    signal.signal(signal.SIGINT, _stop_worker)


def _stop_worker(signum, frame) -> None:
    _interrupted.set()
    if _current is not None:
        _current.request_stop()  # after the evaluation in flight, as calibrate's first Ctrl-C


def _calibrate(args, on_progress: Callable[[dict], None] | None = None) -> dict:
    """One (optimizer, seed) run, resumed from its archive when there is one (a worker's task).
    Progress (evaluations, steps used, HV of the run so far) goes to ``on_progress`` or, in a pool
    worker, to the parent's queue."""
    from adaptive_mpc.tuning.calibrate import Calibration, CalibrationSettings

    global _current
    cfg, optimizer, seed = args
    if _interrupted.is_set():
        return {"optimizer": optimizer, "seed": seed, "skipped": True}
    report = on_progress or (_progress_queue.put if _progress_queue is not None else None)

    def progress(p: dict) -> None:
        if report is not None and "notes" not in p:
            report({"optimizer": optimizer, "seed": seed, "evaluations": p["evaluations"],
                    "steps_used": p["steps_used"], "hypervolume": p["hypervolume"]})

    files = RunFiles.in_benchmark(cfg.out, optimizer, seed)
    c = CalibrationSettings(scenario=cfg.scenario, optimizer=optimizer, seed=seed, budget_evals=cfg.budget_evals,
                          budget_steps=cfg.budget_steps, out=files.table, archive=files.archive,
                          resume=files.archive.exists(),
                          backend="serial", batch_size=cfg.batch_size, declared_overhead_s=cfg.declared_overhead_s,
                          time_model=cfg.time_model, batch_rule=cfg.batch_rule,
                          start_from_default=cfg.start_from_default and optimizer in STARTABLE,
                          reevaluate_episodes=0)  # the optimizers are compared on their own evaluations
    _current = Calibration(c, progress)
    try:
        summary = _current.run()
    finally:
        _current = None
    plain = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(summary).items()}
    return {"optimizer": optimizer, "seed": seed, "resumed": c.resume, **plain}


def run_benchmark(cfg: BenchmarkSettings, on_run: Callable[[dict], None] | None = None,
                  on_progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Every (optimizer, seed) run of ``cfg``, ``workers`` at a time; returns their summaries.
    ``on_run`` sees each finished run's summary, ``on_progress`` each run's progress (optimizer,
    seed, evaluations, steps_used, hypervolume; not on Ray). A KeyboardInterrupt stops every run
    after its evaluations in flight (what is finished stays archived) and starts no further run."""
    tasks = [(cfg, opt, seed) for opt in cfg.optimizers for seed in cfg.seeds]
    results = []
    if cfg.backend == "ray":
        return _run_on_ray(cfg, tasks, on_run)
    if cfg.workers == 1:
        for t in tasks:
            results.append(_calibrate(t, on_progress))
            if results[-1]["stopped"]:  # Ctrl-C: the run kept what it finished; start no other
                raise KeyboardInterrupt
            if on_run:
                on_run(results[-1])
        return results
    # spawned, not forked: a fork of a process with Ray's or torch's threads can die abruptly
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    listener = threading.Thread(target=_forward, args=(queue, on_progress), daemon=True)
    listener.start()
    pool = worker_pool(min(cfg.workers, len(tasks)), _init_worker, (queue,))
    try:
        for r in pool.map(_calibrate, tasks):
            if r.get("skipped") or r["stopped"]:  # a worker's Ctrl-C can come before the parent's
                raise KeyboardInterrupt
            results.append(r)
            if on_run:
                on_run(r)
    except KeyboardInterrupt:
        pool.shutdown(wait=True, cancel_futures=True)  # the runs in flight got the signal too and stop
        raise
    finally:
        pool.shutdown(wait=True)
        queue.put(None)
        listener.join()
    return results


def _forward(queue, on_progress) -> None:
    """The parent's end of the workers' progress queue, until the None that closes it."""
    while (item := queue.get()) is not None:
        if on_progress is not None:
            on_progress(item)


def _run_on_ray(cfg: BenchmarkSettings, tasks: list, on_run) -> list[dict]:
    """Every run as one Ray task (one CPU each), reported as they finish, returned in task order."""
    ray = start_ray(cfg.address, cfg.workers)
    remote = ray.remote(num_cpus=1)(_calibrate)
    results: dict[int, dict] = {}
    # a submitter per task, so all start at once and Ray runs as many as there are CPUs
    for i, ref in ray_as_completed(ray, tasks, [remote.remote] * len(tasks)):
        results[i] = ray.get(ref)
        if on_run:
            on_run(results[i])
    return [results[i] for i in range(len(tasks))]


