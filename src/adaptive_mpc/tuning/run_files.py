"""Where one calibration writes: its Pareto table (JSON) and its archive (SQLite), checked before
anything is created."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from adaptive_mpc.errors import ConfigError
from adaptive_mpc.output_files import check_output_file, same_file
from adaptive_mpc.tuning.archive import ArchiveExistsError

RUNS_DIR = Path("runs")  # calibrate's default output; calibration/ holds the shipped tables


@dataclass(frozen=True)
class RunFiles:
    table: Path
    archive: Path

    @classmethod
    def of(cls, scenario_id: str, table: str | Path | None = None, archive: str | Path | None = None) -> RunFiles:
        """The given paths; the table defaults to runs/<scenario>.json, the archive to the table's
        path with the suffix .sqlite."""
        out = Path(table) if table else RUNS_DIR / f"{scenario_id}.json"
        return cls(out, Path(archive) if archive else out.with_suffix(".sqlite"))

    @classmethod
    def in_benchmark(cls, out: str | Path, optimizer: str, seed: int) -> RunFiles:
        """One (optimizer, seed) run of a benchmark under ``out``."""
        return cls.of("", Path(out) / "runs" / f"{optimizer}-seed{seed}.json")

    def check(self, resume: bool) -> None:
        """Refuse paths that cannot be written, one file for both, and (unless resuming) an archive
        that exists; a resume needs its archive."""
        check_output_file(self.table, "the table", ".json")
        if same_file(self.table, self.archive):
            raise ConfigError(f"the table and the archive are one file ({self.table}): give them different paths")
        if self.archive.suffix.lower() == ".json":
            raise ConfigError(f"the archive {self.archive} is an SQLite file: give it another suffix than .json")
        if resume:
            if not self.archive.is_file():
                raise ConfigError(f"{self.archive}: no archive to resume")
        elif self.archive.is_file():  # refused here, before the run shows any progress, not at its first write
            raise ArchiveExistsError(f"{self.archive} already exists: it holds an earlier run, which can be resumed")
        else:
            check_output_file(self.archive, "the archive")
