"""Benchmark one closed-loop run (an evaluation) per MPC solver configuration.

For each solver: wall time of one run (median over --repeats runs), simulation steps per second,
the share of the wall time spent in MPC solves, and the solve time median / p99 over all steps of
all runs; IPOPT, measured in the same process, is the baseline of the speed-up column. Pinned to
one CPU core by default. The highway and parking runs use the scenario's seed; ``--seeds N`` runs
seeds 0..N-1 once each instead of repeating one.

``--profile`` splits a run's wall time into the QP solve, the QP data (the sensitivities), the
plant, the path geometry (projection and sampling), situation labelling and the Python around
them (exclusive times of the instrumented calls; the instrumentation's own cost lands in "rest");
on highway and parking also highway-env's traffic: the vehicles' decisions (``Road.act``: IDM,
MOBIL, the neighbour search), their motion (``Vehicle.step`` with the lane look-up) and the
collision checks (the rest of ``Road.step``).
``--traffic fast,plain`` (highway, parking) runs the first solver on each traffic path in turn, in
this process, and reports each one's speed-up against the plain path (highway-env's own
``env.step``); with ``--profile`` it profiles each path.
``--situations`` measures the share of a run's wall time spent labelling situations (the labeller
hook's own time). ``--rerun`` measures the cost of a rerun recording instead: the same run without and with
recording to an .rrd file (the MPC hook, writing the recording and closing the file), alternated
over --repeats pairs, with the first solver only.

    python tools/bench_sim.py [--scenario urban|highway|parking] [--repeats 5] [--seeds N]
                              [--solvers a,b] [--traffic fast,plain]
                              [--rerun | --situations | --profile] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from adaptive_mpc.control.mpfc import SOLVERS
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.simulation import make_simulation, result_of

BASELINE = "ipopt"


def _wait_plant(sim) -> None:
    """The urban plant's interval function compiles at its first run: wait for it too."""
    plant = getattr(sim.world, "_plant", None)
    if plant is not None:
        plant._interval.wait()


def _simulation(scenario, solver: str, traffic: str | None = None):
    """The scenario's simulation; ``traffic`` "fast" or "plain" picks a highway-env world's path."""
    sim = make_simulation(scenario, solver=solver)
    if traffic is not None:
        if not hasattr(sim.world, "fast_traffic"):
            raise SystemExit(f"--traffic: scenario {scenario.id} has no highway-env traffic")
        sim.world.fast_traffic = traffic == "fast"
    return sim


def bench_solver(scenario, solver: str, repeats: int, theta=None, seeds: int | None = None,
                 traffic: str | None = None) -> dict:
    sim = _simulation(scenario, solver, traffic)
    codegen = sim.mpfc.wait_compiled()  # time the compiled code, not the interpreted one it replaces
    theta = sim.default_theta if theta is None else np.asarray(theta)
    sim.run(theta)  # warm-up: first-call allocations inside CasADi
    _wait_plant(sim)
    walls, steps, solves, results, shares = [], [], [], [], []
    for i in range(seeds or repeats):
        if seeds:
            sim.seed = i
        t0 = time.perf_counter()
        out = sim.run(theta)
        wall = time.perf_counter() - t0
        walls.append(wall)
        steps.append(out.trajectory.n * sim.steps_per_record)
        solve_s = out.trajectory.mpc_signal("solve_time_s")
        shares.append(float(solve_s.sum()) / wall)
        solves.append(solve_s * 1e3)
        results.append(result_of(theta, [(sim.seed, out)], wall, sim.steps_per_record))
    solve_ms = np.concatenate(solves)
    wall_med = statistics.median(walls)
    return {
        "solver": solver,
        "feasible": all(r.feasible for r in results),
        "reason": results[0].reason,
        "objectives": list(results[0].objectives),
        "steps": int(statistics.median(steps)),
        "lap_wall_s_median": wall_med,
        "lap_wall_s_min": min(walls),
        "lap_wall_s_max": max(walls),
        "mpc_share": statistics.median(shares),
        "reasons": [r.reason for r in results],
        "steps_per_s": statistics.median(steps) / wall_med,
        "solve_ms_median": float(np.median(solve_ms)),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)),
        "solve_ms_max": float(np.max(solve_ms)),
        "repeats": repeats,
        "codegen": codegen,
        "traffic": traffic,
    }


class _TimedLabeller:
    """The simulation's situation labeller, with the time spent in it counted."""

    def __init__(self, labeller):
        self.inner, self.spent_s = labeller, 0.0

    @property
    def labels(self):
        return self.inner.labels

    def __call__(self, ctx) -> None:
        t0 = time.perf_counter()
        self.inner(ctx)
        self.spent_s += time.perf_counter() - t0


