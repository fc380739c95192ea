"""The calibration archive: one SQLite file (WAL) per run, append-only, committed per evaluation.

An iteration is written in three steps: ``begin_iteration`` stores the asked batch as pending rows
(with the ask overhead), ``record`` commits each finished evaluation the moment it arrives, and
``end_iteration`` stores the tell overhead and the cost totals. A run killed anywhere in between
resumes from what is committed: finished evaluations are kept, pending ones are evaluated again.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptive_mpc.sim.objectives import EvaluationResult

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS evaluations (
    id INTEGER PRIMARY KEY,
    iteration INTEGER NOT NULL,
    batch_index INTEGER NOT NULL,
    theta TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('pending', 'done')),
    j1 REAL, j2 REAL, j3 REAL,
    feasible INTEGER,
    reason TEXT,
    detail TEXT,
    steps INTEGER,
    wall_time_s REAL,
    optimizer TEXT NOT NULL,
    seed INTEGER NOT NULL,
    finished_at REAL,
    UNIQUE (iteration, batch_index)
);
CREATE TABLE IF NOT EXISTS iterations (
    iteration INTEGER PRIMARY KEY,
    batch_size INTEGER NOT NULL,
    ask_overhead_s REAL NOT NULL,
    tell_overhead_s REAL,
    overhead_s REAL,
    sim_time_s REAL,
    batch_wall_s REAL,
    sim_steps INTEGER,
    overhead_steps REAL,
    cum_sim_steps INTEGER,
    cum_overhead_steps REAL,
    cum_overhead_s REAL,
    cum_sim_time_s REAL,
    hypervolume REAL,
    finished INTEGER NOT NULL DEFAULT 0
);
"""


class ArchiveError(RuntimeError):
    """An archive that cannot be used for this run; the message says why."""


@dataclass(frozen=True)
class Row:
    iteration: int
    batch_index: int
    theta: np.ndarray
    done: bool
    result: EvaluationResult | None


class Archive:
    def __init__(self, path: Path, conn: sqlite3.Connection):
        self.path = path
        self._db = conn

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, meta: dict) -> Archive:
        path = Path(path)
        if path.exists():
            raise ArchiveError(f"{path} already exists: pass --resume to continue that run, or choose another --archive")
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = _connect(path)
        conn.executescript(SCHEMA)
        with conn:
            conn.executemany("INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
        return cls(path, conn)

    @classmethod
    def open(cls, path: str | Path, expect: dict) -> Archive:
        """Open an existing archive; refuse it when ``expect`` (scenario, optimizer, ...) disagrees."""
        path = Path(path)
        if not path.is_file():
            raise ArchiveError(f"{path}: no archive to resume")
        try:
            conn = _connect(path)
            meta = {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM meta")}
        except sqlite3.DatabaseError as exc:
            raise ArchiveError(f"{path}: not a calibration archive ({exc})") from None
        for key, want in expect.items():
            have = meta.get(key)
            if have != want:
                raise ArchiveError(f"{path} belongs to another run: its {key} is {have!r}, this run's is {want!r}")
        return cls(path, conn)

    def meta(self) -> dict:
        return {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM meta")}

    def close(self) -> None:
        self._db.close()

    # -- writing -------------------------------------------------------------------------------
    def begin_iteration(self, iteration: int, thetas: np.ndarray, ask_overhead_s: float, optimizer: str,
                        seed: int) -> None:
        with self._db:
            self._db.execute("INSERT INTO iterations (iteration, batch_size, ask_overhead_s) VALUES (?, ?, ?)",
                             (iteration, len(thetas), ask_overhead_s))
            self._db.executemany(
                "INSERT INTO evaluations (iteration, batch_index, theta, status, optimizer, seed) "
                "VALUES (?, ?, ?, 'pending', ?, ?)",
                [(iteration, i, json.dumps([float(v) for v in th]), optimizer, seed) for i, th in enumerate(thetas)],
            )

    def record(self, iteration: int, batch_index: int, r: EvaluationResult) -> None:
        """Commit one finished evaluation (before any optimizer hears of it)."""
        j = [None if not np.isfinite(v) else float(v) for v in r.objectives]
        with self._db:
            cur = self._db.execute(
                "UPDATE evaluations SET status='done', j1=?, j2=?, j3=?, feasible=?, reason=?, detail=?, steps=?, "
                "wall_time_s=?, finished_at=? WHERE iteration=? AND batch_index=? AND status='pending'",
                (*j, int(r.feasible), r.reason, r.detail, r.steps, r.wall_time_s, time.time(), iteration, batch_index),
            )
            if cur.rowcount != 1:
                raise ArchiveError(f"evaluation {iteration}/{batch_index} is not pending in {self.path}")

    def end_iteration(self, iteration: int, tell_overhead_s: float, totals: dict) -> None:
        cols = ", ".join(f"{k}=?" for k in totals)
        with self._db:
            self._db.execute(f"UPDATE iterations SET tell_overhead_s=?, {cols}, finished=1 WHERE iteration=?",
                             (tell_overhead_s, *totals.values(), iteration))

    # -- reading -------------------------------------------------------------------------------
    def rows(self) -> list[Row]:
        out = []
        for (it, bi, theta, status, j1, j2, j3, feas, reason, detail, steps, wall) in self._db.execute(
            "SELECT iteration, batch_index, theta, status, j1, j2, j3, feasible, reason, detail, steps, wall_time_s "
            "FROM evaluations ORDER BY iteration, batch_index"
        ):
            th = np.array(json.loads(theta))
            res = None
            if status == "done":
                obj = tuple(np.nan if v is None else v for v in (j1, j2, j3))
                res = EvaluationResult(tuple(th), obj, bool(feas), reason, steps, wall, np.nan, np.nan, detail or "")
            out.append(Row(it, bi, th, status == "done", res))
        return out

    def iterations(self) -> list[dict]:
        cur = self._db.execute("SELECT * FROM iterations ORDER BY iteration")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=True)) for row in cur]


def _connect(path: Path) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level="DEFERRED")
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    return conn
