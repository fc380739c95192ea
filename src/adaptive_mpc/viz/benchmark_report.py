"""The benchmark's report rendered: report.json, the markdown tables (report.md) and the figures.

``report`` is what ``adaptive_mpc.tuning.benchmark.analyse`` returns; its ``_curves`` (the runs read
back from their archives) feed the figures and are not written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from adaptive_mpc.viz.plots import plot_benchmark


def write_report(report: dict, out: Path) -> dict[str, Path]:
    """report.json, report.md and the figures into ``out``; returns what was written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curves = report.pop("_curves")
    paths = {"json": out / "report.json", "markdown": out / "report.md"}
    paths["json"].write_text(json.dumps(report, indent=1) + "\n")
    paths["markdown"].write_text(markdown(report))
    paths.update(plot_benchmark(out, report, curves))
    report["_curves"] = curves
    return paths


def markdown(report: dict) -> str:
    """The report's tables: runs, final medians, and where each optimizer is significantly best."""
    lines = [f"# Benchmark: {report['scenario']}", "",
             (f"Optimizers {', '.join(report['optimizers'])}; seeds {report['seeds']}; budget {report['budget']}; "
              f"time model {report['time_model']}; batch rule {report.get('batch_rule', 'paper')}; {report['test']}, α = {report['alpha']}."
              + (f" True front's HV {report['true_hypervolume']:.4f}." if report.get("true_hypervolume") else "")), "",
             "| optimizer | runs | median final HV | median evaluations | median crashes | median overhead share "
             "| median batch | median CPU time per run |",
             "|---|---|---|---|---|---|---|---|"]
    true = report.get("true_hypervolume")
    if true is not None:
        lines[-2] += " gap to the true front's HV |"
        lines[-1] += "---|"
    for opt in report["optimizers"]:
        runs = [r for r in report["runs"] if r["optimizer"] == opt]
        if not runs:
            continue
        med = {k: float(np.median([r.get(k, np.nan) for r in runs]))
               for k in ("hypervolume", "evaluations", "crashes", "overhead_share", "median_batch", "cpu_time_s")}
        lines.append(f"| {opt} | {len(runs)} | {med['hypervolume']:.4f} | {med['evaluations']:.0f} | "
                     f"{med['crashes']:.0f} | {med['overhead_share']:.3f} | {med['median_batch']:.0f} | "
                     f"{med['cpu_time_s'] / 60:.1f} min |"
                     + (f" {true - med['hypervolume']:.4f} |" if true is not None else ""))
    machine = report.get("machine", {})
    cpu_h = sum(r.get("cpu_time_s", 0.0) for r in report["runs"]) / 3600
    lines += ["", f"Machine: {machine.get('platform', '?')}, {machine.get('cpus', '?')} CPUs, Python "
                  f"{machine.get('python', '?')}; {cpu_h:.2f} CPU-h of evaluations and optimizer overhead in all."]
    lines += [""] + [f"- {note}" for note in report.get("notes", [])] if report.get("notes") else []
    med = report.get("medians_at_steps", {})
    checkpoints = list(next(iter(med.values()), {}))
    if checkpoints:
        lines += ["", "Median HV at steps (overhead included):", "",
                  "| optimizer | " + " | ".join(checkpoints) + " |", "|---|" + "---|" * len(checkpoints)]
        lines += [f"| {n} | " + " | ".join(f"{v:.4f}" if v is not None else "–" for v in m.values()) + " |"
                  for n, m in med.items()]
    at = report.get("at_evaluations", {})
    if at.get("counts"):
        counts = [str(k) for k in at["counts"]]
        lines += ["", "At evaluation counts (median HV / median crash share; p: one-sided Mann–Whitney U of "
                      "\"HV greater than\" each other optimizer's):", "",
                  "| optimizer | " + " | ".join(f"{k} evals" for k in counts) + " |", "|---|" + "---|" * len(counts)]
        for n, by in at["optimizers"].items():
            cells = []
            for k in counts:
                if k not in by:
                    cells.append("–")
                    continue
                ps = ", ".join(f"{m} {p:.3g}" for m, p in by[k]["p_greater"].items())
                cells.append(f"{by[k]['median_hv']:.4f} / {by[k]['median_crash_share']:.2f}" + (f" (p: {ps})" if ps else ""))
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += ["", "The paper's claims (one-sided Mann–Whitney U; budgets in laps of 8.4e3 steps):", "",
              "| claim | status | at steps | p-values |", "|---|---|---|---|"]
    for c in report.get("claims", []):
        ps = ", ".join(f"{k}: {v:.3g}" if v is not None else f"{k}: –" for k, v in c["p_values"].items()) or "–"
        lines.append(f"| ({c['claim']}) {c['text']} | {c['status']} | {c['at_steps']:.3g} | {ps} |")
    for key, title in (("with_overhead", "steps including the optimizer's overhead"),
                       ("without_overhead", "simulation steps alone")):
        lines += ["", f"Significantly best ({title}):", "", "| optimizer | from steps | to steps | grid points |",
                  "|---|---|---|---|"]
        ranges = report[key]["ranges"]
        lines += [f"| {r['optimizer']} | {r['from_steps']:.3g} | {r['to_steps']:.3g} | {r['points']} |" for r in ranges] \
            or ["| (none) | | | |"]
    return "\n".join(lines) + "\n"

