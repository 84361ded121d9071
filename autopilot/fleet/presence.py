"""Who is alive on the router, and the duplicate-vessel check a daemon runs at start.

Each daemon that is a client of a router holds a Zenoh liveliness token
`vessel/<vessel_id>/alive/<system_id>`: the router drops it by itself when the daemon's session
ends (a crash, a lost link), so the tokens are the live vessels. Before it claims its own, a daemon
asks for everyone's and refuses to start if another holds its vessel id or its MAVLink system id:
two vessels with one id would mix their sensor samples and telemetry, two with one system id
would be one vehicle to every ground station.

Two daemons started within the same query round trip can both pass; the first to claim is then
seen by every later start.
"""
from __future__ import annotations

import re
from typing import NamedTuple

ALIVE_ALL = "vessel/*/alive/*"
_ALIVE = re.compile(r"^vessel/([^/]+)/alive/(\d+)$")
QUERY_TIMEOUT_S = 2.0


class DuplicateVessel(ValueError):
    """Another live vessel on the router has this vessel's id or MAVLink system id."""


class LiveVessel(NamedTuple):
    vessel_id: str
    system_id: int


def alive_key(vessel_id: str, system_id: int) -> str:
    return f"vessel/{vessel_id}/alive/{system_id}"


def parse_alive(key: str) -> LiveVessel | None:
    match = _ALIVE.match(key)
    return LiveVessel(match.group(1), int(match.group(2))) if match else None


def clashes(vessel_id: str, system_id: int, live: list[LiveVessel]) -> list[str]:
    """Why this vessel may not start beside `live` (empty: it may). Pure, for a table of cases."""
    out = []
    for other in live:
        if other.vessel_id == vessel_id:
            out.append(f"vessel id {vessel_id!r} is already live on the router (system id {other.system_id})")
        elif other.system_id == system_id:
            out.append(f"MAVLink system id {system_id} is already live on the router (vessel {other.vessel_id!r})")
    return out


def live_vessels(session, timeout_s: float = QUERY_TIMEOUT_S) -> list[LiveVessel]:
    """Every vessel whose token the router knows now."""
    found = []
    for reply in session.liveliness().get(ALIVE_ALL, timeout=timeout_s):
        if reply.ok is not None:
            vessel = parse_alive(str(reply.ok.key_expr))
            if vessel is not None:
                found.append(vessel)
    return sorted(set(found))


class Claim:
    """This vessel's token, held until close() (or the session's end)."""

    def __init__(self, token):
        self._token = token

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None


def claim_identity(session, vessel_id: str, system_id: int, timeout_s: float = QUERY_TIMEOUT_S) -> Claim:
    """Refuse (DuplicateVessel) if another live vessel has this id or system id; else declare this
    vessel's token. Keep the Claim: a token Zenoh no longer holds a reference to is undeclared."""
    problems = clashes(vessel_id, system_id, live_vessels(session, timeout_s))
    if problems:
        raise DuplicateVessel("refusing to start: " + "; ".join(problems) + ". Give each vessel its own "
                              "vessel.number (or link.vessel_id and mavlink.system_id), or stop the other one")
    return Claim(session.liveliness().declare_token(alive_key(vessel_id, system_id)))
