"""The vehicle's side of the MAVLink mission protocol (mavlink.io/en/services/mission.html).

Upload: MISSION_COUNT, then MISSION_REQUEST_INT for each item in turn, answered by
MISSION_ITEM_INT (legacy MISSION_ITEM accepted), then MISSION_ACK. Every item is checked as it
arrives; the first bad one ends the upload with the matching MAV_MISSION_RESULT, and the stored
mission is replaced only when the whole new one is in, checked and on disk. Download:
MISSION_REQUEST_LIST, MISSION_COUNT, MISSION_REQUEST_INT / MISSION_REQUEST per item. Clear:
MISSION_CLEAR_ALL. One upload at a time: a second ground station gets DENIED. A missed item is
re-requested after `item_timeout_s`, up to `retries` times, then the upload is cancelled.

The geofence (MISSION_TYPE_FENCE, autopilot/mission/fence.py) goes the same way, with its own
checks, store and consumer, when the server is given its plan. Rally points are not supported:
their uploads are answered UNSUPPORTED, their downloads with a count of 0, so a ground station
never believes they are kept. MISSION_CLEAR_ALL with MAV_MISSION_TYPE_ALL clears mission and fence.

Pure: handle(...) and poll(...) return the messages to send as Out(target, name, fields); the
link encodes them. Time comes in as now_s.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, NamedTuple

from autopilot.mission import fence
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
class Plan:
    """One kind of plan a ground station uploads (a MAV_MISSION_TYPE): its items, the checks of
    each item and of the whole, where it is kept and who hears of a change."""

    items: list
    check_item: Callable[[MissionItem], int]
    check_all: Callable[[list], tuple[int, int | None]]
    describe: Callable[[MissionItem], str]
    save: Callable[[list], None]
    on_change: Callable[[list], None] = lambda items: None
    name: str = "mission"


def fence_plan(items: list[MissionItem], limits: Limits, *, save: Callable[[list], None],
               distance_m: Callable[[MissionItem], float] | None = None,
               on_change: Callable[[list], None] = lambda items: None) -> Plan:
    """The geofence (MISSION_TYPE_FENCE) as a plan: autopilot/mission/fence.py's checks."""
    return Plan(list(items), lambda item: fence.check_item(item, limits, distance_m), fence.check_fence,
                fence.describe, save, on_change, "fence")


