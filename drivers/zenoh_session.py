"""Safe construction of Zenoh sessions for the CAN-over-Zenoh transport.

The stock ``zenoh.Config()`` listens on every interface (``tcp/[::]:0`` in peer
mode) and does multicast scouting on 224.0.0.224:7446.  Neither is acceptable on
the vessel network or in tests, so every session of this project is built by
:func:`zenoh_config`, which produces a config with *exactly* the endpoints the
caller gives, multicast scouting and gossip off, and no listener unless one is
asked for.  Endpoints are validated: only ``tcp/``, ``udp/`` or ``tls/`` on a
loopback address (``127.0.0.0/8``, ``::1``, ``localhost``) unless the caller passes
``allow_remote=True`` (``link.allow_remote``: a vessel's network), and never a
wildcard, multicast or broadcast address.

:func:`link_session` is what the daemon, the simulator and the tools open: a client
of the fleet's router when ``link.router`` is set, else a peer on the given
endpoints, with the TLS files and user/password of :class:`Security`.

zenoh-python 1.x facts this module relies on:

* config keys: ``mode``, ``listen/endpoints``, ``connect/endpoints``,
  ``scouting/multicast/enabled``, ``scouting/gossip/enabled`` and
  ``open/return_conditions/declares`` (see :func:`zenoh_config`);
* ``Publisher.matching_status`` returns a ``MatchingStatus`` object (its
  ``.matching`` attribute is the bool, the object itself is always truthy)
  although the type stub says ``bool``;
* ``Publisher.declare_matching_listener(callback)`` calls ``callback`` with a
  ``MatchingStatus`` on every change;
* TLS files go under ``transport/link/tls`` (``root_ca_certificate``,
  ``listen_certificate``/``listen_private_key``, ``enable_mtls``,
  ``connect_certificate``/``connect_private_key``) and user/password under
  ``transport/auth/usrpwd`` (``user``, ``password``, ``dictionary_file``).
"""

from __future__ import annotations

import ipaddress
import json
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

PROTOCOLS = ("tcp", "udp", "tls")
MODES = ("peer", "client", "router")


def _as_list(endpoints: Iterable[str] | str | None) -> list[str]:
    if endpoints is None:
        return []
    if isinstance(endpoints, str):  # "a,b" from a python-can config file
        return [e.strip() for e in endpoints.split(",") if e.strip()]
    return [str(e).strip() for e in endpoints]


