"""`autopilot router`: a real Zenoh router from the Python package (`mode: "router"`), the place a
fleet's vessels and its shore station meet (docs/fleet.md). No relay of ours: the engine routes,
authenticates (TLS, user/password) and enforces the access control.

What this module adds around the engine:
- the router's config from `[router]` and `[link]`: explicit listen endpoints only (loopback unless
  link.allow_remote), TLS files, the users file, the ACL file;
- a log line for every client that connects or leaves (its zid, address, interface and, with TLS,
  the certificate's name);
- a count of what the access control refused, by user, message and key. The engine says so only in
  its trace log (`... is unauthorized to Put (ingress) on vessel/v2/telemetry`), so the router reads
  that log from a pipe on its own stdout and forwards every other line unchanged. What is counted
  is the engine's decisions: a put on an undeclared key is decided (and counted) sample by sample,
  a declared publisher once at its declaration, after which the engine drops its samples silently;
- `fleet/router/stats` every router.stats_period_s: clients, links, refusals, the router's CPU.
"""
from __future__ import annotations

import json
import logging
import os
import re
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh

from drivers.zenoh_session import Security, zenoh_config

log = logging.getLogger("autopilot.router")

STATS_KEY = "fleet/router/stats"
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIED = re.compile(r"Username\((?P<user>[^)]*)\).* is unauthorized to (?P<what>.+?) \((?P<flow>ingress|egress)\) "
                     r"on (?P<key>\S+)")
_ANY_USER = re.compile(r" on (?P<who>\S+) is unauthorized to (?P<what>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)")
# Samples a client sends. Queries are refused too but not counted: the engine checks every message
# kind once when a key expression is declared, and a vessel's own publisher would count as a query.
COUNTED = ("Put", "Delete")
_WHO = re.compile(r"(?P<zid>[0-9a-f]+) on \S*Username\((?P<user>[^)]*)\)")


def parse_identity(line: str) -> tuple[str, str] | None:
    """(zid, user name) from an ACL decision line: usrpwd leaves the link's identity empty, the
    access control knows who it decided for."""
    match = _WHO.search(_ANSI.sub("", line))
    return (match.group("zid"), match.group("user")) if match else None


def parse_denial(line: str) -> tuple[str, str, str] | None:
    """(user, message, key) of an ingress refusal in the engine's ACL log line; None otherwise."""
    line = _ANSI.sub("", line)
    if "is unauthorized" not in line:
        return None
    match = _DENIED.search(line) or _ANY_USER.search(line)
    if match is None or match.group("flow") != "ingress" or match.group("what") not in COUNTED:
        return None
    if "/" not in match.group("key"):  # a bare prefix ("vessel"): the engine's check of a declared key
        return None  # expression's prefix, never a sample (no vessel publishes on a one-chunk key)
    user = match.groupdict().get("user") or "(no user)"
    return user, match.group("what"), match.group("key")


def router_config(cfg) -> zenoh.Config:
    r, link = cfg.router, cfg.link
    security = Security(tls_root_ca_file=link.tls_root_ca_file if r.tls_mutual else "",
                        tls_certificate_file=r.tls_certificate_file, tls_private_key_file=r.tls_private_key_file,
                        tls_mutual=r.tls_mutual, users_file=r.users_file)
    if not r.listen:
        raise ValueError("router.listen is empty: a router needs an endpoint to listen on")
    config = zenoh_config(listen=list(r.listen), mode="router", allow_remote=link.allow_remote, security=security)
    if r.acl_file:
        path = Path(r.acl_file).expanduser()
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"router.acl_file {r.acl_file!r}: cannot read it ({exc})") from None
        try:
            config.insert_json5("access_control", text)
        except zenoh.ZError as exc:
            raise ValueError(f"router.acl_file {r.acl_file!r}: not a Zenoh access_control section: {exc}") from None
    return config


