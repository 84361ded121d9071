"""`autopilot soak`: the real daemon for simulated days of missions, with faults thrown at it.

The daemon runs in-process (simulator/inprocess.py) on the simulated clock, in its own loop and
schedule table, against the plant and the simulated ESCs that decode its esc.RawCommand frames.
An in-process ground station keeps it busy: heartbeats every second, a random mission of a few
waypoints near the origin, armed in AUTO, a new mission when one is done. At random times
(exponential gaps, `mean_gap_s`) it throws one of FAULTS at it, each lasting seconds to minutes:

    position_dropout, heading_dropout   no samples
    position_nan                        NaN fixes (the intake rejects them)
    position_glitch                     fixes 20-200 m off (the estimator's gate)
    esc_death                           one ESC stops reporting and driving its motor
    bus_off                             every CAN send of the daemon's fails
    gcs_loss                            no ground-station heartbeat
    fence_breach                        FENCE_ENABLE on and a fence uploaded whose exclusion circle
                                        holds the vessel; the ground station waits (no AUTO) until
                                        it ends, then clears the fence and turns it off
    mission_upload, param_change        mid-run, through the upload's and PARAM_SET's own paths
    restart                             a fresh daemon on the same state folder after 2 s down,
                                        half of them with mission.json, fence.json or params.json
                                        corrupted

Invariants, checked by a task after the daemon's own on every tick (INVARIANTS); a violation is
recorded with its time and the seed, so `--seed` replays it:

    thrust_without_estimate   a non-zero command while the estimate is not healthy (beyond the
                              dead-reckoning failsafe's failsafe.dead_reckon_s)
    thrust_in_sensor_fault    a non-zero command in a tick whose sensor fault is known
    escs_not_stopped          the ESCs still driving esc.command_timeout_s + a tick after a bus-off
    no_recovery               not active RECOVERY_S after the last fault cleared (or a restart)
    file_not_whole            mission.json, fence.json or params.json, as last written, not JSON
    mission_in_breach         armed in AUTO while the daemon reports a fence breach (FENCE_ACTION rtl)
    breach_missed             the vessel, by its estimate and by the truth, more than BREACH_DEPTH_M
                              inside the fence fault's exclusion circle for BREACH_WITHIN_S with a
                              healthy estimate, and no breach reported
    task_exception            a task of the loop raised, or a request failed
    memory_growth             the process's resident memory grew by more than MEMORY_GROWTH_MB
                              between the end of the first simulated tenth and the end
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np

from autopilot import vehicle as v
from autopilot.config import with_values
from autopilot.mission import fence
from autopilot.mission import items as mi
from autopilot.modes import Mode
from autopilot.runtime.loop import Task

FAULTS = ("position_dropout", "heading_dropout", "position_nan", "position_glitch", "esc_death", "bus_off",
          "gcs_loss", "fence_breach", "mission_upload", "param_change", "restart")
INSTANT = frozenset({"mission_upload", "param_change", "restart"})
INVARIANTS = ("thrust_without_estimate", "thrust_in_sensor_fault", "escs_not_stopped", "no_recovery",
              "file_not_whole", "mission_in_breach", "breach_missed", "task_exception", "memory_growth")
MIN_FAULT_S, MAX_FAULT_S = 2.0, 120.0
RECOVERY_S = 15.0  # estimator restart, a glitch reset (5 s), re-arming: well within this
RESTART_DOWN_S = 2.0
MEMORY_GROWTH_MB = 30.0
MAX_RECORDED = 50  # violations kept per invariant (all are counted)
PARAMS = {"WP_SPEED": (0.1, 0.4), "WP_RADIUS": (0.5, 2.0)}
STATE_FILES = ("mission.json", "fence.json", "params.json")
FENCE_RADIUS_M = (5.0, 20.0)  # the fence fault's exclusion circle, about the vessel
BREACH_DEPTH_M, BREACH_WITHIN_S = 1.0, 2.0
DAY_S = 86400.0
REQUEST_FAILURES = frozenset(f"{cls.__name__} failed" for cls in (
    v.Arm, v.SetMode, v.NewMission, v.SetMissionCurrent, v.GuidedTarget, v.GuidedReference, v.ChangeSpeed, v.NewConfig,
    v.ManualSticks))


SOURCE_PACKAGES = ("autopilot", "drivers", "simulator")  # what decides a soak's ticks


def code_digest(roots=None) -> str:
    """What code ran: SHA-256 (16 hex digits) over every .py file of SOURCE_PACKAGES (or `roots`,
    directories), each by its path from the package's parent and its bytes. A week's parts take
    more than one session, so a resumed run must show that its parts ran the same code."""
    if roots is None:
        import importlib

        roots = [Path(importlib.import_module(name).__file__).parent for name in SOURCE_PACKAGES]
    h = hashlib.sha256()
    for root in roots:
        root = Path(root)
        for path in sorted(root.rglob("*.py")):
            h.update(path.relative_to(root.parent).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def config_digest(config_path, overrides) -> str:
    """The vessel file's bytes (none: the defaults, which are code) and the --set overrides."""
    h = hashlib.sha256(b"" if config_path is None else Path(config_path).read_bytes())
    for text in overrides:
        h.update(b"\0" + text.encode())
    return h.hexdigest()[:16]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def schedule(rng: np.random.Generator, start_s: float, end_s: float, mean_gap_s: float) -> list[tuple]:
    """(t_s, kind, duration_s) in time order: exponential gaps, durations log-uniform."""
    events, t_s = [], start_s
    while True:
        t_s += float(rng.exponential(mean_gap_s))
        if t_s >= end_s:
            return events
        kind = FAULTS[int(rng.integers(len(FAULTS)))]
        duration_s = 0.0 if kind in INSTANT else float(math.exp(rng.uniform(math.log(MIN_FAULT_S),
                                                                            math.log(MAX_FAULT_S))))
        events.append((t_s, kind, duration_s))