def validate_endpoint(endpoint: str, *, allow_remote: bool = False, listening: bool = False) -> str:
    """Return ``endpoint`` if it is safe, else raise ``ValueError``.

    Accepted: ``tcp/``, ``udp/`` or ``tls/HOST:PORT`` (optionally followed by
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


@dataclass(frozen=True)
class Security:
    """What a session proves and checks: TLS files, a user and password, and (a router) the users it
    admits. Empty strings mean "not used"."""

    tls_root_ca_file: str = ""  # the CA that signed the router's certificate (client) / clients' (mutual)
    tls_certificate_file: str = ""  # own certificate: a router's listener, or a client's for mutual TLS
    tls_private_key_file: str = ""
    tls_mutual: bool = False  # a router asks every client for a certificate signed by tls_root_ca_file
    user: str = ""
    password: str = ""
    users_file: str = ""  # a router's user:password lines

    def transport(self, mode: str) -> dict:
        tls: dict = {}
        if self.tls_root_ca_file:
            tls["root_ca_certificate"] = _existing(self.tls_root_ca_file, "TLS root CA")
        if self.tls_certificate_file or self.tls_private_key_file:
            if not (self.tls_certificate_file and self.tls_private_key_file):
                raise ValueError("TLS: a certificate needs its private key and a key its certificate")
            role = "listen" if mode == "router" else "connect"
            tls[f"{role}_certificate"] = _existing(self.tls_certificate_file, "TLS certificate")
            tls[f"{role}_private_key"] = _existing(self.tls_private_key_file, "TLS private key")
        if self.tls_mutual or (mode != "router" and self.tls_certificate_file):
            tls["enable_mtls"] = True  # a client sends its certificate only with this on too
        usrpwd: dict = {}
        if self.user:
            if not self.password:
                raise ValueError(f"zenoh user {self.user!r} has no password")
            usrpwd.update(user=self.user, password=self.password)
        if self.users_file:
            usrpwd["dictionary_file"] = _existing(self.users_file, "users file")
        out: dict = {}
        if tls:
            out["link"] = {"tls": tls}
        if usrpwd:
            out["auth"] = {"usrpwd": usrpwd}
        return out


def _existing(path: str, what: str) -> str:
    resolved = Path(path).expanduser()
    if not resolved.is_file():
        raise ValueError(f"{what} {path!r}: no such file")
    return str(resolved.resolve())


def read_password(path: str) -> str:
    """The first line of a password file (a secret kept out of configs, which get printed)."""
    try:
        lines = Path(path).expanduser().read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"password file {path!r}: cannot read it ({exc})") from None
    if not lines or not lines[0].strip():
        raise ValueError(f"password file {path!r}: the first line is empty")
    return lines[0].strip()


def zenoh_config(listen: Iterable[str] | str = (), connect: Iterable[str] | str = (),
                 mode: str = "peer", *, allow_remote: bool = False, security: Security | None = None,
                 extra: dict | None = None) -> zenoh.Config:
    """Build a config with exactly ``listen``/``connect`` endpoints, no scouting, no gossip.

    An empty ``listen`` means no listener at all (the zenoh default would
    listen on every interface).  Raises ``ValueError`` on any unsafe endpoint.
    ``extra`` adds top-level sections (a router's ``access_control``).
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    listen_l = [validate_endpoint(e, allow_remote=allow_remote, listening=True) for e in _as_list(listen)]
    connect_l = [validate_endpoint(e, allow_remote=allow_remote) for e in _as_list(connect)]
    security = security or Security()
    if any(e.startswith("tls/") for e in connect_l) and not security.tls_root_ca_file:
        raise ValueError("a tls/ endpoint needs link.tls_root_ca_file: the CA that signed the router's certificate")
    if any(e.startswith("tls/") for e in listen_l) and not security.tls_certificate_file:
        raise ValueError("a tls/ listener needs its certificate and private key (router.tls_*_file)")
    body = {
        "mode": mode,
        "listen": {"endpoints": listen_l},
        "connect": {"endpoints": connect_l},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # zenoh 1.10 with gossip off often waits out the whole scouting delay (500 ms)
        # in open() for the peers' initial declarations; callers wait on matching
        # status instead (wait_for_subscribers), so do not block open() for them.
        "open": {"return_conditions": {"declares": False}},
        **(extra or {}),
    }
    transport = security.transport(mode)
    if transport:
        body["transport"] = transport
    return zenoh.Config.from_json5(json.dumps(body))


def open_session(listen: Iterable[str] | str = (), connect: Iterable[str] | str = (),
                 mode: str = "peer", *, allow_remote: bool = False, security: Security | None = None) -> zenoh.Session:
    """``zenoh.open`` on a config from :func:`zenoh_config`."""
    return zenoh.open(zenoh_config(listen, connect, mode, allow_remote=allow_remote, security=security))


def link_security(link) -> Security:
    """The Security of a ``[link]`` config section (its password read from link.password_file)."""
    if link.user and not link.password_file:
        raise ValueError(f"link.user {link.user!r} needs link.password_file")
    return Security(tls_root_ca_file=link.tls_root_ca_file, tls_certificate_file=link.tls_certificate_file,
                    tls_private_key_file=link.tls_private_key_file, user=link.user,
                    password=read_password(link.password_file) if link.user else "")


def link_session(link, listen: Iterable[str] | str = (), connect: Iterable[str] | str = ()) -> zenoh.Session:
    """The session of a daemon, simulator or tool from its ``[link]`` section: a client of
    ``link.router`` when one is set (``listen``/``connect``, the one-laptop peer endpoints, are then
    not used: the router relays), else a peer exactly as ``open_session``."""
    security = link_security(link)
    if not link.router:
        return open_session(listen, connect, allow_remote=link.allow_remote, security=security)
    config = zenoh_config(connect=[link.router], mode="client", allow_remote=link.allow_remote, security=security)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot open a session with the Zenoh router at {link.router} (is it running, "
                              f"and are this vessel's credentials and CA the router's?): {exc}") from None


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
