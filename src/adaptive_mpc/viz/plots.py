"""Figures for reports (matplotlib, PNG): a run in the time domain with its path over the map, and a
calibration's Pareto front with its hypervolume over simulation steps."""

from __future__ import annotations

import functools
import zlib
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure

from adaptive_mpc.sim.loop import RunOutcome
from adaptive_mpc.sim.objectives import N_OBJECTIVES, OBJECTIVE_NAMES, Reason
from adaptive_mpc.sim.world import World
from adaptive_mpc.tuning.benchmark.analysis import most_runs_present

OBJECTIVE_LABELS = ("J1 speed RMS [m/s]", "J2 lateral RMS [m]", "J3 accel RMS [m/s²]")


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


SITUATION_COLOURS = tuple(mpl.colormaps["Set3"].colors)


@functools.cache
def _policy_names() -> tuple[str, ...]:
    try:
        from adaptive_mpc.schedule.policy import load_policy

        return tuple(dict.fromkeys(n for w in load_policy()[0].worlds.values() for n in w.names))
    except Exception:  # noqa: BLE001  a figure never fails for want of the policy file
        return ()


def situation_colour(name: str):
    """One colour per situation name in every figure (simulate, run, validate): the shipped policy's
    situations in its order, any other by a hash of its name."""
    known = _policy_names()
    i = known.index(name) if name in known else len(known) + zlib.crc32(name.encode()) % 7
    return SITUATION_COLOURS[i % len(SITUATION_COLOURS)]


def _shade_situations(axes, traj, labels: list[str]) -> None:
    """Shade each situation's stretches of time on every time axis, a colour per situation."""
    if not labels or not traj.n:
        return
    per_row = np.asarray(labels, dtype=object)[traj["mpc_step"].astype(int)]
    t = traj["t_s"]
    names = list(dict.fromkeys(labels))
    edges = np.flatnonzero(per_row[1:] != per_row[:-1]) + 1
    starts, ends = np.concatenate([[0], edges]), np.concatenate([edges, [traj.n]])
    colours = {n: situation_colour(n) for n in names}
    for a, b in zip(starts, ends, strict=True):
        name = per_row[a]
        for i, axis in enumerate(axes):
            axis.axvspan(t[a], t[b - 1], color=colours[name], alpha=0.45, lw=0,
                         label=name if i == 0 and a == starts[per_row[starts] == name][0] else None)


