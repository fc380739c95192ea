"""The runtime scheduler: situation -> preference -> one Pareto row -> weights, hot-swapped with a ramp.

At every MPC step (``update(ctx)``, or as a hook of the closed loop):

1. the situation classifier labels the step (the same rules and hysteresis as at calibration; the
   curvature signal already looks one prediction horizon ahead, so curves are seen early);
2. a change of situation is taken only after the minimum dwell time in the current one (no
   chattering);
3. the new situation's row: the table's refined schedule, where it has one for the policy's
   preferences (``ParetoTable.schedule``: each situation's row chosen in closed loop on training
   episodes, ``schedule.refine``); otherwise the preference picks live by the augmented weighted
   Chebyshev function on that situation's objectives, normalized by its own front (the rows within
   the preference's reservation levels; ``schedule.preference``), each objective taken
   pessimistically as mean + ``caution`` x its standard error over the calibration episodes (the
   caution the table's refinement chose on training episodes, else 0), so a row whose estimate
   rests on noise does not win by it; rows within ``tolerance`` (default ``NEAR_TIE``) of the best
   count as tied, and the one closest in theta to the weights in force is taken, which keeps the
   jumps of the weights small;
4. theta (log10 of the weights) ramps linearly from the weights in force to the row's over
   ``ramp_s`` with ``MPFC.set_weights`` at every step: a parameter update, never a rebuild
   (``instant`` switches at once, for comparison).

It never raises into the control loop: a situation the table does not know, or a preference it
cannot apply, holds the weights in force and records a warning in the decision.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptive_mpc.control.weights import THETA_MAX, THETA_MIN, Weights, theta_to_weights, weights_to_theta
from adaptive_mpc.errors import InputError
from adaptive_mpc.schedule.policy import Preference, SituationPolicy, WorldPolicy, load_policy
from adaptive_mpc.schedule.preference import acceptable, select_row
from adaptive_mpc.schedule.supervisor import Supervisor, safe_row
from adaptive_mpc.schedule.table import ParetoTable, load_table, shipped_tables_dir, worst_margin
from adaptive_mpc.sim.situations import DERIVED_FROM, SIGNALS, ContextSignals, SituationClassifier
from adaptive_mpc.sim.world import StepContext

RAMP_S = 1.0
DWELL_S = 2.0
#: rows whose achievement is within this of the best count as equal, and the one closest in theta to
#: the weights in force is taken: a smaller jump of the weights at nearly no cost in the preference.
#: Small, because fronts can be flat in a preference's achievement: the largest value that ties at
#: most a tenth of every shipped situation front's candidates, on a grid of 1, 2, 3, 5, 8 x 10^k
#: (on the re-evaluated highway table 0.005 tied 23 of the 54 rows of the "follow" front, 0.02 27,
#: and with 0.02 an earlier tour lost to its best fixed rows, CHANGELOG.md, Scheduling; with the
#: margin reservation that front has 52 candidates and 0.001 ties 12, 0.0005 7, 0.0003 at most 5).
#: Live selection only: a refined schedule's rows are not chosen by it
NEAR_TIE = 0.0003


class SchedulerError(InputError):
    """Tables and policy that cannot be scheduled together; the message names what is missing."""


@dataclass(frozen=True)
class Decision:
    """What the scheduler put in force for one step, and why."""

    theta: np.ndarray
    weights: Weights
    situation: str
    row: int
    ramp_progress: float  # 0 at a switch, 1 once the row's theta is in force
    why: str
    switched: bool = False  # a new situation (and its row) was taken at this step, the start included
    supervisor: str = ""  # the anomaly the supervisor holds the safe row for ("" when it does not)
    intervention: bool = False  # the supervisor took the safe row at this step

    @property
    def named_weights(self) -> dict[str, float]:
        """The weights in force by name (``q_xy``, ``q_psi``, ``q_a``, ``r_a``, ``r_omega``, ``r_v``,
        ``p_xy``, ``p_psi``, ``p_a``): what a foreign controller applies."""
        return self.weights.as_dict()

    def to_dict(self) -> dict:
        """The decision as plain data (JSON-ready)."""
        return {"theta": [float(v) for v in self.theta], "weights": self.named_weights, "situation": self.situation,
                "row": self.row, "ramp_progress": self.ramp_progress, "why": self.why, "switched": self.switched,
                "supervisor": self.supervisor, "intervention": self.intervention}


class Scheduler:
    """Picks and ramps the MPFC's weights from per-scenario Pareto tables by situation."""

    def __init__(self, tables: Mapping[str, ParetoTable], policy: SituationPolicy, ramp_s: float = RAMP_S,
                 dwell_s: float = DWELL_S, instant: bool = False, tolerance: float = NEAR_TIE,
                 refined: bool = True, caution: float | None = None,
                 choices: Mapping[str, Mapping[str, int]] | None = None, supervise: bool = True,
                 on_weights: Callable[[dict[str, float]], None] | None = None):
        """``refined`` False: select live even where a table has a refined schedule; ``caution``:
        the multiple of the standard error added to each objective in live selection (default: the
        one the table's refinement chose, else 0); ``choices``: {kind: {situation: row}}, rows given
        explicitly for some situations (they take precedence over the refined schedule); ``supervise``:
        a ``Supervisor`` watches every step and reverts to the table's safe row on an anomaly;
        ``on_weights``: called with the named weights (``Decision.named_weights``) whenever those in
        force change — how a controller other than the project's MPFC gets them (without it, the
        step context's ``mpfc.set_weights`` is called at every step)."""
        if not (ramp_s > 0 and dwell_s >= 0 and 0 <= tolerance < 1):
            raise SchedulerError(f"ramp_s must be > 0, dwell_s >= 0 and tolerance in [0, 1), got {ramp_s}, {dwell_s} "
                                 f"and {tolerance}")
        if caution is not None and not (0 <= caution <= 100):
            raise SchedulerError(f"caution must be in [0, 100], got {caution}")
        self.tables = dict(tables)
        self.sources: dict[str, str] = {kind: f"the {kind} table" for kind in self.tables}  # for messages
        self.policy = policy
        self.ramp_s, self.dwell_s, self.instant, self.tolerance = ramp_s, dwell_s, instant, tolerance
        self.refined, self.caution = refined, caution
        for kind, table in self.tables.items():
            _check(kind, table, policy.for_world(kind))
        self.choices: dict[str, dict[str, int]] = {}  # the rows by situation that are not selected live
        for kind, table in self.tables.items():
            world = policy.for_world(kind)
            mine = dict(table.schedule.rows) if refined and refined_for(table, world) else {}
            for name, row in (choices or {}).get(kind, {}).items():
                if name not in world.names or not 0 <= row < len(table.rows):
                    raise SchedulerError(f"choices: {kind} has no situation {name!r} or no row {row}")
                mine[name] = int(row)
            self.choices[kind] = mine
        self.kind: str | None = None
        self.situation: str | None = None
        self.row = -1
        self._classifier: SituationClassifier | None = None
        self._theta_from = self._theta_to = None
        self._t_switch = -np.inf
        self._settled: tuple[np.ndarray, Weights] | None = None  # theta and weights once a ramp has ended
        self.warnings: list[str] = []
        self.supervisor = Supervisor() if supervise else None
        self.safe_rows = {kind: safe_row(table) for kind, table in self.tables.items()}
        self._limits: dict[str, float] = {}  # the crash limit of lateral error by kind (check_scenario)
        self._hold_until = -np.inf  # the supervisor holds the safe row until then
        self._release = False
        #: every time the supervisor took the safe row: t_s, kind, row, reason, severe
        self.interventions: list[dict] = []
        self.on_weights = on_weights
        self._sent: np.ndarray | None = None  # the theta last handed to on_weights
        self._signals_checked: set[str] = set()  # the kinds whose rules' signals were checked

    @classmethod
    def from_files(cls, tables_dir: str | Path | None = None, policy_path: str | Path | None = None,
                   scenario_hashes: Mapping[str, str] | None = None, **kwargs) -> Scheduler:
        """Tables ``<kind>.json`` from ``tables_dir`` (default: the shipped ones) for every world the
        policy names that has one, each checked against ``scenario_hashes[kind]`` when given."""
        tables_dir = shipped_tables_dir() if tables_dir is None else Path(tables_dir)
        if not tables_dir.is_dir():
            raise SchedulerError(f"{tables_dir}: no such directory of Pareto tables")
        policy, digests = load_policy(policy_path)
        tables = {}
        for kind, digest in digests.items():
            path = tables_dir / f"{kind}.json"
            if path.is_file():
                tables[kind] = load_table(path, (scenario_hashes or {}).get(kind))
                if tables[kind].policy_hash != digest:
                    raise SchedulerError(f"{path} was calibrated with other {kind} situation rules than "
                                         f"{policy_path or 'the policy'} (policy_hash differs): calibrate it again")
        if not tables:
            raise SchedulerError(f"no table ({', '.join(f'{kind}.json' for kind in digests)}) in {tables_dir}")
        scheduler = cls(tables, policy, **kwargs)
        scheduler.sources = {kind: str(tables_dir / f"{kind}.json") for kind in tables}
        return scheduler

    def check_scenario(self, scenario, scenario_hash: str, allow_stale: bool = False,
                       path: str | None = None) -> None:
        """Refuse to schedule ``scenario`` (a vehicle scenario and the SHA-256 of its file) from a
        table made for another MPC configuration, or for another scenario or another version of its
        file; ``allow_stale`` downgrades the latter to a warning (e.g. another track of the same
        kind, scheduled by situation from the calibrated track's table). ``path``: how the
        scenario was given (its file), for the message."""
        kind = scenario.kind
        if kind not in self.tables:
            raise SchedulerError(f"no table for scenario kind {kind!r} (scenario {scenario.id!r}); tables: "
                                 f"{', '.join(self.tables)}")
        self._limits[kind] = scenario.crash.e_lat_max_m
        table, source = self.tables[kind], self.sources[kind]
        c = scenario.controller
        mine = {"sample_time_s": c.sample_time_s, "horizon_steps": c.horizon_steps, "solver": c.solver}
        theirs = table.controller.model_dump() if table.controller is not None else {}
        if mine != theirs:
            diff = ", ".join(f"{k} {theirs.get(k)!r} vs {v!r}" for k, v in mine.items() if theirs.get(k) != v)
            raise SchedulerError(f"{source} was tuned for another MPC than scenario {scenario.id!r} runs "
                                 f"(table vs scenario: {diff}): calibrate it for this controller")
        if table.scenario_id != scenario.id or table.scenario_hash != scenario_hash:
            what = (f"scenario {table.scenario_id!r}" if table.scenario_id != scenario.id else
                    f"another version of scenario {scenario.id!r} (scenario_hash {table.scenario_hash[:12]}…, "
                    f"the file's {scenario_hash[:12]}…)")
            if not allow_stale:
                target = path or scenario.id
                raise SchedulerError(f"{source} was made for {what}: calibrate this one (adaptive-mpc calibrate "
                                     f"--scenario {target} --out DIR/{kind}.json, then --tables DIR), or schedule "
                                     "it by situation from this table with --allow-stale (warns)")
            self._warn(f"scheduling scenario {scenario.id!r} from {source}, made for {what} (allow_stale)")

    # -- switching scenarios -------------------------------------------------------------------------
    def use(self, kind: str) -> None:
        """Schedule from ``kind``'s table from the next step on (a mission's leg boundary)."""
        if kind not in self.tables:
            raise SchedulerError(f"no table for scenario kind {kind!r}; tables: {', '.join(self.tables)}")
        self.kind = kind
        self._classifier = SituationClassifier(self.policy.for_world(kind))
        self.situation, self.row = None, -1
        self._hold_until, self._release = -np.inf, False
        if self.supervisor is not None:
            self.supervisor.reset()
            self.supervisor.e_lat_max_m = self._limits.get(kind, self.supervisor.e_lat_max_m)

    # -- the control loop ----------------------------------------------------------------------------
    def __call__(self, ctx: StepContext) -> None:
        self.update(ctx)

    def update(self, ctx: StepContext) -> Decision:
        """Classify, decide and put the weights for step ``ctx.k`` in force (``on_weights``, else
        ``ctx.mpfc.set_weights``); the ``Decision`` says which and why."""
        if self._classifier is None:
            raise SchedulerError("call use(kind) before the first update")
        signals = ContextSignals(ctx)
        label = self._classifier.update(signals)
        if self.kind not in self._signals_checked:
            self._check_signals(ctx, signals)
        held = self._supervise(ctx, label)
        if held is not None:
            return held
        why, switched = "", False
        first = self.situation is None
        release, self._release = self._release, False
        if first or release or (label != self.situation and ctx.t_s - self._t_switch >= self.dwell_s):
            row = self._pick(label, ctx)
            if row is None:
                why = f"situation {label!r} has no scheduled row: holding the weights in force"
                self._warn(why)
                if first:  # nothing scheduled yet: hold the controller's own weights (else the safe row's)
                    held = (np.clip(weights_to_theta(Weights.from_vector(ctx.mpfc.weights)), THETA_MIN, THETA_MAX)
                            if ctx.mpfc is not None else
                            np.array(self.tables[self.kind].rows[self.safe_rows[self.kind]].theta))
                    self._theta_from = self._theta_to = held
                    self._t_switch, self._settled = ctx.t_s, None
            else:
                theta_to = np.array(self.tables[self.kind].rows[row].theta)
                now = self._theta_now(ctx.t_s) if not first else theta_to
                why = (f"start in {label!r}: row {row}" if first else
                       f"supervisor released: {label!r} row {row}" if release else
                       f"{self.situation!r} -> {label!r}: row {self.row} -> {row}")
                self.situation, self.row, switched = label, row, True
                self._theta_from, self._theta_to, self._t_switch, self._settled = now, theta_to, ctx.t_s, None
        elif label != self.situation:
            why = f"{label!r} seen, {self.situation!r} held for its dwell time"
        progress = self._progress(ctx.t_s)
        if self._settled is not None:  # the row's weights in force: nothing to compute until the next switch
            theta, weights = self._settled
        else:
            theta = self._theta_from + progress * (self._theta_to - self._theta_from)
            weights = theta_to_weights(theta)
            if progress >= 1.0:
                self._settled = (theta, weights)
        self._apply(ctx, theta, weights)
        return Decision(theta, weights, self.situation, self.row, progress, why, switched)

    def _apply(self, ctx: StepContext, theta: np.ndarray, weights: Weights) -> None:
        """Put the weights in force: through ``on_weights`` where they changed, else the step
        context's controller."""
        if self.on_weights is not None:
            if self._sent is None or not np.array_equal(self._sent, theta):
                self._sent = np.array(theta, dtype=float)
                self.on_weights(weights.as_dict())
        elif ctx.mpfc is not None:
            ctx.mpfc.set_weights(weights)

    def _check_signals(self, ctx: StepContext, signals: ContextSignals) -> None:
        """Once per world: warn for every rule whose signal the step context does not carry (the
        situation it names would never be detected), and for names in ``ctx.signals`` that are no
        signal (a misspelling)."""
        self._signals_checked.add(self.kind)
        world = self.policy.for_world(self.kind)
        for rule in world.rules:
            if math.isnan(signals[rule.signal]):
                self._warn(f"the step context has no signal {rule.signal!r} (in this loop: "
                           f"{DERIVED_FROM.get(rule.signal, rule.signal)}; or StepContext(signals={{{rule.signal!r}: "
                           f"...}})): rule {rule.name!r} cannot fire, so situation {rule.name!r} is never detected")
        unknown = sorted(set(ctx.signals or {}) - set(SIGNALS))
        if unknown:
            self._warn(f"StepContext.signals {', '.join(map(repr, unknown))}: not a signal ({', '.join(SIGNALS)}); "
                       "ignored")

    def _supervise(self, ctx: StepContext, label: str) -> Decision | None:
        """The supervisor's step (``schedule.supervisor``): on an anomaly the safe row — at once
        for a severe one, ramped otherwise — held for ``hold_s`` after the last anomaly; None where
        it leaves the step to the scheduler (releasing a hold makes the next choice a switch)."""
        if self.supervisor is None or self.situation is None:
            return None
        anomaly = self.supervisor.check(ctx, ctx.t_s - self._t_switch)
        holding = ctx.t_s < self._hold_until
        if anomaly is None:
            if not holding:
                if np.isfinite(self._hold_until):  # the hold has just ended
                    self._hold_until, self._release = -np.inf, True
                return None
            reason = "holding the safe row"
        else:
            reason = anomaly.reason
            self._hold_until = ctx.t_s + self.supervisor.hold_s
        safe = self.safe_rows[self.kind]
        onset = anomaly is not None and (not holding or self.row != safe)
        if onset or (anomaly is not None and anomaly.severe and self._progress(ctx.t_s) < 1.0):
            theta_safe = np.array(self.tables[self.kind].rows[safe].theta)
            now = theta_safe if anomaly.severe else self._theta_now(ctx.t_s)
            self._theta_from, self._theta_to, self._t_switch, self._settled = now, theta_safe, ctx.t_s, None
            if onset:
                self.interventions.append({"t_s": ctx.t_s, "kind": self.kind, "from_row": self.row, "row": safe,
                                           "reason": anomaly.reason, "severe": anomaly.severe})
            self.row = safe
        self.situation = label
        # at once (a severe anomaly): the safe row's weights are in full from this step
        progress = 1.0 if np.array_equal(self._theta_from, self._theta_to) else self._progress(ctx.t_s)
        theta = self._theta_from + progress * (self._theta_to - self._theta_from)
        weights = theta_to_weights(theta)
        self._apply(ctx, theta, weights)
        return Decision(theta, weights, label, safe, progress, f"supervisor: {reason} -> safe row {safe}", onset,
                        reason, onset)

    def caution_for(self, kind: str) -> float:
        """The caution of live selection from ``kind``'s table."""
        if self.caution is not None:
            return self.caution
        schedule = self.tables[kind].schedule
        return schedule.caution if schedule is not None else 0.0

    def _pick(self, situation: str, ctx: StepContext) -> int | None:
        table = self.tables[self.kind]
        pref = self.policy.for_world(self.kind).preferences.get(situation)
        if pref is None or situation not in table.situations:
            return None
        if situation in self.choices[self.kind]:
            return self.choices[self.kind][situation]
        current = self._theta_now(ctx.t_s) if self._theta_to is not None else None
        return select_live(table, situation, pref, self.caution_for(self.kind), current, self.tolerance)

    def _progress(self, t_s: float) -> float:
        if self.instant:
            return 1.0
        return float(np.clip((t_s - self._t_switch) / self.ramp_s, 0.0, 1.0))

    def _theta_now(self, t_s: float) -> np.ndarray:
        a = self._progress(t_s)
        return self._theta_from + a * (self._theta_to - self._theta_from)

    def _warn(self, text: str) -> None:
        if not self.warnings or self.warnings[-1] != text:
            self.warnings.append(text)
            warnings.warn(text, stacklevel=3)