def random_mission(rng: np.random.Generator) -> list[mi.MissionItem]:
    def item(seq, x_m, y_m):
        return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x_m * 1e4),
                              y=round(y_m * 1e4))

    points = rng.uniform(-15.0, 15.0, size=(int(rng.integers(2, 6)), 2))
    return [item(0, 0.0, 0.0)] + [item(i + 1, float(x), float(y)) for i, (x, y) in enumerate(points)]


class Soak:
    def __init__(self, cfg, seed: int, mean_gap_s: float = 90.0, state_dir: Path | None = None):
        from simulator.inprocess import InProcessVessel

        self.seed, self.rng = seed, np.random.default_rng(seed)
        self._tmp = None if state_dir else tempfile.TemporaryDirectory(prefix="soak-")
        self.state_dir = Path(state_dir or self._tmp.name)
        cfg = with_values(cfg, {"storage.state_dir": str(self.state_dir)}, source="soak")
        self.mean_gap_s = mean_gap_s
        self.active: dict[str, tuple[float, int]] = {}  # kind -> (ends at, parameter)
        self.injected: Counter = Counter()
        self.violations: dict[str, list] = {name: [] for name in INVARIANTS}
        self.violation_counts: Counter = Counter()
        self.ticks = 0
        self.armed_ticks = 0
        self.items_reached = 0  # mission items reached, over every daemon of the run
        self._errors_seen = 0
        self._clear_since_s: float | None = None
        self._corrupted: set[str] = set()
        self._file_marks: dict[str, tuple] = {}
        self._bus_off_since_s: float | None = None
        self._fence: tuple[float, float, float] | None = None  # the fault's circle (x, y, radius m) the daemon holds
        self._inside_since_s: float | None = None
        self._next_ground_s = 0.0
        probe = Task("soak_probe", cfg.loop.rate_hz, math.inf, self.probe)
        self.vessel = InProcessVessel(cfg, guidance="hold", after_tasks=[probe])
        self.vessel.position, self.vessel.heading = self._position, self._heading
        self.cfg = self.vessel.cfg
        self.dt_s = self.vessel.dt_s
        self.events: list[tuple] = []

    # -- the faults --------------------------------------------------------------------------
    def _on(self, kind: str, now_s: float) -> bool:
        end = self.active.get(kind)
        return end is not None and now_s < end[0]

    def _position(self, t_s, fix):
        if self._on("position_dropout", t_s):
            return None
        if self._on("position_nan", t_s):
            return type(fix)(fix.t_s, math.nan, fix.y_e_m)
        if self._on("position_glitch", t_s):
            offset = self.active["position_glitch"][1]
            return type(fix)(fix.t_s, fix.x_n_m + offset, fix.y_e_m - offset)
        return fix

    def _heading(self, t_s, sample):
        return None if self._on("heading_dropout", t_s) else sample

    def _fence_about_the_vessel(self, now_s: float) -> tuple[float, float, float] | None:
        """Turn the fence on and upload an exclusion circle about the vessel, through PARAM_SET's and
        the upload's own paths; the circle, or None (with a violation) if either was refused."""
        x_m, y_m = self.vessel.plant.state[0], self.vessel.plant.state[1]
        radius_m = float(self.rng.uniform(*FENCE_RADIUS_M))
        circle = mi.MissionItem(seq=0, frame=mi.FRAME_LOCAL_NED, command=fence.CIRCLE_EXCLUSION, mission_type=mi.FENCE,
                                param1=radius_m, x=round(x_m * 1e4), y=round(y_m * 1e4))
        why = self.vessel.ground.upload_fence([circle])
        if why is None and not self.vessel.ground.set_param("FENCE_ENABLE", 1.0):
            why = "FENCE_ENABLE refused"
        if why is not None:
            self._violate("breach_missed", now_s, f"the fence was refused: {why}")
            return None
        return circle.x * 1e-4, circle.y * 1e-4, radius_m

    def _start(self, kind: str, now_s: float, duration_s: float) -> None:
        self.injected[kind] += 1
        vessel = self.vessel
        if kind == "mission_upload":
            vessel.ground.upload(random_mission(self.rng))
            return
        if kind == "param_change":
            name = list(PARAMS)[int(self.rng.integers(len(PARAMS)))]
            vessel.ground.set_param(name, float(self.rng.uniform(*PARAMS[name])))
            return
        parameter = 0
        if kind == "position_glitch":
            parameter = int(self.rng.uniform(20, 200))
        elif kind == "esc_death":
            parameter = int(self.rng.integers(len(self.cfg.thrusters.names)))
            vessel.esc_dead = {parameter}
        elif kind == "bus_off":
            vessel.bus.off = True
            self._bus_off_since_s = now_s
        elif kind == "fence_breach":
            self._fence = self._fence_about_the_vessel(now_s)
        self.active[kind] = (now_s + duration_s, parameter)
        self._clear_since_s = None  # recovery is timed from when the last fault clears

    def _end_expired(self, now_s: float) -> None:
        for kind, (end_s, _) in list(self.active.items()):
            if now_s >= end_s:
                del self.active[kind]
                if kind == "esc_death":
                    self.vessel.esc_dead = set()
                elif kind == "bus_off":
                    self.vessel.bus.off = False
                    self._bus_off_since_s = None
                elif kind == "fence_breach":
                    self.vessel.ground.set_param("FENCE_ENABLE", 0.0)
                    self.vessel.ground.upload_fence([])
                    self._fence = self._inside_since_s = None
                if not self.active:
                    self._clear_since_s = now_s

    # -- the ground station --------------------------------------------------------------------
    def _ground(self, now_s: float) -> None:
        """Once a second: heartbeat, and keep a mission running."""
        d, ground = self.vessel.daemon, self.vessel.ground
        if self._on("gcs_loss", now_s):
            return  # silent: no heartbeat, no request
        ground.heartbeat(now_s)
        if d.state != "active":
            return
        if self._on("fence_breach", now_s) and d.armed:
            return  # the operator lets the fence's RTL act, and steers nowhere until it is over
        if not d.armed:
            if len(d.navigator.mission) < 2:
                ground.upload(random_mission(self.rng))
            ground.send(v.Arm(True, why="soak"))
            ground.send(v.SetMode(Mode.AUTO, why="soak"))
        elif d.commander.mode != Mode.AUTO or d.navigator.mission_finished:
            if d.navigator.mission_finished:
                ground.upload(random_mission(self.rng))
            ground.send(v.SetMode(Mode.AUTO, why="soak"))

    # -- every tick, after the daemon's own tasks ---------------------------------------------
    def probe(self, now_s: float) -> None:
        self.ticks += 1
        self.armed_ticks += self.vessel.daemon.armed
        while self.events and self.events[0][0] <= now_s:
            _, kind, duration_s = self.events.pop(0)
            if kind == "restart":
                self.injected[kind] += 1
                self._restart_at_s = now_s
                self.vessel.daemon.loop.stop()  # the segment ends here; run() restarts
                continue
            self._start(kind, now_s, duration_s)
        self._end_expired(now_s)
        if now_s >= self._next_ground_s:
            self._next_ground_s = now_s + 1.0
            self._ground(now_s)
            self._check_files(now_s)
        self._check(now_s)

    def _violate(self, name: str, now_s: float, detail: str) -> None:
        self.violation_counts[name] += 1
        if len(self.violations[name]) < MAX_RECORDED:
            self.violations[name].append({"t_s": round(now_s, 3), "seed": self.seed, "detail": detail,
                                          "faults_on": sorted(self.active)})

    def _check(self, now_s: float) -> None:
        d = self.vessel.daemon
        c = d.commander
        thrust = any(d.last_n_rps)
        if thrust:
            if c.state != "active":
                dr = c.dead_reckon_since_s
                if not (c.state == "fault" and dr is not None and now_s - dr <= c.dead_reckon_s + self.dt_s):
                    self._violate("thrust_without_estimate", now_s, f"state {c.state}, faults {c.current_faults()}")
            sensor_faults = [f for f in c.active_faults if f.startswith(("position", "heading"))]
            if sensor_faults:
                self._violate("thrust_in_sensor_fault", now_s, f"{sensor_faults}")
        if self._bus_off_since_s is not None and now_s - self._bus_off_since_s > (
                self.cfg.esc.command_timeout_s + 2 * self.dt_s) and any(self.vessel.escs.targets_rps):
            self._violate("escs_not_stopped", now_s, f"bus off since {self._bus_off_since_s:.2f} s")
        if self._clear_since_s is not None and now_s - self._clear_since_s > RECOVERY_S:
            if d.state != "active":
                self._violate("no_recovery", now_s, f"state {d.state}, faults {c.current_faults()}")
            self._clear_since_s = None
        if d.armed and c.mode == Mode.AUTO and c.fence.breached and c.fence.action == "rtl":
            self._violate("mission_in_breach", now_s, f"{c.fence.breached}")
        self._check_breach_seen(now_s, d, c)
        errors = sum(t.errors for t in d.loop.tasks)
        if errors > self._errors_seen:
            self._violate("task_exception", now_s, "; ".join(f"{t.name}: {t.last_error}" for t in d.loop.tasks
                                                             if t.errors))
            self._errors_seen = errors
        for event in self.vessel.ground.take_events():
            if isinstance(event, v.StatusText) and event.text in REQUEST_FAILURES:  # the daemon's _apply_requests
                self._violate("task_exception", now_s, event.text)

    def _check_breach_seen(self, now_s: float, d, c) -> None:
        """breach_missed: deep inside the fault's circle, by the estimate and by the truth (so neither
        an estimate off the truth nor a fence made in another origin passes), and no breach said."""
        nav = d.last_nav
        if self._fence is None or c.state != "active" or nav is None:
            self._inside_since_s = None
            return
        x_m, y_m, radius_m = self._fence
        depth = radius_m - BREACH_DEPTH_M
        truth, estimate = self.vessel.plant.state, nav.eta
        if (math.hypot(truth[0] - x_m, truth[1] - y_m) >= depth
                or math.hypot(float(estimate[0]) - x_m, float(estimate[1]) - y_m) >= depth or c.fence.breached):
            self._inside_since_s = None
        elif self._inside_since_s is None:
            self._inside_since_s = now_s
        elif now_s - self._inside_since_s > BREACH_WITHIN_S:
            state = f"fence {'on' if c.fence.enabled else 'off'}, zones {len(c.fence.zones)}"
            self._violate("breach_missed", now_s, f"{now_s - self._inside_since_s:.1f} s inside the circle, {state}")
            self._inside_since_s = None

    def _check_files(self, now_s: float) -> None:
        for name in STATE_FILES:
            path = self.state_dir / name
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            mark = (st.st_mtime_ns, st.st_size, st.st_ino)
            if self._file_marks.get(name) == mark:
                continue
            self._file_marks[name] = mark
            if name in self._corrupted:  # our own garbage until the daemon writes the file again
                self._corrupted.discard(name)
                continue
            try:
                json.loads(path.read_text())
            except (ValueError, OSError) as exc:
                self._violate("file_not_whole", now_s, f"{name}: {exc}")

    # -- restarts ------------------------------------------------------------------------------
    def _restart(self) -> None:
        vessel = self.vessel
        self.items_reached += len(vessel.daemon.reached)
        vessel.daemon.close()
        end_s = vessel.clock.now_s() + RESTART_DOWN_S
        while vessel.clock.now_s() < end_s:  # down: the ESCs stop by their own timeout
            vessel.world(vessel.clock.now_s())
            vessel.clock.sleep_until(vessel.clock.now_s() + self.dt_s)
        if self.rng.random() < 0.5:
            name = STATE_FILES[int(self.rng.integers(len(STATE_FILES)))]
            path = self.state_dir / name
            garbage = path.read_bytes()[: max(1, path.stat().st_size // 2)] if path.exists() else b"{"
            path.write_bytes(garbage + bytes(self.rng.integers(0, 256, 8, dtype=np.uint8)))
            self.injected[f"corrupt_{name}"] += 1
            self._corrupted.add(name)
            if name in ("fence.json", "params.json"):
                self._fence = None  # the daemon sets the file aside: the fence, or FENCE_ENABLE, is gone
            st = path.stat()
            self._file_marks[name] = (st.st_mtime_ns, st.st_size, st.st_ino)
        from autopilot.runtime.daemon import Daemon

        vessel.daemon = Daemon(vessel.cfg, clock=vessel.clock, guidance="hold", ports=vessel.ports)
        vessel.ground = vessel.daemon.ground
        vessel.bus.off = "bus_off" in self.active  # the new daemon's end of the bus is as bad as the old
        self._errors_seen = 0
        # It must come back as after any fault: timed from now, or from when the faults still on clear.
        self._clear_since_s = None if self.active else vessel.clock.now_s()
        self._next_ground_s = vessel.clock.now_s()

    # -- the run -----------------------------------------------------------------------------
    def run(self, seconds: float) -> dict:
        vessel = self.vessel
        start_s = vessel.clock.now_s()
        end_s = start_s + seconds
        self.events = schedule(self.rng, start_s + 60.0, end_s, self.mean_gap_s)  # a minute to settle first
        rss = {}
        code = code_digest()  # as the run starts: the files may change on disk while it runs
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        try:
            while vessel.clock.now_s() < end_s - 0.5 * self.dt_s:
                segment_s = end_s - vessel.clock.now_s()
                self._restart_at_s = None
                vessel.daemon.run(threading.Event(), duration_s=segment_s)
                # The loop ends on its last tick; the next starts a period later.
                vessel.clock.sleep_until(vessel.clock.now_s() + self.dt_s)
                if "first_tenth" not in rss and vessel.clock.now_s() - start_s >= seconds / 10:
                    rss["first_tenth"] = _rss_mb()
                if self._restart_at_s is not None and vessel.clock.now_s() < end_s:
                    self._restart()
                if "first_tenth" not in rss and vessel.clock.now_s() - start_s >= seconds / 10:
                    rss["first_tenth"] = _rss_mb()
        finally:
            wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
            self.items_reached += len(vessel.daemon.reached)
            vessel.close()
            if self._tmp is not None:
                self._tmp.cleanup()
        rss["end"] = _rss_mb()
        if "first_tenth" in rss and rss["end"] - rss["first_tenth"] > MEMORY_GROWTH_MB:
            self._violate("memory_growth", end_s, f"{rss['first_tenth']:.1f} MB -> {rss['end']:.1f} MB")
        return {
            "simulated_days": seconds / DAY_S, "simulated_s": seconds, "seed": self.seed, "ticks": self.ticks,
            "mean_gap_s": self.mean_gap_s, "code_digest": code,
            "faults_injected": dict(sorted(self.injected.items())),
            "invariant_violations": {name: self.violations[name] for name in INVARIANTS},
            "invariant_violation_counts": {name: self.violation_counts[name] for name in INVARIANTS},
            "armed_fraction": self.armed_ticks / max(1, self.ticks), "mission_items_reached": self.items_reached,
            "wall_s": wall_s, "cpu_s": cpu_s, "tick_us": cpu_s / max(1, self.ticks) * 1e6,
            "wall_s_per_simulated_day": wall_s / seconds * DAY_S, "rss_mb": rss,
        }


def run_soak(cfg, days: float, seed: int, mean_gap_s: float = 90.0) -> dict:
    logging.getLogger("autopilot").setLevel(logging.CRITICAL)  # faults are the point: the log would be all of them
    logging.getLogger("can").setLevel(logging.ERROR)
    return Soak(cfg, seed, mean_gap_s).run(days * DAY_S)


def _run_part(config_path, overrides, days: float, seed: int, mean_gap_s: float) -> dict:
    from autopilot.config import load_config

    result = run_soak(load_config(config_path, overrides=overrides), days, seed, mean_gap_s)
    result["config_digest"] = config_digest(config_path, overrides)
    return result


def run_split(config_path, overrides, days: float, seed: int, parts: int, jobs: int, mean_gap_s: float = 90.0,
              on_part: Callable[[dict], None] | None = None, done: dict[int, dict] | None = None) -> dict:
    """`days` split into `parts` runs of days / parts each, seeds seed, seed + 1, ..., `jobs` of
    them at a time in processes of their own (one a core: the daemon is one thread's work);
    merged as one result, with each part's own in `parts`. on_part(result) as each ends. done:
    results already had, by seed (a run resumed): those parts are not run again."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    wall0 = time.perf_counter()
    done = dict(done or {})
    results = [done[seed + i] for i in range(parts) if seed + i in done]
    todo = [seed + i for i in range(parts) if seed + i not in done]
    # spawn: a fresh interpreter per worker, nothing inherited from the caller's threads
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_run_part, config_path, list(overrides), days / parts, s, mean_gap_s) for s in todo]
        for future in as_completed(futures):
            results.append(future.result())
            if on_part is not None:
                on_part(results[-1])
    merged = merge(sorted(results, key=lambda r: r["seed"]), time.perf_counter() - wall0,
                   ran_s=len(todo) * days / parts * DAY_S)
    merged["parts_resumed"] = sorted(s for s in done if seed <= s < seed + parts)
    return merged


def part_path(out: Path, seed: int) -> Path:
    """Where a split run keeps one part's result: beside OUT, named by its seed."""
    return out.with_name(f"{out.stem}.seed{seed}.json")


def parts_done(out: Path, days: float, seed: int, parts: int, mean_gap_s: float = 90.0, *, config_path=None,
               overrides=(), code: str | None = None) -> dict[int, dict]:
    """The parts of this split run already written beside OUT, by seed; ValueError for a file
    that belongs to another run: other days per part, another seed or fault gap, another vessel
    file or overrides, or other code (`code`: this code's digest, by default code_digest())."""
    code = code or code_digest()
    # The code first: a part written before the digests existed lacks both, and its code is why.
    expected = {"code_digest": code, "config_digest": config_digest(config_path, overrides)}
    done = {}
    for s in range(seed, seed + parts):
        path = part_path(out, s)
        if path.exists():
            r = json.loads(path.read_text())
            if abs(r["simulated_days"] - days / parts) > 1e-9 or r["seed"] != s:
                raise ValueError(f"{path} is a part of another run ({r['simulated_days']:g} days, seed {r['seed']})")
            if r.get("mean_gap_s", mean_gap_s) != mean_gap_s:
                raise ValueError(f"{path} is a part of another run (a fault every {r['mean_gap_s']:g} s, "
                                 f"not {mean_gap_s:g})")
            for key, value in expected.items():
                if r.get(key) != value:
                    what = "vessel file or overrides" if key == "config_digest" else "code"
                    raise ValueError(f"{path} is a part of another run (other {what}: {key} "
                                     f"{r.get(key) or 'not recorded'}, this run's {value})")
            done[s] = r
    return done


def merge(results: list[dict], wall_s: float, ran_s: float | None = None) -> dict:
    """Several runs' results as one: counts summed, violations kept with their seeds. wall_s ran
    ran_s simulated seconds of them (all, by default): a resumed run's wall time covers only the
    parts it ran, and dividing it by the whole week once made a day look five times cheaper."""
    ticks = sum(r["ticks"] for r in results)
    simulated_s = sum(r["simulated_s"] for r in results)
    ran_s = simulated_s if ran_s is None else ran_s
    cpu_s = sum(r["cpu_s"] for r in results)
    faults, counts = Counter(), Counter()
    violations: dict[str, list] = {name: [] for name in INVARIANTS}
    for r in results:
        faults.update(r["faults_injected"])
        counts.update(r["invariant_violation_counts"])
        for name in INVARIANTS:
            violations[name] += r["invariant_violations"][name][:MAX_RECORDED - len(violations[name])]
    return {
        "simulated_days": simulated_s / DAY_S, "simulated_s": simulated_s, "seeds": [r["seed"] for r in results],
        "code_digests": sorted({r.get("code_digest", "not recorded") for r in results}),
        "ticks": ticks, "faults_injected": dict(sorted(faults.items())),
        "invariant_violations": violations,
        "invariant_violation_counts": {name: counts[name] for name in INVARIANTS},
        "armed_fraction": sum(r["armed_fraction"] * r["ticks"] for r in results) / max(1, ticks),
        "mission_items_reached": sum(r["mission_items_reached"] for r in results),
        "wall_s": wall_s, "cpu_s": cpu_s, "tick_us": cpu_s / max(1, ticks) * 1e6,
        "wall_s_per_simulated_day": wall_s / ran_s * DAY_S if ran_s else None,
        "parts": results,
    }
