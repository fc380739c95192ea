"""Reading recordings back: a summary for ``adaptive-mpc review`` and the series behind it."""

from __future__ import annotations

import os
import pickle
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from adaptive_mpc.errors import InputError

WALL_CLOCK = "log_time"  # rerun's own wall-clock timeline: not part of what a run or calibration means


class RecordingError(InputError):
    """A file that is not a readable rerun recording."""


def _decode(path: str) -> dict[str, list[bytes]]:
    """The chunks of the first recording in ``path`` as Arrow IPC streams by entity."""
    from rerun.chunk import RrdReader  # only the child decodes

    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        if not stores:
            raise RecordingError(f"{path}: the file holds no recording")
        chunks: dict[str, list[bytes]] = {}
        for chunk in reader.stream(store=stores[0]):
            chunks.setdefault(str(chunk.entity_path), []).append(_to_ipc(chunk.to_record_batch()))
        return chunks
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001  the reader's errors (not an .rrd, truncated) share no type
        raise RecordingError(f"{path}: not a readable rerun recording ({exc})") from None
    except BaseException as exc:  # a panic on this thread: pyo3's PanicException is a BaseException
        if type(exc).__name__ != "PanicException":
            raise
        reason = (str(exc).splitlines() or ["its decoder panicked"])[0]
        raise RecordingError(f"{path}: not a readable rerun recording (damaged: {reason})") from None


def _decode_to_stdout() -> None:
    """The child of ``read_recording``: decode ``sys.argv[1]``, write the chunks (or the error) to stdout."""
    try:
        out = {"chunks": _decode(sys.argv[1])}
    except RecordingError as exc:
        out = {"error": str(exc)}
    sys.stdout.buffer.write(pickle.dumps(out))
    sys.stdout.flush()


def _to_ipc(batch: pa.RecordBatch) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    return sink.getvalue().to_pybytes()


def _from_ipc(data: bytes) -> pa.RecordBatch:
    return pa.ipc.open_stream(data).read_next_batch()