@dataclass
class _Upload:
    source: Address
    mission_type: int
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
                 item_timeout_s: float = 1.5, retries: int = 5, fence: Plan | None = None):
        """fence: the geofence's plan (fence_plan); None answers fence uploads UNSUPPORTED."""
        self.limits, self.home_item = limits, home_item
        self.item_timeout_s, self.retries = item_timeout_s, retries
        self.plans = {mi.MISSION: Plan(list(items), lambda item: mi.check_item(item, limits, distance_m),
                                       mi.check_mission, MissionItem.describe, save, on_change)}
        if fence is not None:
            self.plans[mi.FENCE] = fence
        self.upload: _Upload | None = None
        # (source, mission_type, count, t_s) of the last accepted upload
        self._finished: tuple[Address, int, int, float] | None = None
        self.counters = {"uploads_accepted": 0, "uploads_refused": 0, "uploads_timed_out": 0,
                         "items_rerequested": 0, "downloads": 0, "unexpected": 0}

    @property
    def items(self) -> list[MissionItem]:
        """The mission (MISSION_TYPE_MISSION)."""
        return self.plans[mi.MISSION].items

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
            log.warning("%s upload from %s timed out at item %d of %d: kept the old one",
                        self.plans[up.mission_type].name, up.source, up.expected, up.count)
            return [self._ack(up.source, mi.OPERATION_CANCELLED, up.mission_type)]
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
        plan = self.plans.get(mission_type)
        if plan is None:
            return [self._ack(source, mi.UNSUPPORTED, mission_type)]
        if self.upload is not None and self.upload.source != source:
            self.counters["uploads_refused"] += 1
            log.warning("%s upload from %s refused: %s is uploading", plan.name, source, self.upload.source)
            return [self._ack(source, mi.DENIED, mission_type)]
        if msg.count > self.limits.max_items:
            self.upload = None
            return [self._refuse(source, mission_type, mi.NO_SPACE, f"{msg.count} items, at most {self.limits.max_items}")]
        if msg.count == 0:
            self.upload = None
            return self._commit(source, mission_type, [], now_s)
        self.upload = _Upload(source, mission_type, msg.count, [], now_s + self.item_timeout_s)
        log.info("%s upload from %s: %d items", plan.name, source, msg.count)
        return [self._request(self.upload)]

    def _on_item(self, msg, source: Address, now_s: float, legacy: bool) -> list[Out]:
        up = self.upload
        if up is None or up.source != source:
            done = self._finished
            if (done and done[0] == source and getattr(msg, "mission_type", mi.MISSION) == done[1]
                    and msg.seq == done[2] - 1 and now_s - done[3] < 5 * self.item_timeout_s):
                return [self._ack(source, mi.ACCEPTED, done[1])]  # our ACK was lost: the last item comes again
            self.counters["unexpected"] += 1
            return []
        if msg.seq != up.expected:  # out of order or repeated: ask again for the one we need
            self.counters["items_rerequested"] += 1
            up.deadline_s = now_s + self.item_timeout_s
            return [self._request(up)]
        plan = self.plans[up.mission_type]
        item = MissionItem.from_float_message(msg) if legacy else MissionItem.from_int_message(msg)
        if isinstance(item, int):
            return [self._refuse(source, up.mission_type, item, f"item {msg.seq}: position is not a number")]
        if item.mission_type != up.mission_type:
            return [self._refuse(source, up.mission_type, mi.INVALID, f"item {msg.seq}: mission_type {item.mission_type}")]
        result = plan.check_item(item)
        if result != mi.ACCEPTED:
            return [self._refuse(source, up.mission_type, result, f"item {plan.describe(item)}")]
        up.items.append(item)
        up.retries, up.deadline_s = 0, now_s + self.item_timeout_s
        if up.expected < up.count:
            return [self._request(up)]
        self.upload = None
        result, seq = plan.check_all(up.items)
        if result != mi.ACCEPTED:
            return [self._refuse(source, up.mission_type, result, f"item {plan.describe(up.items[seq])}")]
        return self._commit(source, up.mission_type, up.items, now_s)

    def _commit(self, source: Address, mission_type: int, new_items: list[MissionItem], now_s: float) -> list[Out]:
        plan = self.plans[mission_type]
        try:
            plan.save(new_items)
        except OSError as exc:
            return [self._refuse(source, mission_type, mi.ERROR, f"cannot store the {plan.name}: {exc}")]
        plan.items = list(new_items)
        self._finished = (source, mission_type, len(new_items), now_s)
        self.counters["uploads_accepted"] += 1
        log.info("%s from %s accepted and stored: %d items", plan.name, source, len(new_items))
        plan.on_change(plan.items)
        return [self._ack(source, mi.ACCEPTED, mission_type)]

    def _refuse(self, source: Address, mission_type: int, result: int, why: str) -> Out:
        self.upload = None
        self.counters["uploads_refused"] += 1
        name = self.plans[mission_type].name
        log.warning("%s upload from %s refused, %s: %s; kept the old %s", name, source,
                    mi.RESULT_NAMES.get(result, result), why, name)
        return self._ack(source, result, mission_type)

    # -- download and clear ------------------------------------------------------------------
    def _on_request_list(self, msg, source: Address, now_s: float) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        plan = self.plans.get(mission_type)
        self.counters["downloads"] += plan is not None
        return [Out(source, "mission_count", {"count": 0 if plan is None else len(plan.items),
                                              "mission_type": mission_type})]

    def _on_request(self, msg, source: Address, now_s: float, legacy: bool) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        plan = self.plans.get(mission_type)
        items = [] if plan is None else plan.items
        if not 0 <= msg.seq < len(items):
            return [self._ack(source, mi.INVALID_SEQUENCE, mission_type)]
        item = items[msg.seq]
        if msg.seq == 0 and mission_type == mi.MISSION:
            item = self.home_item() or item  # as ArduPilot: item 0 reads back as the current home
        return [_item_out(source, item, legacy)]

    def _on_clear(self, msg, source: Address, now_s: float) -> list[Out]:
        mission_type = getattr(msg, "mission_type", mi.MISSION)
        if self.upload is not None and self.upload.source != source:
            return [self._ack(source, mi.DENIED, mission_type)]
        kinds = list(self.plans) if mission_type == mi.ALL else [mission_type] if mission_type in self.plans else []
        if kinds:
            self.upload = None
        for kind in kinds:
            out = self._commit(source, kind, [], now_s)[0]
            if out.fields["type"] != mi.ACCEPTED:
                return [out._replace(fields={**out.fields, "mission_type": mission_type})]
        return [self._ack(source, mi.ACCEPTED, mission_type)]  # nothing of that kind (rally points): nothing to clear

    # -- messages ----------------------------------------------------------------------------
    def _request(self, up: _Upload) -> Out:
        return Out(up.source, "mission_request_int", {"seq": up.expected, "mission_type": up.mission_type})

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