def plot_run(path: str | Path, outcome: RunOutcome, world: World, title: str, vehicle=None) -> Path:
    """Speed against its reference, lateral error, accelerations and the two inputs over time (the
    paper's Fig. 6, left), next to the driven path over the map, coloured by speed."""
    traj = outcome.trajectory
    t = traj["t_s"]
    fig = Figure(figsize=(14, 8.5), layout="constrained")  # no pyplot: no global state, no display
    grid = fig.add_gridspec(4, 2, width_ratios=[1.15, 1])
    ax = [fig.add_subplot(grid[i, 0]) for i in range(4)]
    for a in ax[1:]:
        a.sharex(ax[0])
    ax[0].plot(t, traj["v_mps"], label="v")
    ax[0].plot(t, traj["v_des_mps"], "--", label="v_des")
    ax[0].set_ylabel("speed [m/s]")
    ax[1].plot(t, traj["e_lat_m"], color="tab:purple")
    ax[1].axhline(0.0, color="0.6", lw=0.8)
    ax[1].set_ylabel("lateral error [m]")
    a_lat, a_long = traj["a_lat_mps2"], traj["a_long_mps2"]
    ax[2].plot(t, a_long, label="longitudinal")
    ax[2].plot(t, a_lat, label="lateral")
    ax[2].plot(t, np.hypot(a_lat, a_long), color="0.3", lw=0.9, label="total")
    ax[2].set_ylabel("acceleration [m/s²]")
    ax[3].plot(t, traj["a_target_mps2"], label="a_target [m/s²]")
    ax[3].plot(t, traj["steering_wheel_rate_radps"], label="steering-wheel rate [rad/s]")
    ax[3].set_ylabel("inputs")
    ax[3].set_xlabel("time [s]")
    _shade_situations(ax, traj, outcome.situations)
    for a in ax:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=8)

    m = fig.add_subplot(grid[:, 1])
    x, y = traj["x_m"], traj["y_m"]
    x_range = (float(np.min(x)) - 60.0, float(np.max(x)) + 60.0) if traj.n else (0.0, 1.0)
    styles = {"edges": {"color": "0.2", "lw": 1.2}, "lane_lines": {"color": "0.6", "lw": 0.8, "ls": "--"},
              "spots": {"color": "0.6", "lw": 0.8}}
    map_lines = world.map_lines(x_range)
    for name, lines in map_lines.items():
        for line in lines:
            m.plot(line[:, 0], line[:, 1], **styles.get(name, {}))
    colours = {"walls": "0.25", "parked": "tab:gray"}
    for name, boxes in world.obstacles().items():
        for b in boxes:
            c = b.corners()
            m.fill(c[:, 0], c[:, 1], color=colours.get(name, "0.4"), alpha=0.6, lw=0)
    goal = world.goal()
    if goal is not None:
        c = goal.corners()
        m.fill(c[:, 0], c[:, 1], color="tab:green", alpha=0.5, lw=0)
    sc = m.scatter(x, y, c=traj["v_mps"], s=4, cmap="viridis")
    fig.colorbar(sc, ax=m, label="speed [m/s]", shrink=0.6)
    if traj.n and outcome.reason != Reason.OK:
        m.plot(x[-1], y[-1], "rx", ms=12, mew=2, label=f"crash: {outcome.reason.value}")
        m.legend(loc="upper right", fontsize=8)
    lines = [p for group in map_lines.values() for p in group]
    y_road = np.concatenate([p[:, 1] for p in lines]) if lines else y
    if np.ptp(y_road) < 0.1 * (x_range[1] - x_range[0]):  # a long straight road: stretch across
        m.set_ylim(float(np.min(y_road)) - 4.0, float(np.max(y_road)) + 4.0)
    else:
        m.set_aspect("equal", adjustable="datalim")
    m.set_xlabel("x [m]")
    m.set_ylabel("y [m]")
    m.set_title("driven path")
    status = "ok" if outcome.reason == Reason.OK else f"{outcome.reason.value}: {outcome.detail}"
    fig.suptitle(f"{title} — {status}", fontsize=11)
    return _save(fig, path)


def plot_calibration_run(path: str | Path, run, summary) -> Path:
    """``plot_calibration`` of a finished ``tuning.calibrate.Calibration``: its evaluations, its
    table's front and its history (a test problem's axes named f1-f3)."""
    from adaptive_mpc.sim.registry import has_world

    front = np.array([list(row.objectives.values()) for row in run.table().rows]).reshape(-1, N_OBJECTIVES)
    return plot_calibration(path, np.array([r.result.objectives for r in run.rows]).reshape(-1, N_OBJECTIVES),
                            np.array([r.result.feasible for r in run.rows]), np.array([r.iteration for r in run.rows]),
                            front, summary.history,
                            f"calibrate {summary.scenario} with {summary.optimizer}, seed {summary.seed}",
                            None if has_world(run.scenario) else ("f1", "f2", "f3"))


