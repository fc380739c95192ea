"""The paper's claims (Sec. V), each judged held / not held / not tested on a benchmark's runs by
one-sided Mann–Whitney U tests at the step count it names."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from adaptive_mpc.tuning.benchmark.analysis import ALPHA, RunCurve, hv_at

PAPER = ("TSEMO-1-C", "TSEMO-A-C", "TSEMO-1-VDP", "TSEMO-A-VDP", "EIM-1-VDP", "NSGA-II", "MOPSO", "MOPSO-MC", "Rand",
         "Grid")
# The paper counts its budgets in evaluations, one lap each, and converts them to steps with its
# average lap; a claim is tested at those steps (a lap of the benchmark's scenario may cost more or less).
# "On average, one evaluation accounts for approximately \num{8.4e3} simulation times steps"
PAPER_STEPS_PER_EVAL = 8.4e3
# "For a small budget, i.e. until around \num{2.5e6} steps $(\sim 294 \ \mathrm{evals})$, TSEMO-A-VDP
# performs statistically significantly better than the other optimizers."
SMALL_BUDGET_EVALS = 294
# "For a medium budget of around \num{8.0e6} steps $(\sim 950 \ \mathrm{evals})$, NSGA-II is
# statistically significantly best."
MEDIUM_BUDGET_EVALS = 950
# "After around \num{1.2e7} steps $(\sim 1430 \ \mathrm{evals} )$ the median of random sampling (Rand)
# is best."
LARGE_BUDGET_EVALS = 1430


def _greater(curves: Sequence[RunCurve], a: str, b: str, steps: float) -> float | None:
    """One-sided Mann–Whitney U p-value of "a's HV exceeds b's" at ``steps`` (None without data)."""
    from scipy.stats import mannwhitneyu

    grid = np.array([steps])
    va = np.array([hv_at(c, grid)[0] for c in curves if c.optimizer == a])
    vb = np.array([hv_at(c, grid)[0] for c in curves if c.optimizer == b])
    va, vb = va[np.isfinite(va)], vb[np.isfinite(vb)]
    if not len(va) or not len(vb):
        return None
    return float(mannwhitneyu(va, vb, alternative="greater").pvalue)


def _common_end(curves: Sequence[RunCurve], names: Sequence[str]) -> float:
    """The largest step count every run of ``names`` reached."""
    ends = [c.steps[-1] for c in curves if c.optimizer in names and c.evaluations]
    return float(min(ends)) if ends else 0.0


def claims(curves: Sequence[RunCurve], alpha: float = ALPHA) -> list[dict]:
    """The paper's claims, each held / not held / not tested here, with the p-values behind it
    (one-sided Mann–Whitney U at the step count named; the paper's budgets in evaluations are
    converted with its 8.4e3 steps per lap).

    (1), (5) and (6) are the budgets above; (2) "using the adaptive VDP approach to deal with crashed
    simulations is shown to be significantly better than assigning a fixed objective function
    value"; (3) "If a fixed budget of one evaluation per iteration is used (TSEMO-1-VDP), a decrease
    in performance can be observed"; (4) "the expected improvement matrix criterion (EIM-1-VDP)
    performs worse"; (7) "All optimizers as well as random sampling quickly outperform grid search";
    (8), beyond the paper, each peer against the paper's optimizer of the highest median HV."""
    have = {c.optimizer for c in curves}
    out = []

    def verdict(pairs: list[tuple[str, str]], steps: float) -> tuple[str, dict]:
        ps = {f"{a} > {b}": _greater(curves, a, b, steps) for a, b in pairs}
        if not pairs or any(v is None for v in ps.values()):
            return "not tested", ps
        return ("held" if all(v < alpha for v in ps.values()) else "not held"), ps

    def best_at(names: list[str], steps: float, who: str, label: str, text: str) -> None:
        others = [n for n in names if n != who]
        if who not in have or not others:
            out.append({"claim": label, "text": text, "status": "not tested", "at_steps": steps, "p_values": {}})
            return
        reach = _common_end(curves, names)
        if reach < steps * (1 - 1e-9):  # the runs end before the budget the claim is about
            out.append({"claim": label, "text": text + f" (the runs end at {reach:.3g} steps)", "status": "not tested",
                        "at_steps": steps, "p_values": {}})
            return
        status, ps = verdict([(who, o) for o in others], steps)
        out.append({"claim": label, "text": text, "status": status, "at_steps": steps, "p_values": ps})

    paper = [n for n in PAPER if n in have]
    best_at(paper, SMALL_BUDGET_EVALS * PAPER_STEPS_PER_EVAL, "TSEMO-A-VDP", "1",
            f"TSEMO-A-VDP is best at small budgets (~{SMALL_BUDGET_EVALS} laps)")
    for label, text, pairs in (("2", "VDP beats the constant crash value C",
                                [("TSEMO-1-VDP", "TSEMO-1-C"), ("TSEMO-A-VDP", "TSEMO-A-C")]),
                               ("3", "adaptive batching beats one point per iteration",
                                [("TSEMO-A-VDP", "TSEMO-1-VDP"), ("TSEMO-A-C", "TSEMO-1-C")]),
                               ("4", "EIM is worse than TSEMO", [("TSEMO-1-VDP", "EIM-1-VDP")])):
        pairs = [(a, b) for a, b in pairs if a in have and b in have]
        steps = _common_end(curves, [n for pair in pairs for n in pair])
        status, ps = verdict(pairs, steps)
        out.append({"claim": label, "text": text, "status": status, "at_steps": steps, "p_values": ps})
    best_at(paper, MEDIUM_BUDGET_EVALS * PAPER_STEPS_PER_EVAL, "NSGA-II", "5",
            f"NSGA-II is best at medium budgets (~{MEDIUM_BUDGET_EVALS} laps)")
    end = _common_end(curves, paper)
    large = f"random search is best beyond ~{LARGE_BUDGET_EVALS} laps"
    if end >= LARGE_BUDGET_EVALS * PAPER_STEPS_PER_EVAL:
        best_at(paper, end, "Rand", "6", large)
    else:
        out.append({"claim": "6", "text": large, "status": "not tested", "at_steps": end, "p_values": {}})
    pairs = [(n, "Grid") for n in sorted(have - {"Grid"})] if "Grid" in have else []
    status, ps = verdict(pairs, _common_end(curves, list(have)))
    out.append({"claim": "7", "text": "everything beats Grid", "status": status,
                "at_steps": _common_end(curves, list(have)), "p_values": ps})
    peers = sorted(have - set(PAPER))
    if peers and paper:
        end = _common_end(curves, list(have))
        top = max(paper, key=lambda n: np.nanmedian([hv_at(c, np.array([end]))[0] for c in curves if c.optimizer == n]))
        for peer in peers:
            ps = {f"{peer} > {top}": _greater(curves, peer, top, end), f"{top} > {peer}": _greater(curves, top, peer, end)}
            status = ("peer better" if ps[f"{peer} > {top}"] < alpha else
                      "peer worse" if ps[f"{top} > {peer}"] < alpha else "no significant difference")
            out.append({"claim": "8", "text": f"{peer} against the best of the paper's optimizers ({top})",
                        "status": status, "at_steps": end, "p_values": ps})
    else:
        out.append({"claim": "8", "text": "the peers against the best of the paper's optimizers", "status": "not tested",
                    "at_steps": 0.0, "p_values": {}})
    return out