def bench_situations(scenario, solver: str, repeats: int) -> dict:
    """The share of a run's wall time spent labelling its situations (the labeller hook's own time)."""
    sim = make_simulation(scenario, solver=solver)
    sim.mpfc.wait_compiled()
    timed = sim._labeller = _TimedLabeller(sim._labeller)
    sim.run(sim.default_theta)
    shares, walls = [], []
    for _ in range(repeats):
        timed.spent_s = 0.0
        t0 = time.perf_counter()
        sim.run(sim.default_theta)
        walls.append(time.perf_counter() - t0)
        shares.append(timed.spent_s / walls[-1])
    return {"solver": solver, "run_s_median": statistics.median(walls), "labelling_share": statistics.median(shares),
            "repeats": repeats}


PROFILE_PARTS = ("QP solve", "QP data (sensitivities)", "plant", "path geometry", "situations", "MPC step, rest",
                 "world, rest", "loop, rest")
TRAFFIC_PARTS = ("traffic: decisions (act)", "traffic: motion (step)", "traffic: collisions")


class _Profiler:
    """Exclusive wall time per part: a wrapped call's time minus that of the wrapped calls inside it."""

    def __init__(self, parts: tuple[str, ...] = PROFILE_PARTS):
        self.parts = parts
        self.spent = dict.fromkeys(parts, 0.0)
        self._stack: list[float] = []  # time spent in wrapped children of each open call

    def wrap(self, owner, name: str, part):
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                children = self._stack.pop()
                self.spent[part(args) if callable(part) else part] += dt - children
                if self._stack:
                    self._stack[-1] += dt

        setattr(owner, name, timed)
        return inner


def _codegen_part(args) -> str:
    name = args[0].function.name()
    if name == "mpfc_qp":
        return "QP solve"
    if name.startswith("mpfc_"):
        return "QP data (sensitivities)"
    return "plant" if name.startswith("plant") else "MPC step, rest"


def _traffic_wraps(prof: _Profiler) -> list:
    """highway-env's traffic parts: ``Road.act``; the vehicles' steps; ``Road.step`` without them."""
    from highway_env.road.road import Road
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    from adaptive_mpc.sim.worlds.fast_road import FastRoad
    from adaptive_mpc.sim.worlds.fast_vehicle import FastIDMVehicle

    decisions, motion, collisions = TRAFFIC_PARTS
    return [(Road, "act", prof.wrap(Road, "act", decisions)),
            (Vehicle, "step", prof.wrap(Vehicle, "step", motion)),
            (IDMVehicle, "step", prof.wrap(IDMVehicle, "step", motion)),
            (FastIDMVehicle, "step", prof.wrap(FastIDMVehicle, "step", motion)),
            (Road, "step", prof.wrap(Road, "step", collisions)),
            (FastRoad, "step", prof.wrap(FastRoad, "step", collisions))]


def bench_profile(scenario, solver: str, repeats: int, traffic: str | None = None) -> dict:
    """Where a run's wall time goes (medians over ``repeats`` runs, per MPC step and as shares)."""
    from adaptive_mpc.codegen import FastFunction
    from adaptive_mpc.control import mpfc as mpfc_mod
    from adaptive_mpc.reference import ReferencePath

    sim = _simulation(scenario, solver, traffic)
    codegen = sim.mpfc.wait_compiled()
    highway_env_world = hasattr(sim.world, "fast_traffic")
    prof = _Profiler(PROFILE_PARTS + TRAFFIC_PARTS if highway_env_world else PROFILE_PARTS)
    world_cls = type(sim.world)
    undo = [(FastFunction, "__call__", prof.wrap(FastFunction, "__call__", _codegen_part)),
            (ReferencePath, "project", prof.wrap(ReferencePath, "project", "path geometry")),
            (ReferencePath, "sample", prof.wrap(ReferencePath, "sample", "path geometry")),
            (mpfc_mod.MPFC, "step", prof.wrap(mpfc_mod.MPFC, "step", "MPC step, rest")),
            (world_cls, "advance", prof.wrap(world_cls, "advance", "world, rest")),
            (world_cls, "observe", prof.wrap(world_cls, "observe", "world, rest"))]
    try:
        import daqp
        undo.append((daqp, "solve", prof.wrap(daqp, "solve", "QP solve")))
    except ImportError:
        pass
    if highway_env_world:
        undo += _traffic_wraps(prof)
    labeller = sim._labeller
    sim._labeller = _TimedLabeller(labeller)
    try:
        sim.run(sim.default_theta)  # warm-up
        _wait_plant(sim)
        rows = []
        for _ in range(repeats):
            prof.spent = dict.fromkeys(prof.parts, 0.0)
            sim._labeller.spent_s = 0.0
            t0 = time.perf_counter()
            out = sim.run(sim.default_theta)
            wall = time.perf_counter() - t0
            spent = dict(prof.spent)
            spent["situations"] = sim._labeller.spent_s
            spent["loop, rest"] = wall - sum(v for k, v in spent.items() if k != "loop, rest")
            rows.append((wall, out.trajectory.n_mpc, spent))
    finally:
        for owner, name, inner in reversed(undo):
            setattr(owner, name, inner)
        sim._labeller = labeller
    wall = statistics.median(r[0] for r in rows)
    steps = rows[0][1]
    parts = {k: statistics.median(r[2][k] for r in rows) for k in prof.parts}
    return {"solver": solver, "codegen": codegen, "run_s_median": wall, "mpc_steps": steps, "repeats": repeats,
            "traffic": traffic, "parts_us_per_step": {k: v / steps * 1e6 for k, v in parts.items()},
            "parts_share": {k: v / wall for k, v in parts.items()}}