def candidate_front(table: ParetoTable, situation: str, preference: Preference) -> tuple[list[int], np.ndarray]:
    """The rows a preference chooses among in ``situation`` and their objectives there: the rows of
    the situation's front within the preference's reservation levels (all of them when none is),
    and of those the rows that keep its ``min_margin`` under every perturbation the table measured
    (all of them when none does, or the table measured none)."""
    rows, y = table.situation_front(situation)
    ok = acceptable(y, preference.reservation_vector(table.objective_names))
    if preference.min_margin is not None:
        margins = [worst_margin(table.rows[r].robustness) for r in rows]
        robust = ok & np.array([m is not None and m >= preference.min_margin for m in margins], dtype=bool)
        if robust.any():
            ok = robust
    return [r for r, keep in zip(rows, ok, strict=True) if keep], y[ok]


def pessimistic_front(table: ParetoTable, situation: str, preference: Preference,
                      caution: float) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The candidate front (``candidate_front``): its rows, their mean objectives and those taken
    pessimistically, mean + ``caution`` x standard error (what live selection ranks; normalize
    by the means' front)."""
    rows, y = candidate_front(table, situation, preference)
    return rows, y, (y + caution * table.situation_se(situation, rows) if caution > 0 and rows else y)


def select_live(table: ParetoTable, situation: str, preference: Preference, caution: float = 0.0,
                current_theta: np.ndarray | None = None, tolerance: float = NEAR_TIE) -> int | None:
    """The row a preference picks in ``situation`` (``Scheduler``'s live selection): on the
    candidate front, objectives as mean + ``caution`` x standard error, normalized by the front of
    the means; near ties broken towards ``current_theta``. None: no candidate."""
    rows, y, pessimistic = pessimistic_front(table, situation, preference, caution)
    if not rows:
        return None
    thetas = np.array([table.rows[i].theta for i in rows])
    return rows[select_row(pessimistic, preference.importance, preference.aspiration, thetas, current_theta,
                           tolerance, front=y)]


def refined_for(table: ParetoTable, world: WorldPolicy) -> bool:
    """Whether ``table``'s refined schedule was made for ``world``'s preferences."""
    return table.schedule is not None and table.schedule.preferences == world.preferences_digest()


def _check(kind: str, table: ParetoTable, situations: WorldPolicy) -> None:
    """Refuse a table and policy that cannot be scheduled together, naming what is missing. The
    table may be any scenario's of the kind (one's own track's table as ``<kind>.json``): its
    situations must be the world's, labelled by the same rules (``policy_hash``)."""
    if table.policy_hash is not None and table.policy_hash != situations.detection_digest():
        raise SchedulerError(f"the {kind} table (scenario {table.scenario_id!r}) was calibrated with other {kind} "
                             "situation rules than the policy's (policy_hash differs): calibrate it again")
    missing = [name for name in situations.names if name not in situations.preferences]
    if missing:
        raise SchedulerError(f"the policy gives no preference for {kind} situation(s) {', '.join(missing)}")
    unknown = [name for name in situations.names if name not in table.situations]
    if unknown:
        raise SchedulerError(f"the {kind} table has no objectives for situation(s) {', '.join(unknown)}: "
                             "calibrate it with this policy")
    if not table.rows:
        raise SchedulerError(f"the {kind} table has no rows")
