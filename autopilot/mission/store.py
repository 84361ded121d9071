"""Missions on disk: one JSON file per mission type, replaced atomically.

A write goes to a temporary file in the same folder, is flushed to the disk, and then renamed over
the old file, so a crash or power cut leaves either the old mission or the new one, never half.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path

from autopilot.mission.items import MissionItem

log = logging.getLogger("autopilot.mission")
FORMAT = 1


def write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a power cut
    finally:
        os.close(dir_fd)


class MissionStore:
    def __init__(self, state_dir: Path):
        self.path = Path(state_dir) / "mission.json"

    def save(self, items: list[MissionItem]) -> None:
        write_json_atomic(self.path, {"format": FORMAT, "items": [item.to_dict() for item in items]})

    def load(self) -> list[MissionItem]:
        """The stored mission; empty (and a logged error, the file kept) if it cannot be read."""
        if not self.path.exists():
            return []
        try:
            payload = json.loads(self.path.read_text())
            if payload.get("format") != FORMAT:
                raise ValueError(f"format {payload.get('format')!r}, expected {FORMAT}")
            items = [MissionItem.from_dict(d) for d in payload["items"]]
            if [i.seq for i in items] != list(range(len(items))):
                raise ValueError("items out of sequence")
            return items
        except (ValueError, KeyError, TypeError) as exc:
            log.error("stored mission %s unreadable (%s): starting with none", self.path, exc)
            return []