def bench_logging(scenario, solver: str, repeats: int) -> dict:
    """Wall time of a run without and with a rerun recording written to a file, alternated."""
    from adaptive_mpc.viz.recording import RunRecorder, log_run, open_recording, run_blueprint

    sim = make_simulation(scenario, solver=solver)
    sim.mpfc.wait_compiled()
    theta = sim.default_theta
    sim.run(theta)
    plain, recorded, sizes = [], [], []
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            t0 = time.perf_counter()
            sim.run(theta)
            plain.append(time.perf_counter() - t0)
            path = Path(d) / f"run{i}.rrd"
            t0 = time.perf_counter()
            recorder = RunRecorder(sim)
            out = sim.run(theta, hooks=[recorder])
            rec = open_recording("bench", path, blueprint=run_blueprint())
            log_run(rec, recorder, out, theta, "bench")
            rec.disconnect()
            recorded.append(time.perf_counter() - t0)
            sizes.append(path.stat().st_size)
    p, r = statistics.median(plain), statistics.median(recorded)
    return {"solver": solver, "plain_s_median": p, "recorded_s_median": r, "overhead": r / p - 1.0,
            "rrd_bytes": int(statistics.median(sizes)), "repeats": repeats}


def _situations_text(scenario_id: str, r: dict) -> str:
    return (f"scenario {scenario_id}, {r['solver']}, {r['repeats']} runs (medians): run {r['run_s_median']:.2f} s, "
            f"situation labelling {r['labelling_share']:.2%} of it")


def _profile_text(scenario_id: str, r: dict) -> str:
    traffic = f", {r['traffic']} traffic" if r.get("traffic") else ""
    lines = [(f"scenario {scenario_id}, {r['solver']}{traffic}, {r['repeats']} runs (medians): run "
              f"{r['run_s_median']:.3f} s, {r['mpc_steps']} MPC steps, "
              f"{r['run_s_median'] / r['mpc_steps'] * 1e6:.0f} us per step"),
             f"QP data: {r['codegen']}", f"{'part':<26} {'us/step':>8} {'share':>7}"]
    lines += [f"{k:<26} {v:>8.1f} {r['parts_share'][k]:>7.1%}" for k, v in r["parts_us_per_step"].items()]
    return "\n".join(lines)


def _logging_text(scenario_id: str, r: dict) -> str:
    return (f"scenario {scenario_id}, {r['solver']}, {r['repeats']} alternated pairs (medians)\n"
            f"run without recording {r['plain_s_median']:.2f} s, with recording to .rrd "
            f"{r['recorded_s_median']:.2f} s: overhead {r['overhead']:+.1%}, file {r['rrd_bytes'] / 1e6:.1f} MB")


TRAFFIC_BASELINE = "plain"


def _bench_each(items: list, name, bench) -> list[dict]:
    """``bench(item)`` for each item in turn, saying which on stderr."""
    rows = []
    for item in items:
        print(f"benchmarking {name(item)} ...", file=sys.stderr, flush=True)
        rows.append(bench(item))
    return rows


def _speedups(rows: list[dict], key: str, baseline: str, name: str) -> None:
    """rows[i][name]: the baseline row's median wall time over row i's (the row whose ``key`` is ``baseline``)."""
    base = next(r for r in rows if r[key] == baseline)
    for r in rows:
        r[name] = base["lap_wall_s_median"] / r["lap_wall_s_median"]


def _runs_text(args) -> str:
    return f"seeds 0..{args.seeds - 1}" if args.seeds else f"{args.repeats} runs"


def _print_head(head: str) -> None:
    print(head)
    print("-" * len(head))


