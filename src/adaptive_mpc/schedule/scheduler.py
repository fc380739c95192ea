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
   (``instant`` switches at once, for comparison). With an ``on_weights`` callback instead (a
   controller other than the project's MPFC) the weights are handed over only when they change:
   at the first step, then at every step of a ramp after the switch step, nothing while a row's
   weights stay in force (``Scheduler``).

It never raises into the control loop: a situation the table does not know, or a preference it
cannot apply, holds the weights in force and records a warning in the decision.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from adaptive_mpc.control.weights import THETA_MAX, THETA_MIN, Weights, theta_to_weights, weights_to_theta
from adaptive_mpc.errors import InputError
from adaptive_mpc.schedule.decision import Decision
from adaptive_mpc.schedule.policy import SituationPolicy, WorldPolicy, load_policy
from adaptive_mpc.schedule.selection import NEAR_TIE, refined_for, select_live, waived_margins
from adaptive_mpc.schedule.supervisor import Supervisor, safe_row
from adaptive_mpc.schedule.table import ParetoTable, load_table, shipped_tables_dir
from adaptive_mpc.sim.situations import DERIVED_FROM, SIGNALS, ContextSignals, SituationClassifier
from adaptive_mpc.sim.world import StepContext

RAMP_S = 1.0
DWELL_S = 2.0


class SchedulerError(InputError):
    """Tables and policy that cannot be scheduled together; the message names what is missing."""


class Scheduler:
    """Picks and ramps the MPFC's weights from per-scenario Pareto tables by situation.

    A hook of the closed loop (``sim.loop``): called with each step's ``StepContext`` before the
    MPC step, it labels the situation, decides the row and puts its weights in force; ``use(kind)``
    first names the table to schedule from. ``Scheduler.from_files()`` loads the shipped tables
    and policy.

    **Where the weights go.** Without ``on_weights``, ``ctx.mpfc.set_weights(weights)`` at every
    step (a parameter update of the MPFC, never a rebuild; nothing where ``ctx.mpfc`` is None).
    With ``on_weights``, the step context's controller is left alone and ``on_weights(named)`` is
    called from within ``update`` (so before that step's MPC solve), with one argument: a new dict
    {name: weight} of the nine weights in force (``Decision.named_weights``: ``q_xy``, ``q_psi``,
    ``q_a``, ``r_a``, ``r_omega``, ``r_v``, ``p_xy``, ``p_psi``, ``p_a``); its return value is
    ignored. It fires exactly when the theta in force differs from the one last handed over:

    - at the first step, and the first after each ``use(kind)`` (the start row's weights, in
      full: a run or a leg starts without a ramp);
    - during a ramp at every MPC step, with that step's interpolated weights. A ramp starts from
      the weights in force at the switch step, so a switch from settled weights hands nothing over
      at the switch step itself; then one call per step until the row's weights are in full,
      about ``ramp_s`` / the sample time calls (4 at 1 s and 0.25 s, 10 at 1 s and 0.1 s), the
      last with the row's own weights;
    - with ``instant``, once per switch, at the switch step;
    - on a supervisor intervention (``schedule.supervisor``): once with the safe row's weights for a
      severe anomaly, at every step of the ramp for a mild one;
    - never while a row's weights stay in force, while a change of situation waits out the dwell,
      or on a switch whose new row has the weights already in force.

    Args:
        tables: the Pareto tables by scenario kind (``"urban"``, ``"highway"``, ``"parking"``).
        policy: the situation rules and preferences of every world (``load_policy``).
        ramp_s: the time [s] over which theta ramps linearly to a new row's (> 0).
        dwell_s: the minimum time [s] in a situation before a change is taken (>= 0).
        instant: switch to a new row's weights at once (no ramp), for comparison.
        tolerance: in live selection, rows within this of the best achievement count as tied and
            the one closest in theta to the weights in force is taken (in [0, 1)).
        refined: False: select live even where a table has a refined schedule for the policy's
            preferences.
        caution: the multiple of the standard error added to each objective in live selection
            (in [0, 100]; None: the one the table's refinement chose, else 0).
        choices: {kind: {situation: row}}, rows given explicitly for some situations (they take
            precedence over the refined schedule).
        supervise: a ``Supervisor`` watches every step and reverts to the table's safe row on an
            anomaly.
        on_weights: a callback that receives the named weights when those in force change (above):
            how a controller other than the project's MPFC gets them.

    Raises:
        SchedulerError: settings out of range; a table and the policy that cannot be scheduled
            together (other situation rules, a situation without a preference or without
            objectives in the table, a table without rows); a choice of an unknown situation or row.
    """

    def __init__(self, tables: Mapping[str, ParetoTable], policy: SituationPolicy, ramp_s: float = RAMP_S,
                 dwell_s: float = DWELL_S, instant: bool = False, tolerance: float = NEAR_TIE,
                 refined: bool = True, caution: float | None = None,
                 choices: Mapping[str, Mapping[str, int]] | None = None, supervise: bool = True,
                 on_weights: Callable[[dict[str, float]], None] | None = None):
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
        self.warnings: list[str] = []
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
        self._selection_told: set[str] = set()  # the kinds whose selection was warned about (_warn_selection)

    @classmethod
    def from_files(cls, tables_dir: str | Path | None = None, policy_path: str | Path | None = None,
                   scenario_hashes: Mapping[str, str] | None = None, **kwargs) -> Scheduler:
        """A scheduler of the tables ``<kind>.json`` in a directory, for every world of the policy
        that has one there.

        Args:
            tables_dir: the tables' directory (default: the shipped ones, ``shipped_tables_dir``).
            policy_path: the situation policy file (default: the shipped ``situations.toml``).
            scenario_hashes: {kind: SHA-256 of the scenario file} each table must have been made
                from (``load_scenario``'s second value); a kind not in it is not checked.
            **kwargs: the constructor's settings (``ramp_s``, ``dwell_s``, ``on_weights``, ...).

        Returns:
            The scheduler; ``use(kind)`` before its first step.

        Raises:
            SchedulerError: no such directory, no table of the policy's worlds in it, a table
                calibrated with other situation rules than the policy, or the constructor's
                refusals.
            TableError: a table that does not load, or was made from another scenario file than
                ``scenario_hashes`` names.
            PolicyError: a policy file that does not load.
        """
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
        """Refuse to schedule a scenario from a table that was not made for it; take its crash
        limit of lateral error for the supervisor.

        Args:
            scenario: a driving scenario (``load_scenario``'s first value).
            scenario_hash: the SHA-256 (64 hex digits) of its file (``load_scenario``'s second).
            allow_stale: a table made for another scenario of the kind, or another version of its
                file, is only warned about (e.g. another track of the same kind, scheduled by
                situation from the calibrated track's table).
            path: how the scenario was given (its file), for the message.

        Raises:
            SchedulerError: no table for the scenario's kind; a table tuned for another MPC
                (sample time, horizon, solver); without ``allow_stale``, a table made for another
                scenario or another version of its file.
        """
        kind = scenario.kind
        if kind not in self.tables:
            raise SchedulerError(f"no table for scenario kind {kind!r} (scenario {scenario.id!r}); tables: "
                                 f"{', '.join(self.tables)}")
        self._limits[kind] = scenario.crash.e_lat_max_m
        self._warn_selection(kind)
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
        """Schedule from a kind's table from the next step on (also a mission's leg boundary): the
        situation is classified afresh and the next step is a start.

        Args:
            kind: a scenario kind the scheduler has a table for.

        Raises:
            SchedulerError: no table for ``kind``.
        """
        if kind not in self.tables:
            raise SchedulerError(f"no table for scenario kind {kind!r}; tables: {', '.join(self.tables)}")
        self.kind = kind
        self._warn_selection(kind)
        self._classifier = SituationClassifier(self.policy.for_world(kind))
        self.situation, self.row = None, -1
        self._hold_until, self._release = -np.inf, False
        if self.supervisor is not None:
            self.supervisor.reset()
            self.supervisor.e_lat_max_m = self._limits.get(kind, self.supervisor.e_lat_max_m)

    # -- the control loop ----------------------------------------------------------------------------
    def __call__(self, ctx: StepContext) -> None:
        """The scheduler as a hook of the closed loop: ``update(ctx)``, its decision dropped.

        Args:
            ctx: the step's context.
        """
        self.update(ctx)

    def update(self, ctx: StepContext) -> Decision:
        """Classify the step, decide the row and put the weights for step ``ctx.k`` in force
        (through ``on_weights`` where they changed, else ``ctx.mpfc.set_weights``). Never raises
        into the control loop for what it cannot schedule: it holds the weights in force and
        records a warning (``warnings``).

        Args:
            ctx: the step's context; its ``t_s`` [s] clocks the dwell and the ramp.

        Returns:
            What is in force at this step and why.

        Raises:
            SchedulerError: ``use(kind)`` was not called first.
        """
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

    @property
    def selection(self) -> dict[str, str]:
        """How each kind's rows are chosen: ``"refined"`` where its table's refined schedule for the
        policy's preferences is in force for every situation, ``"partly refined"`` where it names
        only some (the others select live), ``"live"`` where every situation selects live."""
        out = {}
        for kind, table in self.tables.items():
            world = self.policy.for_world(kind)
            if not (self.refined and refined_for(table, world)):
                out[kind] = "live"
            else:
                out[kind] = "refined" if set(world.names) <= set(table.schedule.rows) else "partly refined"
        return out

    def _warn_selection(self, kind: str) -> None:
        """Once per kind (at ``check_scenario`` or the first ``use``): say where the selection is not
        what the settings ask: a refined schedule made for other preferences (every situation of
        the kind then selects live), a margin that no row keeps."""
        if kind in self._selection_told:
            return
        self._selection_told.add(kind)
        table, world = self.tables[kind], self.policy.for_world(kind)
        if self.refined and table.schedule is not None and not refined_for(table, world):
            self._warn(f"the {kind} table's refined schedule was made for other {kind} preferences: every {kind} "
                       "situation selects live (adaptive-mpc refine makes one for these)")
        waived = waived_margins(table, world)
        unmeasured = [name for name, best in waived.items() if best is None]
        kept = {name: best for name, best in waived.items() if best is not None}
        if unmeasured:
            self._warn(f"{kind}: the table measured no robustness, so the min_margin of {', '.join(unmeasured)} is "
                       "waived (adaptive-mpc refine measures it)")
        if kept:
            self._warn(f"{kind}: no row keeps the min_margin of " + ", ".join(
                f"{name} ({world.preferences[name].min_margin:g}; the best keeps {best:.2f})"
                for name, best in kept.items()) + ", so it is waived there")

    def caution_for(self, kind: str) -> float:
        """The caution of live selection from a kind's table.

        Args:
            kind: a scenario kind the scheduler has a table for.

        Returns:
            The multiple of the standard error added to each objective: the constructor's
            ``caution``, else the table's refinement's, else 0.

        Raises:
            KeyError: no table for ``kind``.
        """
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