def _numbers(col: pa.Array) -> np.ndarray:
    """A timeline column as numbers: seconds for durations, the sequence itself otherwise."""
    if pa.types.is_duration(col.type):
        return pc.cast(col, pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
    return col.to_numpy(zero_copy_only=False)


@dataclass
class Recording:
    """Every chunk of a recording's first store, grouped by entity path."""

    path: Path
    name: str
    chunks: dict[str, list[pa.RecordBatch]] = field(default_factory=dict)

    @property
    def entities(self) -> list[str]:
        return sorted(e for e in self.chunks if not e.startswith("/__"))

    def rows(self, entity: str) -> int:
        return sum(b.num_rows for b in self.chunks.get(entity, []))

    def column(self, entity: str, component: str, timeline: str) -> tuple[np.ndarray, list]:
        """(times, values) of one component over one timeline, in time order; static rows left out."""
        times, values = [], []
        for b in self.chunks.get(entity, []):
            if timeline not in b.schema.names or component not in b.schema.names:
                continue
            times.append(_numbers(b.column(timeline)))
            values.extend(b.column(component).to_pylist())
        if not times:
            return np.empty(0), []
        t = np.concatenate(times)
        order = np.argsort(t, kind="stable")
        return t[order], [values[i] for i in order]

    def scalars(self, entity: str, timeline: str = "step") -> tuple[np.ndarray, np.ndarray]:
        t, v = self.column(entity, "Scalars:scalars", timeline)
        return t, np.array([x[0] if x else np.nan for x in v], dtype=float)

    def texts(self, entity: str = "/events", timeline: str = "step") -> list[tuple[str, str]]:
        """(level, text) of the text log entries of ``entity``: static ones first, then in time order."""
        out = []
        for b in self.chunks.get(entity, []):
            if "TextLog:text" not in b.schema.names:
                continue
            names = b.schema.names
            levels = b.column("TextLog:level").to_pylist() if "TextLog:level" in names else [None] * b.num_rows
            times = b.column(timeline).to_pylist() if timeline in names else [None] * b.num_rows
            for t, level, text in zip(times, levels, b.column("TextLog:text").to_pylist(), strict=True):
                out.append((-1 if t is None else t, (level or ["INFO"])[0], text[0] if text else ""))
        out.sort(key=lambda e: e[0])
        return [(level, text) for _, level, text in out]

    def time_ranges(self) -> dict[str, tuple[float, float]]:
        ranges: dict[str, list[float]] = {}
        for batches in self.chunks.values():
            for b in batches:
                for name in b.schema.names:
                    meta = b.schema.field(name).metadata or {}
                    if meta.get(b"rerun:kind") != b"index" or name == WALL_CLOCK or b.num_rows == 0:
                        continue
                    t = _numbers(b.column(name))
                    lo, hi = float(t.min()), float(t.max())
                    r = ranges.setdefault(name, [lo, hi])
                    r[0], r[1] = min(r[0], lo), max(r[1], hi)
        return {k: (v[0], v[1]) for k, v in sorted(ranges.items())}


def read_recording(path: str | Path) -> Recording:
    """The recording at ``path``, decoded in a child process: a damaged file can make rerun's
    decoder panic in one of its threads, which aborts the process it runs in."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    package_root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")])}
    child = subprocess.run([sys.executable, "-c", "from adaptive_mpc.viz.review import _decode_to_stdout; "
                            "_decode_to_stdout()", str(path)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           env=env, check=False)
    if child.returncode != 0 or not child.stdout:
        raise RecordingError(f"{path}: not a readable rerun recording (its decoder crashed on it)")
    decoded = pickle.loads(child.stdout)  # the child is this module's own decoder
    if "error" in decoded:
        raise RecordingError(decoded["error"])
    rec = Recording(path, "", {entity: [_from_ipc(b) for b in batches] for entity, batches in decoded["chunks"].items()})
    for b in rec.chunks.get("/__properties", []):
        if "RecordingInfo:name" in b.schema.names:
            rec.name = (b.column("RecordingInfo:name").to_pylist()[0] or [""])[0]
    return rec


def summarize(rec: Recording) -> dict:
    """What ``adaptive-mpc review`` prints: kind, entities with their row counts, time ranges, events."""
    events = rec.texts()
    entities = rec.entities
    kind = ("calibration" if any(e.startswith("/objectives") for e in entities) else
            "mission" if "/schedule/switches" in rec.chunks else "run")
    out = {
        "path": str(rec.path), "name": rec.name, "kind": kind,
        "entities": {e: rec.rows(e) for e in entities},
        "time_ranges": {k: list(v) for k, v in rec.time_ranges().items()},
        "events": len(events),
        "warnings": sum(level == "WARN" for level, _ in events),
    }
    result = result_summary(rec)
    if result is not None:
        out["result"] = result
    if kind in ("run", "mission"):
        crashes = [text for level, text in events if text.startswith("crash:")]
        out["crashed"] = bool(crashes)
        out["crash"] = crashes[0] if crashes else None
    if kind == "mission":
        out["switches"] = switch_counts(rec)
        out["supervisor"] = supervisor_counts(rec)
    if kind == "calibration":
        out["evaluations"] = rec.rows("/objectives/feasible") + rec.rows("/objectives/crashed")
        out["crashed_evaluations"] = rec.rows("/objectives/crashed")
    return out


def result_summary(rec: Recording) -> dict | None:
    """The command's own summary logged with the recording (``recording.log_summary``): for a run its
    objectives and crash, for a mission its score, baseline and legs; None for a recording without."""
    import json

    for b in rec.chunks.get("/summary", []):
        if "TextDocument:text" in b.schema.names:
            text = b.column("TextDocument:text").to_pylist()[-1]
            text = text[0] if isinstance(text, list) else text
            try:
                return json.loads(text)
            except (TypeError, ValueError):
                return None
    return None


def supervisor_counts(rec: Recording) -> dict:
    """The runtime supervisor's interventions in a mission recording: in all, per leg, by reason."""
    per_leg: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for b in rec.chunks.get("/schedule/supervisor", []):
        names = b.schema.names
        if "leg" not in names or "reason" not in names:
            continue
        for leg, reason in zip(b.column("leg").to_pylist(), b.column("reason").to_pylist(), strict=True):
            leg, reason = (v[0] if v else "" for v in (leg, reason))
            per_leg[leg] = per_leg.get(leg, 0) + 1
            key = re.split(r"[:(]|\s[-+]?\d", reason)[0].strip()  # the kind, without its numbers
            reasons[key] = reasons.get(key, 0) + 1
    return {"interventions": sum(per_leg.values()), "per_leg": per_leg, "reasons": reasons}


def switch_counts(rec: Recording) -> dict:
    """Switches of situation in a mission recording (the legs' starts not counted): in all, per leg,
    and per leg and situation switched into."""
    per_leg: dict[str, dict[str, int]] = {}
    for b in rec.chunks.get("/schedule/switches", []):
        names = b.schema.names
        if "leg" not in names or "to_situation" not in names:
            continue
        starts = b.column("from_situation").to_pylist() if "from_situation" in names else [None] * b.num_rows
        for leg, start, to in zip(b.column("leg").to_pylist(), starts, b.column("to_situation").to_pylist(),
                                  strict=True):
            leg, start, to = (v[0] if v else "" for v in (leg, start, to))
            counts = per_leg.setdefault(leg, {})
            if start:
                counts[to] = counts.get(to, 0) + 1
    return {"total": sum(sum(c.values()) for c in per_leg.values()),
            "per_leg": {leg: sum(c.values()) for leg, c in per_leg.items()},
            "per_situation": per_leg}


def display_available() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_program() -> Path | None:
    """The rerun viewer's executable, which rerun-sdk ships beside its ``rerun`` command (in its
    ``rerun_cli`` package, or at ``RERUN_CLI_PATH``); None where it is missing."""
    import importlib.util

    if os.environ.get("RERUN_CLI_PATH"):
        candidates = [Path(os.environ["RERUN_CLI_PATH"])]
    else:
        spec = importlib.util.find_spec("rerun_cli")
        if spec is None or spec.origin is None:
            return None
        base = Path(spec.origin).parent
        candidates = [base / "Rerun.app" / "Contents" / "MacOS" / "Rerun", base / "rerun", base / "rerun.exe"]
    return next((c for c in candidates if c.is_file()), None)


def viewer_missing() -> str | None:
    """What keeps the rerun viewer from opening here, as a phrase (``no display (…)``); None where
    nothing does."""
    if not display_available():
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    if viewer_program() is None:
        where = os.environ.get("RERUN_CLI_PATH") or "rerun_cli/rerun"
        return f"no rerun viewer program (rerun-sdk {viewer_version()} is installed without {where})"
    return None


def viewer_version() -> str:
    """The installed rerun-sdk's version (a recording opens in a viewer of the version that wrote it)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rerun-sdk")
    except PackageNotFoundError:
        return "(not installed)"


def open_viewer(path: str | Path) -> subprocess.Popen:
    """Start the rerun viewer on a recording, detached from this process."""
    exe = shutil.which("rerun")
    cmd = [exe, str(path)] if exe else [sys.executable, "-m", "rerun", str(path)]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