def plot_calibration(path: str | Path, objectives: np.ndarray, feasible: np.ndarray, iteration: np.ndarray,
                     front: np.ndarray, history: list[dict], title: str, labels: tuple[str, ...] | None = None
                     ) -> Path:
    """The evaluated points and the Pareto front in 3-D and in the three pairwise projections, and
    the hypervolume over simulation steps (overhead included, the paper's cost measure); the axes
    named by ``labels`` (default: the driving objectives J1-J3 with their units)."""
    labels = OBJECTIVE_LABELS if labels is None else labels
    y = np.asarray(objectives, dtype=float).reshape(-1, N_OBJECTIVES)
    ok = np.asarray(feasible, dtype=bool)
    it = np.asarray(iteration, dtype=float)
    front = np.asarray(front, dtype=float).reshape(-1, N_OBJECTIVES)
    fig = Figure(figsize=(14, 9), layout="constrained")
    grid = fig.add_gridspec(2, 3)
    ax3 = fig.add_subplot(grid[0, 0], projection="3d")
    norm = mpl.colors.Normalize(it.min() if len(it) else 0, it.max() if len(it) else 1)
    ax3.scatter(*y[ok].T, c=it[ok], cmap="viridis", norm=norm, s=8, alpha=0.5)
    ax3.scatter(*front.T, color="tab:red", s=18, depthshade=False, label="Pareto front")
    ax3.set_xlabel("J1")
    ax3.set_ylabel("J2")
    ax3.set_zlabel("J3")
    ax3.legend(fontsize=8)
    for j, (a, b) in enumerate(((0, 1), (0, 2), (1, 2))):
        ax = fig.add_subplot(grid[0, 1] if j == 0 else grid[0, 2] if j == 1 else grid[1, 0])
        pts = ax.scatter(y[ok, a], y[ok, b], c=it[ok], cmap="viridis", norm=norm, s=8, alpha=0.6)
        order = np.argsort(front[:, a])
        ax.scatter(front[order, a], front[order, b], color="tab:red", s=14, label="Pareto front (3-D)")
        ax.set_xlabel(labels[a])
        ax.set_ylabel(labels[b])
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=8)
    fig.colorbar(pts, ax=fig.axes[1:4], label="iteration", shrink=0.6)
    hv = fig.add_subplot(grid[1, 1:])
    done = [h for h in history if h.get("finished")]
    steps = [h["cum_sim_steps"] + h["cum_overhead_steps"] for h in done]
    hv.step(steps, [h["hypervolume"] for h in done], where="post", marker="o", ms=3)
    hv.set_xlabel("simulation steps, overhead included")
    hv.set_ylabel("hypervolume")
    hv.grid(alpha=0.3)
    crashes = int(np.sum(~ok))
    fig.suptitle(f"{title} — {len(y)} evaluations, {crashes} crashed, {len(front)} Pareto-optimal "
                 f"({', '.join(OBJECTIVE_NAMES)} minimized)", fontsize=11)
    return _save(fig, path)