class _LogPipe:
    """The engine writes its log to fd 1: read it from a pipe, count the refusals, pass the rest on."""

    def __init__(self, on_denial, on_identity):
        self.on_denial, self.on_identity = on_denial, on_identity
        self._known: set[str] = set()
        self.out = os.fdopen(os.dup(1), "w", buffering=1)  # where the lines go on
        read_fd, write_fd = os.pipe()
        sys.stdout.flush()
        os.dup2(write_fd, 1)
        os.close(write_fd)
        sys.stdout = self.out  # Python's own prints bypass the pipe
        self._reader = os.fdopen(read_fd, "r", errors="replace")
        self._thread = threading.Thread(target=self._run, name="router-log", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for line in self._reader:
            if ACL_TARGET in line and "authorized to" in line:
                who = parse_identity(line)
                if who is not None and who[0] not in self._known:
                    self._known.add(who[0])
                    self.on_identity(*who)
                denial = parse_denial(line)
                if denial is not None:
                    self.on_denial(denial)
                continue  # the per-message decisions are counted, not printed
            self.out.write(line)


class Router:
    def __init__(self, cfg):
        self.cfg = cfg
        self.denied: Counter = Counter()
        self.links: dict[str, dict] = {}  # zid -> who
        self.users: dict[str, str] = {}  # zid -> user name, as the access control names it
        self.connects = self.disconnects = 0
        self._lock = threading.Lock()
        config = router_config(cfg)  # every bad file or endpoint fails here, before anything runs
        self._pipe = None
        if cfg.router.count_denied and cfg.router.acl_file:
            os.environ["RUST_LOG"] = f"{os.environ.get('RUST_LOG') or 'warn'},{ACL_TARGET}=trace"
            self._pipe = _LogPipe(self._on_denial, self._on_identity)
            zenoh.try_init_log_from_env()
        self.session = zenoh.open(config)
        self._listener = self.session.info.declare_link_events_listener(self._on_link, history=True)
        self._stats = self.session.declare_publisher(STATS_KEY)
        self.t0_s, self.cpu0_s = time.monotonic(), time.process_time()
        log.info("Zenoh router %s listening on %s%s%s%s", self.session.info.zid(), ", ".join(cfg.router.listen),
                 ", TLS" if cfg.router.tls_certificate_file else "", ", user/password" if cfg.router.users_file else "",
                 f", access control {cfg.router.acl_file}" if cfg.router.acl_file else "")

    def _on_denial(self, denial: tuple[str, str, str]) -> None:
        with self._lock:
            first = denial not in self.denied
            self.denied[denial] += 1
        if first:
            log.warning("access control refused %s's %s on %s (counting the rest)", *denial)

    def _on_identity(self, zid: str, user: str) -> None:
        with self._lock:
            self.users[zid] = user
            if zid in self.links:
                self.links[zid]["user"] = user
        log.info("client %s is user %s", zid, user)

    def _on_link(self, event) -> None:
        link = event.link
        who = {"zid": str(link.zid), "address": str(link.dst), "interfaces": list(link.interfaces),
               "identity": str(link.auth_identifier) if link.auth_identifier is not None else ""}
        with self._lock:
            if event.kind == zenoh.SampleKind.PUT:
                who["user"] = self.users.get(who["zid"], "")
                self.links[who["zid"]] = who
                self.connects += 1
            else:
                self.links.pop(who["zid"], None)
                self.disconnects += 1
        log.info("client %s %s from %s on %s%s", who["zid"], "connected" if event.kind == zenoh.SampleKind.PUT
                 else "left", who["address"], ",".join(who["interfaces"]) or "?",
                 f" as {who['identity']}" if who["identity"] else "")

    def stats(self) -> dict:
        with self._lock:
            denied = [{"user": u, "message": m, "key": k, "count": n} for (u, m, k), n in sorted(self.denied.items())]
            return {"t_s": time.monotonic(), "zid": str(self.session.info.zid()), "clients": len(self.links),
                    "links": list(self.links.values()), "connects": self.connects, "disconnects": self.disconnects,
                    "denied_total": sum(self.denied.values()), "denied": denied,
                    "cpu_s": time.process_time() - self.cpu0_s, "uptime_s": time.monotonic() - self.t0_s}

    def run(self, stop: threading.Event, duration_s: float | None = None) -> dict:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        period_s = self.cfg.router.stats_period_s
        while not stop.is_set():
            self._stats.put(json.dumps(self.stats()))
            wait = period_s if deadline is None else min(period_s, deadline - time.monotonic())
            if wait <= 0 or stop.wait(wait):
                break
        report = self.stats()
        log.info("router stopping: %d clients, %d connects, %d messages refused", report["clients"],
                 report["connects"], report["denied_total"])
        return report

    def close(self) -> None:
        for thing in (self._listener, self._stats):
            try:
                thing.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()
