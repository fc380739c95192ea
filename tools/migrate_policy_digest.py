"""Migrate calibration tables and archives from the all-worlds situation digest to their own world's.

Tables and archives record the digest of the situation rules their situation-resolved objectives
were labelled by (``policy_hash``). It used to cover every world's rules at once, so editing one
world's rules staled every table; now each table records its own world's
(``WorldSituations.detection_digest``). This step rewrites a table's or archive's digest when it
equals the all-worlds digest of the given policy file, i.e. when it was made with exactly these
rules, and refuses anything else (such a table must be calibrated again):

    python tools/migrate_policy_digest.py calibration/urban.json calibration/urban.sqlite ...
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sqlite3
import sys
from pathlib import Path

from adaptive_mpc.sim.situations import load_situations

ALL_WORLDS = ("urban", "highway", "parking")  # the worlds the all-worlds digest covered, in its order


def all_worlds_digest(policy: Path | None = None) -> str:
    """The digest tables recorded before: SHA-256 of every world's default and rules."""
    situations = load_situations(policy)
    rules = {w: situations[w].model_dump(include={"default", "rules"}) for w in ALL_WORLDS}
    return hashlib.sha256(json.dumps(rules, sort_keys=True).encode()).hexdigest()


def migrate(path: Path, kind: str, policy: Path | None = None) -> bool:
    """Rewrite ``path``'s (a table .json or an archive .sqlite of world ``kind``) policy_hash to its
    world's digest; False when it already has it. Raises ValueError for any other digest."""
    old, new = all_worlds_digest(policy), load_situations(policy)[kind].detection_digest()
    if path.suffix == ".sqlite":
        with sqlite3.connect(path) as conn:
            row = conn.execute("SELECT value FROM meta WHERE key = 'policy_hash'").fetchone()
            have = json.loads(row[0]) if row else None
            if have == new:
                return False
            if have != old:
                raise ValueError(f"{path}: policy_hash {have} is not the all-worlds digest of these rules")
            conn.execute("UPDATE meta SET value = ? WHERE key = 'policy_hash'", (json.dumps(new),))
        return True
    text = path.read_text()
    have = json.loads(text).get("policy_hash")
    if have == new:
        return False
    if have != old or text.count(old) != 1:
        raise ValueError(f"{path}: policy_hash {have} is not the all-worlds digest of these rules")
    path.write_text(text.replace(old, new))
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path, help="tables (.json) and archives (.sqlite); the world is "
                    "the table's scenario_id or the archive's file name")
    ap.add_argument("--policy", type=Path, default=None, help="the situation policy (default: the shipped one)")
    args = ap.parse_args(argv)
    for path in args.files:
        kind = json.loads(path.read_text())["scenario_id"] if path.suffix == ".json" else path.stem
        try:
            changed = migrate(path, kind, args.policy)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{path}: {'migrated' if changed else 'already its world digest'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
