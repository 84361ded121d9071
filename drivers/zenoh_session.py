"""Safe construction of Zenoh sessions for the CAN-over-Zenoh transport.

The stock ``zenoh.Config()`` listens on every interface (``tcp/[::]:0`` in peer
mode) and does multicast scouting on 224.0.0.224:7446.  Neither is acceptable on
the vessel network or in tests, so every session of this project is built by
:func:`zenoh_config`, which produces a config with *exactly* the endpoints the
caller gives, multicast scouting and gossip off, and no listener unless one is
asked for.  Endpoints are validated: only ``tcp/`` or ``udp/`` on a loopback
address (``127.0.0.0/8``, ``::1``, ``localhost``) unless the caller passes
``allow_remote=True`` (the real vessel), and never a wildcard, multicast or
broadcast address.

zenoh-python 1.x facts this module relies on:

* config keys: ``mode``, ``listen/endpoints``, ``connect/endpoints``,
  ``scouting/multicast/enabled``, ``scouting/gossip/enabled`` and
  ``open/return_conditions/declares`` (see :func:`zenoh_config`);
* ``Publisher.matching_status`` returns a ``MatchingStatus`` object (its
  ``.matching`` attribute is the bool, the object itself is always truthy)
  although the type stub says ``bool``;
* ``Publisher.declare_matching_listener(callback)`` calls ``callback`` with a
  ``MatchingStatus`` on every change.
"""

from __future__ import annotations

import ipaddress
import json
import threading
from collections.abc import Iterable

import zenoh

PROTOCOLS = ("tcp", "udp")
MODES = ("peer", "client", "router")


def _as_list(endpoints: Iterable[str] | str | None) -> list[str]:
    if endpoints is None:
        return []
    if isinstance(endpoints, str):  # "a,b" from a python-can config file
        return [e.strip() for e in endpoints.split(",") if e.strip()]
    return [str(e).strip() for e in endpoints]


def validate_endpoint(endpoint: str, *, allow_remote: bool = False, listening: bool = False) -> str:
    """Return ``endpoint`` if it is safe, else raise ``ValueError``.

    Accepted: ``tcp/HOST:PORT`` or ``udp/HOST:PORT`` (optionally followed by
    zenoh ``?metadata`` / ``#config``) where HOST is a loopback address, or, with
    ``allow_remote=True``, an explicit unicast address or host name.  Wildcard
    (``0.0.0.0``, ``[::]``), multicast and broadcast hosts are always refused.
    Port 0 is accepted only for a listener (the OS picks the port).
    """
    if not isinstance(endpoint, str):
        raise ValueError(f"zenoh endpoint must be a string, got {endpoint!r}")
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise ValueError(f"zenoh endpoint {endpoint!r}: protocol must be one of {PROTOCOLS}")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        host, bracket, port_s = address[1:].partition("]")
        if not bracket or not port_s.startswith(":"):
            raise ValueError(f"zenoh endpoint {endpoint!r}: expected [IPV6]:PORT")
        port_s = port_s[1:]
    else:
        host, colon, port_s = address.rpartition(":")
        if not colon or ":" in host:
            raise ValueError(f"zenoh endpoint {endpoint!r}: expected HOST:PORT")
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ValueError(f"zenoh endpoint {endpoint!r}: bad port {port_s!r}")
    if int(port_s) == 0 and not listening:
        raise ValueError(f"zenoh endpoint {endpoint!r}: cannot connect to port 0")
    if not host:
        raise ValueError(f"zenoh endpoint {endpoint!r}: missing host")
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        ip = None
    if ip is None:
        if host.lower() == "localhost":
            return endpoint
        if allow_remote and all(c.isalnum() or c in "-." for c in host):
            return endpoint
        raise ValueError(
            f"zenoh endpoint {endpoint!r}: host {host!r} is not a loopback address "
            "(pass allow_remote=True for a real network)")
    if ip.is_unspecified:
        raise ValueError(
            f"zenoh endpoint {endpoint!r}: wildcard address listens on/reaches all interfaces; "
            "name an explicit address")
    if ip.is_multicast or ip == ipaddress.IPv4Address("255.255.255.255"):
        raise ValueError(f"zenoh endpoint {endpoint!r}: multicast/broadcast address refused")
    if not ip.is_loopback and not allow_remote:
        raise ValueError(
            f"zenoh endpoint {endpoint!r}: {host} is not a loopback address "
            "(pass allow_remote=True for a real network)")
    return endpoint


def zenoh_config(listen: Iterable[str] | str = (), connect: Iterable[str] | str = (),
                 mode: str = "peer", *, allow_remote: bool = False) -> zenoh.Config:
    """Build a config with exactly ``listen``/``connect`` endpoints, no scouting, no gossip.

    An empty ``listen`` means no listener at all (the zenoh default would
    listen on every interface).  Raises ``ValueError`` on any unsafe endpoint.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    listen_l = [validate_endpoint(e, allow_remote=allow_remote, listening=True) for e in _as_list(listen)]
    connect_l = [validate_endpoint(e, allow_remote=allow_remote) for e in _as_list(connect)]
    return zenoh.Config.from_json5(json.dumps({
        "mode": mode,
        "listen": {"endpoints": listen_l},
        "connect": {"endpoints": connect_l},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # zenoh 1.10 with gossip off often waits out the whole scouting delay (500 ms)
        # in open() for the peers' initial declarations; callers wait on matching
        # status instead (wait_for_subscribers), so do not block open() for them.
        "open": {"return_conditions": {"declares": False}},
    }))


def open_session(listen: Iterable[str] | str = (), connect: Iterable[str] | str = (),
                 mode: str = "peer", *, allow_remote: bool = False) -> zenoh.Session:
    """``zenoh.open`` on a config from :func:`zenoh_config`."""
    return zenoh.open(zenoh_config(listen, connect, mode, allow_remote=allow_remote))


def _is_matching(status: object) -> bool:
    # zenoh-python 1.x returns MatchingStatus (with .matching); tolerate a bare bool.
    return bool(getattr(status, "matching", status))


def wait_for_subscribers(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Block until ``publisher`` has a matching subscriber; False on timeout.

    A put issued before the publisher knows the remote subscriber is silently
    dropped, so callers wait here before the first frame they care about.
    """
    if _is_matching(publisher.matching_status):
        return True
    matched = threading.Event()

    def on_change(status: object) -> None:
        if _is_matching(status):
            matched.set()

    listener = publisher.declare_matching_listener(on_change)
    try:
        # Re-check after declaring: the match may have happened in between.
        return _is_matching(publisher.matching_status) or matched.wait(max(0.0, timeout_s))
    finally:
        listener.undeclare()
