"""A fleet's router as a process, with users, passwords and the fleet's access control, for tests."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from autopilot.fleet.acl import acl_text
from autopilot.fleet.router import STATS_KEY
from drivers.zenoh_session import Security, zenoh_config
from testing.hil_support import ROOT, START_TIMEOUT_S, bench_overrides, free_port, spawn, stop

USERS = {"v1": "pw-v1", "v2": "pw-v2", "shore": "pw-shore"}


def wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def credentials(tmp_path: Path, users=USERS, vessels=("v1", "v2")) -> dict:
    """users file, one password file per user and the fleet's ACL file; their --set values."""
    users_file = tmp_path / "users.txt"
    users_file.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    for user, password in users.items():
        (tmp_path / f"{user}.password").write_text(password + "\n")
    (tmp_path / "acl.json5").write_text(acl_text(list(vessels)))
    return {"users_file": users_file, "acl_file": tmp_path / "acl.json5"}


def link_sets(tmp_path: Path, user: str) -> list[str]:
    return [f"link.user={user}", f"link.password_file={tmp_path / f'{user}.password'}"]


class RouterProcess:
    """`autopilot router` on 127.0.0.1:<free port> (or the given listen endpoint)."""

    def __init__(self, tmp_path: Path, extra=(), listen: str | None = None, name: str = "router",
                 netns: str | None = None):
        self.tmp_path, self.extra, self.name, self.netns = Path(tmp_path), list(extra), name, netns
        self.listen = listen or f"tcp/127.0.0.1:{free_port()}"
        self.runs = 0
        self.process: subprocess.Popen | None = None
        self.start()

    @property
    def endpoint(self) -> str:
        return self.listen

    def start(self) -> None:
        self.runs += 1
        self.log = self.tmp_path / f"{self.name}{self.runs}.log"
        self.report = self.tmp_path / f"{self.name}{self.runs}.json"
        self.process = spawn_in(self.netns, "autopilot.cli", ["router", "--report", str(self.report)],
                             [f'router.listen=["{self.listen}"]', "router.stats_period_s=0.2", *self.extra], self.log)
        wait_for(lambda: "listening on" in self.log.read_text() or self.process.poll() is not None,
                 START_TIMEOUT_S, "the router to listen")
        assert self.process.poll() is None, self.log.read_text()

    def stop(self) -> dict:
        assert stop(self.process) == 0, self.log.read_text()
        return json.loads(self.report.read_text())

    def kill(self) -> None:
        self.process.kill()
        self.process.wait()

    def close(self) -> None:
        if self.process is not None and self.process.poll() is None:
            stop(self.process)


def client(endpoint: str, user: str = "", password: str = "", *, tls_root_ca_file: str = "") -> zenoh.Session:
    return zenoh.open(zenoh_config(connect=[endpoint], mode="client",
                                   security=Security(user=user, password=password, tls_root_ca_file=tls_root_ca_file)))


class Collector:
    """Samples on a key expression, with an event for each arrival."""

    def __init__(self, session, key_expr: str):
        self.samples: list[tuple[str, bytes]] = []
        self.changed = threading.Condition()
        self.subscriber = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self.changed:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.changed.notify_all()

    def wait(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while not predicate(self.samples):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what}; got {self.samples[-5:]}")
                self.changed.wait(left)
        return self.samples

    def latest_json(self) -> dict | None:
        with self.changed:
            return json.loads(self.samples[-1][1]) if self.samples else None


def router_stats(shore) -> Collector:
    return Collector(shore, STATS_KEY)


def vessel_sets(tmp_path: Path, vessel_id: str, system_id: int, router: str, *, remote: bool = False,
                extra=()) -> list[str]:
    """A vessel (simulator and daemon) that is a client of `router` as user `vessel_id`."""
    return bench_overrides([f"link.vessel_id={vessel_id}", f"mavlink.system_id={system_id}", f"link.router={router}",
                            f"link.allow_remote={'true' if remote else 'false'}", "autopilot.guidance=station_keeping",
                            *link_sets(tmp_path, vessel_id), *extra],
                           state_dir=tmp_path / f"state-{vessel_id}-{system_id}")


def spawn_in(netns: str | None, module: str, args, overrides, log_path: Path) -> subprocess.Popen:
    """spawn(), inside a network namespace when one is given (`ip netns exec` execs the command
    itself, so the process is Python and signals reach it)."""
    if netns is None:
        return spawn(module, args, overrides, log_path)
    sets = [a for o in overrides for a in ("--set", o)]
    log = open(log_path, "w")
    return subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, "-m", module, *args, *sets], stdout=log,
                            stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


class VesselProcesses:
    """One vessel: a simulator and a daemon (with --report), optionally in a network namespace."""

    def __init__(self, tmp_path: Path, name: str, overrides, netns: str | None = None, simulator: bool = True):
        self.tmp_path, self.name, self.overrides, self.netns = Path(tmp_path), name, list(overrides), netns
        self.runs = {"simulator": 0, "daemon": 0}
        self.simulator = self.start_simulator() if simulator else None
        self.daemon = self.start_daemon()

    def _log(self, what: str) -> Path:
        return self.tmp_path / f"{self.name}-{what}{'' if self.runs[what] == 1 else self.runs[what]}.log"

    def start_simulator(self) -> subprocess.Popen:
        self.runs["simulator"] += 1
        self.simulator = spawn_in(self.netns, "simulator.cli", ["run"], self.overrides, self._log("simulator"))
        return self.simulator

    def start_daemon(self) -> subprocess.Popen:
        self.runs["daemon"] += 1
        self.report = self.tmp_path / f"{self.name}-daemon{self.runs['daemon']}.json"
        self.log = self._log("daemon")
        self.daemon = spawn_in(self.netns, "autopilot.cli", ["run", "--report", str(self.report)], self.overrides, self.log)
        return self.daemon

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.tmp_path.glob(f"{self.name}-*.log")))

    def stop_daemon(self) -> dict:
        assert stop(self.daemon) == 0, self.logs()
        return json.loads(self.report.read_text())

    def close(self) -> None:
        for process in (self.daemon, self.simulator):
            if process is not None and process.poll() is None:
                stop(process)
