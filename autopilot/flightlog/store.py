"""The log files under the state dir: numbered as ArduPilot numbers them (00000001.BIN, ...),
listed oldest first, the total kept under a bound by removing the oldest first."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

NAME = re.compile(r"^(\d{8})\.BIN$")


@dataclass(frozen=True)
class LogFile:
    id: int  # 1..N, oldest first: the LOG_ENTRY id (ArduPilot counts from 1)
    number: int  # the file's own number, which never repeats while the folder lives
    path: Path
    size_bytes: int
    time_utc: int  # when it was last written (s since 1970)


class LogStore:
    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def files(self) -> list[LogFile]:
        try:
            names = sorted((int(m.group(1)), entry.name) for entry in os.scandir(self.folder)
                           if (m := NAME.match(entry.name)) and entry.is_file())
        except FileNotFoundError:
            return []
        out = []
        for number, name in names:
            path = self.folder / name
            try:
                st = path.stat()
            except FileNotFoundError:  # removed meanwhile (erased, rotated)
                continue
            out.append(LogFile(len(out) + 1, number, path, st.st_size, int(st.st_mtime)))
        return out

    def new_path(self) -> Path:
        """The next file's path (the folder is made if missing)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        files = self.files()
        return self.folder / f"{(files[-1].number + 1) if files else 1:08d}.BIN"

    def prune(self, max_total_bytes: int, keep: Path | None = None, extra_bytes: int = 0) -> list[Path]:
        """Remove the oldest files (never `keep`) until the total plus extra_bytes fits."""
        files = self.files()
        total = sum(f.size_bytes for f in files) + extra_bytes
        removed = []
        for f in files:
            if total <= max_total_bytes:
                break
            if keep is not None and f.path == keep:
                continue
            try:
                f.path.unlink()
            except FileNotFoundError:
                pass
            total -= f.size_bytes
            removed.append(f.path)
        return removed

    def erase(self, keep: Path | None = None) -> int:
        """Remove every log but `keep` (the one being written); how many went."""
        n = 0
        for f in self.files():
            if f.path != keep:
                f.path.unlink(missing_ok=True)
                n += 1
        return n

    def by_id(self, log_id: int) -> LogFile | None:
        files = self.files()
        return files[log_id - 1] if 1 <= log_id <= len(files) else None
