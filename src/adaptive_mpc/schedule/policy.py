"""The scheduler's policy: what matters in each situation (``preferences`` of the policy file).

The situations themselves (rules, hysteresis, the classifier) are the simulation's
(``sim.situations``); a world's policy is its situations plus a preference for each of them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import Field, model_validator

from adaptive_mpc.inputs import StrictModel, read_toml
from adaptive_mpc.sim.objectives import N_OBJECTIVES, OBJECTIVE_NAMES
from adaptive_mpc.sim.situations import PolicyError, WorldSituations, policy_path, validate_policy


class Preference(StrictModel):
    """What matters in a situation: importance weights on the normalized objectives (J1 speed error,
    J2 lateral error, J3 acceleration; larger = matters more), optionally an aspiration point in
    the front's normalized objectives (0 = the front's best, 1 = its worst), and optionally
    reservation levels: the worst acceptable value of an objective in its own unit (e.g.
    ``{ J1 = 1.0 }``: at most 1 m/s RMS speed error); rows beyond them are not chosen while any
    row of the front meets them all, and the front is normalized over the rows that do. And
    optionally a reservation on robustness, ``min_margin``: the worst lateral margin (1 - max
    |e_lat| / the crash limit, ``table.worst_margin``) a row must keep under every standard
    perturbation its table measured; among the rows within the reservation levels, those below it
    (or that crashed under one) are not chosen while any meets it."""

    importance: list[Annotated[float, Field(ge=0, le=1e6)]] = Field(min_length=N_OBJECTIVES, max_length=N_OBJECTIVES)
    aspiration: list[Annotated[float, Field(ge=-10, le=10)]] | None = Field(None, min_length=N_OBJECTIVES,
                                                                             max_length=N_OBJECTIVES)
    reservation: dict[str, Annotated[float, Field(gt=0, le=1e6)]] = Field(default_factory=dict)
    min_margin: float | None = Field(None, gt=0, le=1)

    @model_validator(mode="after")
    def _some_weight(self):
        if sum(self.importance) <= 0:
            raise ValueError("importance must not be all 0")
        unknown = sorted(set(self.reservation) - set(OBJECTIVE_NAMES))
        if unknown:
            raise ValueError(f"reservation names {', '.join(map(repr, unknown))}: not an objective "
                             f"({', '.join(OBJECTIVE_NAMES)})")
        return self

    def reservation_vector(self, names) -> np.ndarray:
        """The reservation levels in the order of ``names`` (inf where none is set)."""
        return np.array([self.reservation.get(n, np.inf) for n in names], dtype=float)


class WorldPolicy(WorldSituations):
    """A world's situations and the scheduler's preference per situation (every situation needs one
    to be scheduled)."""

    preferences: dict[str, Preference] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _known(self):
        unknown = sorted(set(self.preferences) - set(self.names))
        if unknown:
            raise ValueError(f"preferences for {', '.join(unknown)}: not a situation of this world "
                             f"({', '.join(self.names)})")
        return self

    def preferences_digest(self) -> str:
        """SHA-256 of the preferences (a refined schedule is valid for these only)."""
        text = json.dumps({k: v.model_dump() for k, v in self.preferences.items()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class SituationPolicy:
    """Every world's policy, by world kind: its situations (rules with hysteresis, a default) and
    the scheduler's preference in each (``load_policy`` reads one from a file).

    Args:
        worlds: {kind: the world's rules, default and preferences} for every world with a closed
            loop (``"urban"``, ``"highway"``, ``"parking"``).
    """

    worlds: dict[str, WorldPolicy]

    def for_world(self, kind: str) -> WorldPolicy:
        """One world's situations and preferences.

        Args:
            kind: a world kind of the policy.

        Returns:
            The world's policy (``names``: its situations in priority order, the default last;
            ``preferences``: by situation).

        Raises:
            KeyError: the policy has no such world.
        """
        return self.worlds[kind]

    def world_for_table(self, table, policy_name: str = "the policy") -> WorldPolicy:
        """The world whose situations labelled ``table``'s rows.

        A table records the ``detection_digest`` of its world's rules (``policy_hash``), whatever
        its scenario's id: a table calibrated on one's own copy of the urban loop finds the urban
        world. A table without a digest (a synthetic problem's) takes the one world whose
        situations include all of the table's.

        Args:
            table: a ``ParetoTable``.
            policy_name: how the policy was given (its file), for the message.

        Returns:
            That world's policy: its situations and preferences.

        Raises:
            PolicyError: no world of the policy has the table's rules (or, without a digest, no
                single world has its situations).
        """
        if table.policy_hash is not None:
            for world in self.worlds.values():
                if world.detection_digest() == table.policy_hash:
                    return world
            raise PolicyError(f"{policy_name} has no world with the situation rules {table.scenario_id!r}'s table "
                              "was calibrated with (its policy_hash); give the --policy it was calibrated with")
        fits = [w for w in self.worlds.values() if set(table.situations) <= set(w.names)]
        if len(fits) != 1:
            raise PolicyError(f"{policy_name} has {len(fits) or 'no'} world{'s' if len(fits) > 1 else ''} with the "
                              f"situations of {table.scenario_id!r}'s table ({', '.join(table.situations)})")
        return fits[0]

    def digests(self) -> dict[str, str]:
        """Each world's ``detection_digest`` (a table records its own world's).

        Returns:
            {kind: SHA-256 hex digest of the world's default and rules}.
        """
        return {kind: world.detection_digest() for kind, world in self.worlds.items()}


def load_policy(path: str | Path | None = None) -> tuple[SituationPolicy, dict[str, str]]:
    """The situation policy in a file, validated.

    Args:
        path: a policy TOML file (default: the shipped ``situations.toml`` beside the scenarios,
            or ``$ADAPTIVE_MPC_SCENARIOS``'s).

    Returns:
        The policy and each world's ``detection_digest`` ({kind: SHA-256 hex digest}), what a
        table made under it records as its ``policy_hash``.

    Raises:
        PolicyError: no such file, not TOML, a world missing or unknown, a field that does not
            validate, or a rule on a signal its world does not have (the message names the file
            and the field).
    """
    path = Path(path) if path is not None else policy_path()
    data, _ = read_toml(path, "policy", PolicyError)
    policy = SituationPolicy(validate_policy(path, data, WorldPolicy))
    return policy, policy.digests()