def plot_mission(path: str | Path, result, title: str) -> Path:
    """A mission over its one time line: speed against its reference, lateral error, the five θ in
    force and the table row, each leg's situations in force shaded, the legs' boundaries marked."""
    from adaptive_mpc.control.weights import THETA_NAMES

    fig = Figure(figsize=(15, 9), layout="constrained")
    ax = fig.subplots(4, 1, sharex=True)
    colours: dict[str, str] = {}
    for lr in result.legs:
        traj = lr.outcome.trajectory
        t = traj["t_s"] + lr.t0_s
        ax[0].plot(t, traj["v_mps"], color="tab:blue", lw=1, label="v" if lr is result.legs[0] else None)
        ax[0].plot(t, traj["v_des_mps"], "--", color="tab:orange", lw=1,
                   label="v_des" if lr is result.legs[0] else None)
        ax[1].plot(t, traj["e_lat_m"], color="tab:purple", lw=1)
        t_mpc = traj.mpc_signal("t_s") + lr.t0_s
        theta = traj.theta_timeline
        for j, name in enumerate(THETA_NAMES):
            ax[2].plot(t_mpc[: len(theta)], theta[:, j], color=f"C{j}", lw=1,
                       label=name if lr is result.legs[0] else None)
        if lr.decisions:
            d = lr.decisions[: len(t_mpc)]
            ax[3].step(t_mpc[: len(d)], [x.row for x in d], where="post", color="0.2", lw=1)
            sit = np.array([x.situation or "" for x in d], dtype=object)
            edges = np.flatnonzero(sit[1:] != sit[:-1]) + 1
            for a, b in zip(np.r_[0, edges], np.r_[edges, len(d)], strict=True):
                name = sit[a]
                if not name:
                    continue
                new = name not in colours
                colours.setdefault(name, situation_colour(name))
                for i, axis in enumerate(ax):
                    axis.axvspan(t_mpc[a], t_mpc[min(b, len(d) - 1)], color=colours[name], alpha=0.45, lw=0,
                                 label=name if i == 3 and new else None)
        ax[3].text(lr.t0_s, 1.02, f" {lr.leg.name}: {lr.mode}" + ("" if not lr.crashed else f", {lr.outcome.reason.value}"),
                   transform=ax[3].get_xaxis_transform(), fontsize=8, va="bottom")
        for axis in ax:
            axis.axvline(lr.t0_s, color="0.3", lw=1.2)
    ax[0].set_ylabel("speed [m/s]")
    ax[1].set_ylabel("lateral error [m]")
    ax[2].set_ylabel("θ in force")
    ax[3].set_ylabel("table row")
    ax[3].set_xlabel("mission time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=7, ncol=3)
    fig.suptitle(title)
    return _save(fig, path)


def benchmark_hv_figure(report: dict, key: str = "with_overhead") -> Figure:
    """Median HV over steps with the interquartile band, one line per optimizer while at least half
    of its runs go on, ▼ where it is significantly best (``key``: "with_overhead" or
    "without_overhead")."""
    comp = report[key]
    grid = np.array(comp["grid"])
    colours = {n: f"C{i % 10}" for i, n in enumerate(report["optimizers"])}
    fig = Figure(figsize=(9, 5.5), layout="constrained")
    ax = fig.subplots()
    q75 = [np.array(comp["q75"][n], dtype=float) for n in comp["optimizers"]]
    top = max((float(np.nanmax(q)) for q in q75 if np.isfinite(q).any()), default=1.0)
    runs = {n: sum(r["optimizer"] == n for r in report.get("runs", ())) for n in comp["optimizers"]}
    for n in comp["optimizers"]:
        # drawn where at least half of the optimizer's runs go on: past that, a median of the few
        # longest runs is not the optimizer's
        shown = np.where(most_runs_present(comp["runs_present"][n], runs[n]), 1.0, np.nan)
        ax.plot(grid, shown * np.array(comp["median"][n], dtype=float), color=colours[n], label=n)
        ax.fill_between(grid, shown * np.array(comp["q25"][n], dtype=float),
                        shown * np.array(comp["q75"][n], dtype=float), color=colours[n], alpha=0.18, lw=0)
        best = np.array([s == n for s in comp["significant"]])
        if best.any():
            ax.plot(grid[best], np.full(best.sum(), 1.03 * top), "v", ms=4, color=colours[n])
    ax.set_xscale("log")
    ax.set_xlabel("simulation steps incl. optimizer overhead" if key == "with_overhead" else "simulation steps")
    ax.set_ylabel("hypervolume (median, IQR)")
    ax.set_title(f"{report['scenario']}: {len(report['seeds'])} seeds, time model {report['time_model']}; "
                 f"▼ significantly best (one-sided Mann–Whitney U, α = {report['alpha']})", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return fig


def plot_benchmark(out: str | Path, report: dict, curves) -> dict[str, Path]:
    """The paper's figures of a benchmark: median HV over steps with the interquartile band per
    optimizer and a marker where one is significantly best (Figs. 2 and 4; with and without the
    optimizer's overhead), the relative cumulative overhead over steps (Fig. 3), and the final
    fronts of each optimizer's median seed."""
    out = Path(out)
    paths = {}
    names = report["optimizers"]
    colours = {n: f"C{i % 10}" for i, n in enumerate(names)}
    for key, fname in (("with_overhead", "hv_over_steps.png"), ("without_overhead", "hv_over_sim_steps.png")):
        paths[fname.removesuffix(".png")] = _save(benchmark_hv_figure(report, key), out / fname)

    fig = Figure(figsize=(9, 5), layout="constrained")
    ax = fig.subplots()
    for n in names:
        for i, c in enumerate(x for x in curves if x.optimizer == n and x.evaluations):
            ax.plot(c.steps, c.overhead_steps / c.steps, color=colours[n], lw=0.9, alpha=0.7,
                    label=n if i == 0 else None)
    ax.set_xscale("log")
    ax.set_xlabel("simulation steps incl. optimizer overhead")
    ax.set_ylabel("relative cumulative overhead")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    paths["overhead"] = _save(fig, out / "overhead.png")

    fig = Figure(figsize=(13, 4.5), layout="constrained")
    axes = fig.subplots(1, 3)
    for n in names:
        runs = [c for c in curves if c.optimizer == n and c.evaluations]
        if not runs:
            continue
        finals = [c.hypervolume[-1] for c in runs]
        median_run = runs[int(np.argsort(finals)[len(finals) // 2])]
        f = median_run.front
        for a, (i, j) in zip(axes, ((0, 1), (0, 2), (1, 2)), strict=True):
            if len(f):
                a.scatter(f[:, i], f[:, j], s=10, color=colours[n], label=f"{n} (seed {median_run.seed})")
    for a, (i, j) in zip(axes, ((0, 1), (0, 2), (1, 2)), strict=True):
        a.set_xlabel(f"normalized {OBJECTIVE_NAMES[i]}")
        a.set_ylabel(f"normalized {OBJECTIVE_NAMES[j]}")
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("final fronts of each optimizer's median seed")
    paths["fronts"] = _save(fig, out / "fronts.png")
    return paths
