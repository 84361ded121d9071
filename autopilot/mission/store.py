"""Missions on disk: mission.json in the state folder, replaced atomically (write_text_atomic:
a temporary file flushed to the disk and renamed over the old one), so a crash or power cut leaves
either the old mission or the new one, never half.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

from autopilot.mission.items import MissionItem
from autopilot.runtime.process import write_text_atomic

log = logging.getLogger("autopilot.mission")
FORMAT = 1


class MissionStore:
    def __init__(self, state_dir: Path):
        self.path = Path(state_dir) / "mission.json"

    def save(self, items: list[MissionItem]) -> None:
        # Plain json (not write_json's strict form): a NaN parameter means "the default" and must stay NaN.
        write_text_atomic(self.path, json.dumps({"format": FORMAT, "items": [item.to_dict() for item in items]},
                                                indent=1))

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
