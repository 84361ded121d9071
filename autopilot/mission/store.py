"""Missions on disk: mission.json in the state folder, replaced atomically (write_text_atomic:
a temporary file flushed to the disk and renamed over the old one), so a crash or power cut leaves
either the old mission or the new one, never half. The geofence is kept the same way, in fence.json.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from autopilot.mission.fence import check_whole_fence
from autopilot.mission.items import RESULT_NAMES, Limits, MissionItem, check_whole_mission
from autopilot.common.files import write_text_atomic

log = logging.getLogger("autopilot.mission")
FORMAT = 1


class MissionStore:
    def __init__(self, state_dir: Path, name: str = "mission.json", check=check_whole_mission, what: str = "mission"):
        """check: the checks an upload makes over the whole list (check_whole_mission's form)."""
        self.path = Path(state_dir) / name
        self.check, self.what = check, what

    def save(self, items: list[MissionItem]) -> None:
        # Plain json (not write_json's strict form): a NaN parameter means "the default" and must stay NaN.
        write_text_atomic(self.path, json.dumps({"format": FORMAT, "items": [item.to_dict() for item in items]},
                                                indent=1))

    def load(self) -> list[MissionItem]:
        """The stored mission, unchecked; empty (and a logged error, the file kept) if it cannot be read."""
        items, problem = self._read()
        if problem:
            log.error("stored %s %s unreadable (%s): starting with none", self.what, self.path, problem)
        return items

    def load_checked(self, limits: Limits, distance_m=None) -> tuple[list[MissionItem], str | None]:
        """The stored mission, through the checks an upload makes: (items, None); or ([], why) when
        it cannot be read (file kept) or fails them (set aside as mission.json.rejected), so the
        daemon starts with no mission rather than sail one an upload would have refused."""
        items, problem = self._read()
        if problem:
            log.error("stored %s %s unreadable (%s): starting with none", self.what, self.path, problem)
            return [], f"Stored {self.what} unreadable: {problem}"
        refusal = self.check(items, limits, distance_m)
        if refusal is None:
            return items, None
        result, why = refusal
        rejected = self.path.with_name(self.path.name + ".rejected")
        try:
            os.replace(self.path, rejected)
        except OSError as exc:
            log.error("cannot set %s aside: %s", self.path, exc)
        log.error("stored %s %s refused, %s: %s; set aside as %s, starting with none", self.what, self.path,
                  RESULT_NAMES.get(result, result), why, rejected.name)
        return [], f"Stored {self.what} refused: {RESULT_NAMES.get(result, result)} {why}"

    def _read(self) -> tuple[list[MissionItem], str | None]:
        if not self.path.exists():
            return [], None
        try:
            payload = json.loads(self.path.read_text())
            if not isinstance(payload, dict):  # `null` or `[]` once raised AttributeError at start
                raise ValueError(f"expected a table, got {type(payload).__name__}")
            if payload.get("format") != FORMAT:
                raise ValueError(f"format {str(payload.get('format'))[:20]}, expected {FORMAT}")
            if not isinstance(payload.get("items"), list):
                raise ValueError("no list of items")
            items = [MissionItem.from_dict(d) for d in payload["items"]]
            if [i.seq for i in items] != list(range(len(items))):
                raise ValueError("items out of sequence")
            return items, None
        except (ValueError, KeyError, TypeError, RecursionError, OSError) as exc:  # deep nesting: RecursionError
            return [], str(exc)[:80] or type(exc).__name__


def fence_store(state_dir: Path) -> MissionStore:
    """fence.json: the geofence's items (MISSION_TYPE_FENCE), through the fence's checks."""
    return MissionStore(state_dir, "fence.json", check_whole_fence, "fence")
