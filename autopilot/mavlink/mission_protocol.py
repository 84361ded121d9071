"""The vehicle's side of the MAVLink mission protocol (mavlink.io/en/services/mission.html).

Upload: MISSION_COUNT, then MISSION_REQUEST_INT for each item in turn, answered by
MISSION_ITEM_INT (legacy MISSION_ITEM accepted), then MISSION_ACK. Every item is checked as it
arrives; the first bad one ends the upload with the matching MAV_MISSION_RESULT, and the stored
mission is replaced only when the whole new one is in, checked and on disk. Download:
MISSION_REQUEST_LIST, MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST per item. Clear:
MISSION_CLEAR_ALL. One upload at a time: a second ground station gets DENIED. A missed item is
re-requested after `item_timeout_s`, up to `retries` times, then the upload is cancelled.

Fence and rally points are not supported: their uploads are answered UNSUPPORTED, their downloads
with a count of 0, so a ground station never believes a fence is enforced.

Pure: handle(...) and poll(...) return the messages to send as Out(target, name, fields); the
link encodes them. Time comes in as now_s.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, NamedTuple

from autopilot.mission import items as mi
from autopilot.mission.items import Limits, MissionItem

log = logging.getLogger("autopilot.mavlink")

# (system id, component id), and from the ground link also (endpoint index, UDP address): an
# upload is keyed on where it comes from as well as on ids anyone can claim.
Address = tuple


class Out(NamedTuple):
    target: Address
    name: str  # the pymavlink message name in lower case, e.g. "mission_ack"
    fields: dict


@dataclass
class _Upload:
    source: Address
    count: int
    items: list
    deadline_s: float
    retries: int = 0

    @property
    def expected(self) -> int:
        return len(self.items)


class MissionServer:
    def __init__(self, items: list[MissionItem], limits: Limits, *, save: Callable[[list[MissionItem]], None],
                 distance_m: Callable[[MissionItem], float] | None = None,
                 home_item: Callable[[], MissionItem | None] = lambda: None,
                 on_change: Callable[[list[MissionItem]], None] = lambda items: None,
                 item_timeout_s: float = 1.5, retries: int = 5):
        self.items = list(items)
        self.limits, self.save, self.distance_m = limits, save, distance_m
        self.home_item, self.on_change = home_item, on_change
        self.item_timeout_s, self.retries = item_timeout_s, retries
        self.upload: _Upload | None = None
        self._finished: tuple[Address, int, float] | None = None  # (source, count, t_s) of the last accepted upload
        self.counters = {"uploads_accepted": 0, "uploads_refused": 0, "uploads_timed_out": 0,
                         "items_rerequested": 0, "downloads": 0, "unexpected": 0}

    # -- entry points ------------------------------------------------------------------------
    def handle(self, name: str, msg, source: Address, now_s: float) -> list[Out]:
        handler = self._HANDLERS.get(name)
        return handler(self, msg, source, now_s) if handler else []

    def poll(self, now_s: float) -> list[Out]:
        up = self.upload
        if up is None or now_s < up.deadline_s:
            return []
        if up.retries >= self.retries:
            self.upload = None
            self.counters["uploads_timed_out"] += 1
            log.warning("mission upload from %s timed out at item %d of %d: kept the old mission", up.source,
                        up.expected, up.count)
            return [self._ack(up.source, mi.OPERATION_CANCELLED)]
        up.retries += 1
        up.deadline_s = now_s + self.item_timeout_s
        self.counters["items_rerequested"] += 1
        return [self._request(up)]

    @property
    def busy(self) -> bool:
        return self.upload is not None

    # -- upload ------------------------------------------------------------------------------
    def _on_count(self, msg, source: Address, now_s: float) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        if mission_type != mi.MISSION:
            return [self._ack(source, mi.UNSUPPORTED, mission_type)]
        if self.upload is not None and self.upload.source != source:
            self.counters["uploads_refused"] += 1
            log.warning("mission upload from %s refused: %s is uploading", source, self.upload.source)
            return [self._ack(source, mi.DENIED)]
        if msg.count > self.limits.max_items:
            self.upload = None
            return [self._refuse(source, mi.NO_SPACE, f"{msg.count} items, at most {self.limits.max_items}")]
        if msg.count == 0:
            self.upload = None
            return self._commit(source, [], now_s)
        self.upload = _Upload(source, msg.count, [], now_s + self.item_timeout_s)
        log.info("mission upload from %s: %d items", source, msg.count)
        return [self._request(self.upload)]

    def _on_item(self, msg, source: Address, now_s: float, legacy: bool) -> list[Out]:
        up = self.upload
        if up is None or up.source != source:
            done = self._finished
            if done and done[0] == source and msg.seq == done[1] - 1 and now_s - done[2] < 5 * self.item_timeout_s:
                return [self._ack(source, mi.ACCEPTED)]  # our ACK was lost: the last item comes again
            self.counters["unexpected"] += 1
            return []
        if msg.seq != up.expected:  # out of order or repeated: ask again for the one we need
            self.counters["items_rerequested"] += 1
            up.deadline_s = now_s + self.item_timeout_s
            return [self._request(up)]
        item = MissionItem.from_float_message(msg) if legacy else MissionItem.from_int_message(msg)
        if isinstance(item, int):
            return [self._refuse(source, item, f"item {msg.seq}: position is not a number")]
        if item.mission_type != mi.MISSION:
            return [self._refuse(source, mi.INVALID, f"item {msg.seq}: mission_type {item.mission_type}")]
        result = mi.check_item(item, self.limits, self.distance_m)
        if result != mi.ACCEPTED:
            return [self._refuse(source, result, f"item {item.describe()}")]
        up.items.append(item)
        up.retries, up.deadline_s = 0, now_s + self.item_timeout_s
        if up.expected < up.count:
            return [self._request(up)]
        self.upload = None
        result, seq = mi.check_mission(up.items)
        if result != mi.ACCEPTED:
            return [self._refuse(source, result, f"item {up.items[seq].describe()}")]
        return self._commit(source, up.items, now_s)

    def _commit(self, source: Address, new_items: list[MissionItem], now_s: float) -> list[Out]:
        try:
            self.save(new_items)
        except OSError as exc:
            return [self._refuse(source, mi.ERROR, f"cannot store the mission: {exc}")]
        self.items = list(new_items)
        self._finished = (source, len(new_items), now_s)
        self.counters["uploads_accepted"] += 1
        log.info("mission from %s accepted and stored: %d items", source, len(new_items))
        self.on_change(self.items)
        return [self._ack(source, mi.ACCEPTED)]

    def _refuse(self, source: Address, result: int, why: str) -> list[Out] | Out:
        self.upload = None
        self.counters["uploads_refused"] += 1
        log.warning("mission upload from %s refused, %s: %s; kept the old mission", source,
                    mi.RESULT_NAMES.get(result, result), why)
        return self._ack(source, result)

    # -- download and clear ------------------------------------------------------------------
    def _on_request_list(self, msg, source: Address, now_s: float) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        count = len(self.items) if mission_type == mi.MISSION else 0
        self.counters["downloads"] += mission_type == mi.MISSION
        return [Out(source, "mission_count", {"count": count, "mission_type": mission_type})]

    def _on_request(self, msg, source: Address, now_s: float, legacy: bool) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        items = self.items if mission_type == mi.MISSION else []
        if not 0 <= msg.seq < len(items):
            return [self._ack(source, mi.INVALID_SEQUENCE, mission_type)]
        item = items[msg.seq]
        if msg.seq == 0:
            item = self.home_item() or item  # as ArduPilot: item 0 reads back as the current home
        return [_item_out(source, item, legacy)]

    def _on_clear(self, msg, source: Address, now_s: float) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        if self.upload is not None and self.upload.source != source:
            return [self._ack(source, mi.DENIED, mission_type)]
        if mission_type in (mi.MISSION, mi.ALL):
            self.upload = None
            return [out._replace(fields={**out.fields, "mission_type": mission_type})
                    for out in self._commit(source, [], now_s)]
        return [self._ack(source, mi.ACCEPTED, mission_type)]  # no fence or rally points to clear

    # -- messages ----------------------------------------------------------------------------
    def _request(self, up: _Upload) -> Out:
        return Out(up.source, "mission_request_int", {"seq": up.expected, "mission_type": mi.MISSION})

    @staticmethod
    def _ack(target: Address, result: int, mission_type: int = mi.MISSION) -> Out:
        return Out(target, "mission_ack", {"type": result, "mission_type": mission_type})

    _HANDLERS = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": lambda self, m, s, t: self._on_item(m, s, t, legacy=False),
        "MISSION_ITEM": lambda self, m, s, t: self._on_item(m, s, t, legacy=True),
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": lambda self, m, s, t: self._on_request(m, s, t, legacy=False),
        "MISSION_REQUEST": lambda self, m, s, t: self._on_request(m, s, t, legacy=True),
        "MISSION_CLEAR_ALL": _on_clear,
    }


def _item_out(target: Address, item: MissionItem, legacy: bool) -> Out:
    fields = {"seq": item.seq, "frame": item.frame, "command": item.command, "current": item.current,
              "autocontinue": item.autocontinue, "param1": item.param1, "param2": item.param2,
              "param3": item.param3, "param4": item.param4, "z": item.z, "mission_type": item.mission_type}
    if legacy:
        x, y = item.float_xy()
        return Out(target, "mission_item", {**fields, "x": x, "y": y})
    return Out(target, "mission_item_int", {**fields, "x": item.x, "y": item.y})
