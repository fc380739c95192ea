"""Why the scheduler takes the row it takes in a situation: ``adaptive-mpc table show --situation``.

The same candidates and numbers as the scheduler's selection (``scheduler.candidate_front``,
``select_live``): the situation's front, the rows left out by the preference's reservation levels
or its ``min_margin`` (and why), each candidate's score on the front's scale (0 its ideal, 1 its
nadir; objectives as mean + caution x standard error, as live selection takes them), the near ties,
and the row in force: the table's refined schedule where it was made for these preferences, else
the live choice.
"""

from __future__ import annotations

import numpy as np

from adaptive_mpc.schedule.policy import WorldPolicy
from adaptive_mpc.schedule.preference import achievement, normalize_by_front, situation_score
from adaptive_mpc.schedule.selection import NEAR_TIE, pessimistic_front, refined_for, select_live
from adaptive_mpc.schedule.table import ParetoTable, worst_margin


def situation_view(table: ParetoTable, situation: str, world: WorldPolicy, caution: float | None = None,
                   tolerance: float = NEAR_TIE) -> dict:
    """The rows of ``situation``'s front (and the row in force, where it is not on it), candidates
    first by score, then the rows left out with the reason; the preference, the caution, the
    choice and how it was made. Plain data (JSON-ready)."""
    pref = world.preferences.get(situation)
    names, units = table.objective_names, table.objective_units
    if caution is None:
        caution = table.schedule.caution if table.schedule is not None else 0.0
    shown = [i for i, r in enumerate(table.rows) if situation in r.fronts]
    rows_all, y_all = table.situation_front(situation)
    view = {"situation": situation, "caution": caution, "tolerance": tolerance,
            "preference": pref.model_dump() if pref is not None else None, "choice": None, "rows": []}
    if pref is None:
        view["choice"] = {"row": None, "how": "none", "reason": f"the policy gives no preference for {situation!r}"}
        return _rows(view, table, situation, shown, {}, {}, set())
    cand, y, pessimistic = pessimistic_front(table, situation, pref, caution)
    score, ties = {}, set()
    if cand:
        normalized = normalize_by_front(pessimistic, y)
        s = situation_score(normalized, pref.importance, pref.aspiration)
        a = achievement(normalized, pref.importance, pref.aspiration)
        score = {r: float(v) for r, v in zip(cand, s, strict=True)}
        ties = {r for r, v in zip(cand, a, strict=True) if v <= a.min() + tolerance}
    # why a row of the front is not a candidate
    level = pref.reservation_vector(names)
    excluded = {}
    by_row = dict(zip(rows_all, y_all, strict=True))
    for i in shown:
        if i in score or i not in by_row:
            continue
        over = [f"{n} {v:.3g} > {lv:g} {u}" for n, u, v, lv in zip(names, units, by_row[i], level, strict=True)
                if v > lv]
        m = worst_margin(table.rows[i].robustness)
        excluded[i] = ("; ".join(over) if over else "robustness not measured" if m is None else
                       f"worst margin {m:.2f} < {pref.min_margin:g}")
    live = select_live(table, situation, pref, caution, None, tolerance)
    reservation = ", ".join(f"{n} <= {v:g} {u}" for n, u, v in zip(names, units, level, strict=True) if np.isfinite(v))
    within = []
    if reservation:
        within.append(f"within {reservation}")
    if pref.min_margin is not None:
        within.append(f"keeping a margin >= {pref.min_margin:g} under every perturbation measured")
    importance = ", ".join(f"{n} {w:g}" for n, w in zip(names, pref.importance, strict=True))
    live_reason = (f"live selection: the best score by importance ({importance}) among {len(cand)} candidate(s)"
                   + (f" ({'; '.join(within)})" if within else "")
                   + (f", objectives as mean + {caution:g} x SE" if caution > 0 else ""))
    if len(ties) > 1:
        live_reason += (f"; near ties within {tolerance:g}: rows {', '.join(map(str, sorted(ties)))} (at run time the "
                        "one nearest the weights in force)")
    if refined_for(table, world) and situation in table.schedule.rows:
        sch = table.schedule
        row = sch.rows[situation]
        eps = f"{len(sch.episodes)} training episode(s)" if sch.episodes else "the training run"
        start = f" against {sch.start_score:.4f} for the live choices" if sch.start_score is not None else ""
        view["choice"] = {"row": row, "how": "refined", "live_row": live,
                          "reason": f"refined schedule: chosen in closed loop on {eps} (training score {sch.score:.4f}"
                                    f"{start}); the live selection would take row {live}"}
    else:
        view["choice"] = {"row": live, "how": "live", "reason": live_reason}
        if table.schedule is not None and situation in table.schedule.rows:
            view["choice"]["reason"] += "; the table's refined schedule was made for other preferences"
    view["live_reason"] = live_reason
    chosen = view["choice"]["row"]
    if chosen is not None and chosen not in shown:
        shown.append(chosen)
    return _rows(view, table, situation, shown, score, excluded, ties)


def _rows(view: dict, table: ParetoTable, situation: str, shown: list[int], score: dict, excluded: dict,
          ties: set) -> dict:
    order = sorted(shown, key=lambda i: (i not in score, score.get(i, 0.0), i))
    for i in order:
        row = table.rows[i]
        sit = row.situations[situation]
        view["rows"].append({
            "row": i, "theta": row.theta, "objectives": sit.objectives, "se": sit.se, "time_share": sit.time_share,
            "margin": worst_margin(row.robustness), "score": score.get(i), "candidate": i in score,
            "excluded": excluded.get(i), "tied": i in ties, "chosen": i == view["choice"]["row"]})
    return view