def _compare_traffic(scenario, solver: str, paths: list[str], args) -> int:
    """``--traffic``: each traffic path in turn with ``solver`` (profiled with ``--profile``); the plain
    path, measured in the same process, is the baseline of the speed-up."""
    if not set(paths) <= {"fast", TRAFFIC_BASELINE}:
        raise SystemExit(f"--traffic takes fast and plain, not {args.traffic!r}")
    if args.profile:
        reports = [bench_profile(scenario, solver, args.repeats, traffic=t) for t in paths]
        print(json.dumps({"scenario": scenario.id, "results": reports}) if args.json
              else "\n\n".join(_profile_text(scenario.id, r) for r in reports))
        return 0
    if TRAFFIC_BASELINE not in paths:
        paths.append(TRAFFIC_BASELINE)
    rows = _bench_each(paths, lambda t: f"{solver} on {t} traffic",
                       lambda t: bench_solver(scenario, solver, args.repeats, seeds=args.seeds, traffic=t))
    _speedups(rows, "traffic", TRAFFIC_BASELINE, "speedup_vs_plain")
    if args.json:
        print(json.dumps({"scenario": scenario.id, "solver": solver, "baseline": TRAFFIC_BASELINE, "results": rows}))
        return 0
    print(f"scenario {scenario.id}, {solver}, {_runs_text(args)} per traffic path")
    _print_head(f"{'traffic':<8} {'run wall s':>10} {'max s':>6} {'steps/s':>9} {'MPC share':>9} {'vs plain':>8}  "
                f"{'J1':>6} {'J2':>6} {'J3':>6}  reasons")
    for r in rows:
        j = r["objectives"]
        print(f"{r['traffic']:<8} {r['lap_wall_s_median']:>10.2f} {r['lap_wall_s_max']:>6.2f} {r['steps_per_s']:>9.0f} "
              f"{r['mpc_share']:>9.1%} {r['speedup_vs_plain']:>7.2f}x  {j[0]:>6.3f} {j[1]:>6.3f} {j[2]:>6.3f}  "
              f"{','.join(sorted(set(r['reasons'])))}")
    for r in rows:
        print(f"{r['traffic']}: objectives {', '.join(f'{v:.17g}' for v in r['objectives'])}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=None, help="highway/parking: run seeds 0..N-1 once each")
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--all-cores", action="store_true", help="do not pin the process to one core")
    ap.add_argument("--rerun", action="store_true", help="measure the cost of a rerun recording instead")
    ap.add_argument("--situations", action="store_true", help="measure the share of situation labelling instead")
    ap.add_argument("--profile", action="store_true", help="split a run's wall time by part instead")
    ap.add_argument("--traffic", default=None,
                    help="highway/parking: compare these traffic paths (fast, plain) with the first solver")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    if not args.all_cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    scenario, _ = load_scenario(args.scenario)
    solvers = [s for s in args.solvers.split(",") if s]
    if args.traffic is not None:
        return _compare_traffic(scenario, solvers[0], [t for t in args.traffic.split(",") if t], args)
    for flag, bench, text in ((args.situations, bench_situations, _situations_text),
                              (args.profile, bench_profile, _profile_text), (args.rerun, bench_logging, _logging_text)):
        if flag:
            r = bench(scenario, solvers[0], args.repeats)
            print(json.dumps({"scenario": scenario.id, **r}) if args.json else text(scenario.id, r))
            return 0
    if BASELINE not in solvers:
        solvers.append(BASELINE)
    rows = _bench_each(solvers, str, lambda s: bench_solver(scenario, s, args.repeats, seeds=args.seeds))
    _speedups(rows, "solver", BASELINE, "speedup_vs_ipopt")
    ts = scenario.controller.sample_time_s * 1e3
    report = {"scenario": scenario.id, "mpc_sample_time_ms": ts, "baseline": BASELINE, "results": rows}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"scenario {scenario.id}, {_runs_text(args)} per solver, MPC sample time {ts:.0f} ms")
    _print_head(f"{'solver':<13} {'run wall s':>10} {'max s':>6} {'steps/s':>9} {'MPC share':>9} {'solve med ms':>12} "
                f"{'solve p99 ms':>12} {'vs ipopt':>8}  {'J1':>6} {'J2':>6} {'J3':>6}  reasons")
    for r in rows:
        j = r["objectives"]
        reasons = ",".join(sorted(set(r["reasons"])))
        print(f"{r['solver']:<13} {r['lap_wall_s_median']:>10.2f} {r['lap_wall_s_max']:>6.2f} {r['steps_per_s']:>9.0f} "
              f"{r['mpc_share']:>9.1%} {r['solve_ms_median']:>12.2f} {r['solve_ms_p99']:>12.2f} "
              f"{r['speedup_vs_ipopt']:>7.2f}x  {j[0]:>6.3f} {j[1]:>6.3f} {j[2]:>6.3f}  {reasons}")
    for r in rows:
        print(f"{r['solver']}: objectives {', '.join(f'{v:.9g}' for v in r['objectives'])}; QP data {r['codegen']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
