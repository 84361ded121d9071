"""The MAVLink parameter protocol over a chosen set of configuration keys.

Each MAVLink parameter (16 characters at most, ArduPilot-style names where ArduPilot has one) is a
configuration key; a PARAM_SET is validated by the configuration's own checks, so a parameter has
exactly the range docs/configuration.md gives its key. A refused set is answered with the old
value (and a STATUSTEXT saying why). Accepted values are written to params.json in the state
folder, atomically, and applied as a layer over the configuration at the next start.

Values travel as float (MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT); choices are sent as their index.
Pure apart from the `save` callback: handle(...) returns the messages to send.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from autopilot.config import Config, ConfigError, get_value, mavlink_params, with_values
from autopilot.mavlink.mission_protocol import Address, Out
from autopilot.common.files import write_text_atomic

log = logging.getLogger("autopilot.mavlink")

REAL32, INT32 = 9, 6  # MAV_PARAM_TYPE


@dataclass(frozen=True)
class ParamSpec:
    name: str
    key: str
    choices: tuple[str, ...] = ()  # a str key: the value is the index of the choice
    integer: bool = False
    restart: bool = False  # stored when set, in use from the next start (SYSID_THISMAV)
    boolean: bool = False  # 0 or 1 (FENCE_ENABLE)

    @property
    def param_type(self) -> int:
        return INT32 if self.choices or self.integer or self.boolean else REAL32


# Declared once, beside each configuration field (`param(..., mavlink="WP_SPEED")`).
PARAMS = tuple(ParamSpec(p.name, p.key, choices=p.values or (), integer=p.kind == "int", restart=p.restart,
                         boolean=p.kind == "bool") for p in mavlink_params())
BY_NAME = {p.name: p for p in PARAMS}


def to_float(spec: ParamSpec, value) -> float:
    if spec.choices:
        return float(spec.choices.index(value))
    return float(value)  # a bool too: 0.0 or 1.0


def from_float(spec: ParamSpec, value: float):
    """The configuration value a MAVLink float stands for; ValueError when none."""
    if not math.isfinite(value):
        raise ValueError(f"{value} is not a number")
    if spec.boolean:
        if value not in (0.0, 1.0):
            raise ValueError(f"{value:g} is not 0 or 1")
        return value == 1.0
    if spec.choices or spec.integer:
        if value != int(value):
            raise ValueError(f"{value} is not a whole number")
        if spec.choices:
            if not 0 <= int(value) < len(spec.choices):
                raise ValueError(f"{int(value)} is not one of 0..{len(spec.choices) - 1} "
                                 f"({', '.join(spec.choices)})")
            return spec.choices[int(value)]
        return int(value)
    return value


class ParamStore:
    """params.json: the values set over MAVLink, by configuration key."""

    def __init__(self, state_dir: Path):
        self.path = Path(state_dir) / "params.json"

    def load(self) -> dict:
        if not self.path.exists():
            return {}
        try:
            values = json.loads(self.path.read_text())
            if not isinstance(values, dict):
                raise ValueError("not a table")
            return {k: v for k, v in values.items() if any(p.key == k for p in PARAMS)}
        except (ValueError, RecursionError, OSError) as exc:  # UnicodeDecodeError is a ValueError
            log.error("stored parameters %s unreadable (%s): using the configuration's", self.path, exc)
            return {}

    def save(self, values: dict) -> None:
        write_text_atomic(self.path, json.dumps(values, indent=1))


def apply_stored(cfg: Config, stored: dict) -> Config:
    """The configuration with the stored parameter values on top; a value the current schema no
    longer accepts is dropped with an error in the log, not fatal."""
    for key, value in stored.items():
        try:
            cfg = with_values(cfg, {key: value}, source="params.json")
        except ConfigError as exc:
            log.error("%s", exc)
    return cfg


class ParamServer:
    def __init__(self, cfg: Config, stored: dict, save: Callable[[dict], None],
                 on_change: Callable[[Config, str], None] = lambda cfg, key: None,
                 statustext: Callable[[int, str], None] = lambda severity, text: None):
        self.cfg, self.stored, self.save = cfg, dict(stored), save
        self.on_change, self.statustext = on_change, statustext
        self.counters = {"sets_accepted": 0, "sets_refused": 0, "unknown": 0}

    def handle(self, name: str, msg, source: Address, now_s: float) -> list[Out]:
        if name == "PARAM_REQUEST_LIST":
            return [self._value(i, source) for i in range(len(PARAMS))]
        if name == "PARAM_REQUEST_READ":
            index = msg.param_index if msg.param_index >= 0 else self._index(_param_id(msg))
            if index is None or not 0 <= index < len(PARAMS):
                self.counters["unknown"] += 1
                return []
            return [self._value(index, source)]
        if name == "PARAM_SET":
            return self.set_param(_param_id(msg), msg.param_value, source)
        return []

    def set_param(self, param_id: str, value: float, source: Address = (0, 0)) -> list[Out]:
        """PARAM_SET: checked, stored, applied; the PARAM_VALUE answers (the old value when refused)."""
        index = self._index(param_id)
        if index is None:
            self.counters["unknown"] += 1
            self.statustext(4, f"PARAM_SET {param_id[:16]}: no such parameter")
            return []
        spec = PARAMS[index]
        try:
            new_value = from_float(spec, value)
            new_cfg = with_values(self.cfg, {spec.key: new_value}, source=f"PARAM_SET {spec.name}")
        except (ValueError, ConfigError) as exc:
            self.counters["sets_refused"] += 1
            reason = str(exc).split(": ", 2)[-1]
            log.warning("PARAM_SET %s = %r refused: %s", spec.name, value, reason)
            self.statustext(4, f"{spec.name} refused: {reason}"[:50])
            return [self._value(index, source)]  # the old value: the ground station shows what holds
        stored = {**self.stored, spec.key: new_value}
        try:
            self.save(stored)
        except OSError as exc:
            self.counters["sets_refused"] += 1
            self.statustext(3, f"{spec.name}: cannot store: {exc}"[:50])
            return [self._value(index, source)]
        self.stored = stored
        self.counters["sets_accepted"] += 1
        if spec.restart:  # the running value stays until the next start
            log.info("parameter %s (%s) = %r stored: in use from the next start", spec.name, spec.key, new_value)
            self.statustext(6, f"{spec.name} takes effect at the next start")
            return [self._value(index)]
        self.cfg = new_cfg
        log.info("parameter %s (%s) = %r", spec.name, spec.key, new_value)
        self.on_change(new_cfg, spec.key)
        return [self._value(index)]  # a change is news for every ground station

    def _index(self, param_id: str) -> int | None:
        spec = BY_NAME.get(param_id)
        return None if spec is None else PARAMS.index(spec)

    def _value(self, index: int, target: Address = (0, 0)) -> Out:
        """PARAM_VALUE for one ground station, or (target (0, 0)) for all."""
        spec = PARAMS[index]
        # A restart parameter shows what it will be (as ArduPilot's do), the others what holds.
        value = self.stored.get(spec.key, get_value(self.cfg, spec.key)) if spec.restart else get_value(self.cfg, spec.key)
        return Out(target, "param_value", {
            "param_id": spec.name.encode(), "param_value": to_float(spec, value),
            "param_type": spec.param_type, "param_count": len(PARAMS), "param_index": index})


def _param_id(msg) -> str:
    raw = msg.param_id
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]
