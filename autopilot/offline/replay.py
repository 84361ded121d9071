"""`autopilot replay FILE`: a flight log run back through a fresh daemon, tick by tick.

The log holds every input that decides a command, with its time on the daemon's clock
(docs/logging.md, "What the log holds for replay"). This builds the configuration from the log's
CFG records (then `--config`/`--set`), starts a real `Daemon` on replay ports (`replay_ports`: a
real ThrusterDriver on an in-process CAN bus with nothing on the other end, an in-process ground
station) on a simulated clock, and for each logged tick, in file order:

    the samples the tick read (SPOS, SHDG) are offered to the daemon's own SampleIntake at their
    arrival times, the refusals (REJ) refused through it; the esc.Status (ESC) and BatteryInfo
    (BAT) go into the driver's mailboxes with their arrival times; the ground-station requests the
    tick applied (REQ, with CMD for a mission and CFG for a parameter's value) are queued; the GCS
    heartbeat time (TICK GcsT) is the ground station's; a send the bus refused (CANF) is refused
    again; then the daemon's control task runs at the tick's exact time T.

The replayed shaft-speed commands are compared with the logged THR N1.. each tick. With the same
code and configuration a `log.when = always` log replays bit for bit (difference 0.0). A file of
`log.when = armed` starts at an arming: the estimator's and controller's state before it is not in
the file, so its replay starts fresh from the file's first samples and is not expected to match
exactly. The replay is open loop with respect to the plant: the logged samples came from the
logged commands, so `--set` shows what the changed code or gain would have commanded on the
same measurements, not where the vessel would have gone.
"""
from __future__ import annotations

import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from autopilot import vehicle as v
from autopilot.config import ConfigError, load_config, with_values
from autopilot.messages import HeadingSample, PositionFix
from autopilot.mission.items import MissionItem
from autopilot.modes import Mode
from autopilot.offline.logtools import MODE_NAMES, Log, literal_value
from autopilot.runtime.clock import SimulatedClock
from autopilot.runtime.ports import Ports

OPEN_LOOP_NOTE = ("open loop with respect to the plant: the logged samples came from the logged commands, so a "
                  "changed run shows what it would have commanded on the same measurements, not where the vessel "
                  "would have gone")
NOT_COMPLETE_NOTE = ("a log.when = armed file starts at an arming: the estimator's and controller's state before "
                     "it is not in the log, so the replay starts fresh from the file's first samples and the "
                     "arming is forced (log with log.when = always for a bit-for-bit replay)")


class ReplayError(ValueError):
    """A log that cannot be replayed (no ticks, a configuration this code cannot load)."""


class ReplayClock(SimulatedClock):
    """The simulated clock, set to each logged time: a sample offered at its arrival may have
    arrived after the tick's wake-up (the daemon reads its mailboxes just after it), so the
    clock may be set back to the tick's time."""

    def set_s(self, t_s: float) -> None:
        self._t_s = float(t_s)


def _replay_bus_class():
    from simulator.inprocess import InProcessBus

    class ReplayBus(InProcessBus):
        """An in-process CAN bus nobody listens on; `fail`: the error text of a send to refuse."""

        fail: str | None = None

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            if self.fail is not None:
                raise can.CanOperationError(self.fail)
            super().send(msg, timeout)

    return ReplayBus


_channels = iter(range(1, 1 << 62))


def replay_ports(daemon) -> Ports:
    """The daemon's ports for a replay: a real ThrusterDriver on an in-process bus (its mailboxes
    are filled from the log), an in-process ground station (requests go into the daemon's queue),
    no threads, no read step (the replay fills the mailboxes before each tick)."""
    from drivers.thruster_driver import ThrusterDriver
    from simulator.inprocess import InProcessGround, LatestTelemetry

    cfg = daemon.cfg
    bus = _replay_bus_class()(f"replay-{next(_channels)}")
    driver = ThrusterDriver(bus, cfg.can.node_id, cfg.esc.indices, cfg.esc.full_scale_rps, daemon.clock,
                            esc_node_ids=cfg.esc.node_ids, battery_node_id=cfg.esc.battery_node_id)
    return Ports(driver=driver, telemetry=LatestTelemetry(), ground=InProcessGround(daemon), threads=False)


# -- the log as ticks --------------------------------------------------------------------------
@dataclass
class TickInputs:
    tick: tuple = ()  # the TICK record
    thr: tuple | None = None
    est: tuple | None = None
    ref: tuple | None = None
    samples: list = field(default_factory=list)  # (arrival_s, sensor, sample)
    rejects: list = field(default_factory=list)  # (sensor, reason, n, last)
    escs: list = field(default_factory=list)  # (instance, status, arrival_s)
    battery: list = field(default_factory=list)  # (info, arrival_s)
    requests: list = field(default_factory=list)
    can_error: str | None = None
    origin: tuple | None = None
    arm: list = field(default_factory=list)  # ARM records (a per-arming file's first)
    modes: list = field(default_factory=list)  # MODE records


@dataclass
class LoggedRun:
    cfg_values: dict
    guidance: str
    mission: list
    origin: tuple | None
    ticks: list
    thr_columns: list
    truncated_at: int | None


def _esc_status(row, columns):
    from drivers.dronecan_codec import EscStatus

    c = dict(zip(columns, row))
    return EscStatus(error_count=0, voltage_v=c["Volt"], current_a=c["Curr"], temperature_k=c["Temp"] + 273.15,
                     rpm=int(c["RPM"]), power_rating_pct=0, esc_index=int(c["Instance"]))


def _battery_info(c: dict):
    from drivers.dronecan_codec import BatteryInfo

    return BatteryInfo(temperature_k=c["Temp"] + 273.15, voltage_v=c["Volt"], current_a=c["Curr"],
                       average_power_10s_w=math.nan, remaining_capacity_wh=math.nan,
                       full_charge_capacity_wh=math.nan, hours_to_full_charge_h=math.nan, status_flags=0,
                       state_of_health_pct=127, state_of_charge_pct=int(c["RemPct"]),
                       state_of_charge_pct_stdev=0)


def _request(c: dict):
    kind, a, b, cc, text = c["Kind"], c["A"], c["B"], c["C"], c["Text"]
    if kind == "Arm":
        return v.Arm(bool(a), bool(b), text)
    if kind == "SetMode":
        return v.SetMode(Mode(int(a)), text)
    if kind == "SetMissionCurrent":
        return v.SetMissionCurrent(int(a))
    if kind == "GuidedTarget":
        return v.GuidedTarget(a, b, None if math.isnan(cc) else cc)
    if kind == "ChangeSpeed":
        return v.ChangeSpeed(a)
    if kind == "ManualSticks":
        return v.ManualSticks(float(text), a, b, cc)
    raise ReplayError(f"a {kind} request is not replayable (it carries an object the log cannot hold)")


def parse(log: Log) -> LoggedRun:
    """The log's records grouped by tick: everything between one TICK and the next belongs to
    the later (the daemon writes a tick's requests, events and inputs before its TICK)."""
    formats = {name: t.columns for name, t in log.tables.items()}
    if not log.get("TICK").rows or not log.get("THR").rows:
        raise ReplayError(f"{log.path}: no TICK and THR records: nothing to replay (was it ever running?)")
    cfg_values: dict = {}
    guidance, mission, origin = "", [], None
    ticks: list[TickInputs] = []
    cur = TickInputs()
    mission_items: list | None = None  # a NewMission's CMD records still to come
    mission_left = 0
    config_key: str | None = None  # a NewConfig's CFG record to come
    config_text: list | None = None  # the CFG value being read (a long one spans records)
    previous = None
    for name, row in log.sequence:
        c = dict(zip(formats[name], row))
        if name == "CFG" and previous == ("CFG", c["Key"]) and config_text is not None:
            config_text[1] += c["Value"]
            continue
        previous = (name, c.get("Key"))
        if name == "TICK":
            cur.tick = row
            ticks.append(cur)
            cur = TickInputs()
        elif name == "THR":
            cur.thr = row
        elif name == "EST":
            cur.est = row
        elif name == "REF":
            cur.ref = row
        elif name == "SPOS":
            cur.samples.append((c["Arr"], "position", PositionFix(c["T"], c["X"], c["Y"], c["Std"], int(c["Fix"]),
                                                                  int(c["NSat"]))))
        elif name == "SHDG":
            cur.samples.append((c["Arr"], "heading", HeadingSample(c["T"], c["Psi"], c["Std"])))
        elif name == "REJ":
            cur.rejects.append((c["Sens"], c["Why"], int(c["N"]), bool(c.get("Last", 0))))
        elif name == "ESC":
            cur.escs.append((int(c["Instance"]), _esc_status(row, formats[name]), c["Arr"]))
        elif name == "BAT":
            cur.battery.append((_battery_info(c), c["Arr"]))
        elif name == "CANF":
            cur.can_error = c["Err"]
        elif name == "ORGN":
            if ticks:
                cur.origin = (c["Lat"], c["Lng"])
            else:
                origin = (c["Lat"], c["Lng"])
        elif name == "ARM":
            cur.arm.append(c)
        elif name == "MODE":
            cur.modes.append(c)
        elif name == "SRC":
            guidance = c.get("Gd", "")
        elif name == "REQ":
            kind = c["Kind"]
            if kind == "NewMission":
                mission_items, mission_left = [], int(c["A"])
                cur.requests.append(("NewMission", mission_items))
                if mission_left == 0:
                    mission_items = None
            elif kind == "NewConfig":
                config_key = c["Text"]
                cur.requests.append(("NewConfig", [config_key, None]))
            else:
                cur.requests.append(("request", _request(c)))
        elif name == "CMD":
            item = MissionItem(seq=int(c["CNum"]), frame=int(c["Frame"]), command=int(c["CId"]), param1=c["Prm1"],
                               param2=c["Prm2"], param3=c["Prm3"], param4=c["Prm4"], x=int(c["X"]), y=int(c["Y"]),
                               z=c["Z"])
            if mission_items is not None:
                mission_items.append(item)
                mission_left -= 1
                if mission_left == 0:
                    mission_items = None
            elif not ticks:
                mission.append(item)
        elif name == "CFG":
            if config_key is not None and c["Key"] == config_key:
                config_text = cur.requests[-1][1]  # [key, text]: joined here, parsed below
                config_text[1] = c["Value"]
                config_key = None
            elif not ticks:
                config_text = [c["Key"], c["Value"]]
                cfg_values[c["Key"]] = config_text
            else:
                config_text = None
    cfg_values = {key: _literal(text) for key, text in cfg_values.values()}
    for tick in ticks:
        for kind, request in tick.requests:
            if kind == "NewConfig":
                request[1] = _literal(request[1])
    thr_columns = log.get("THR").columns
    return LoggedRun(cfg_values, guidance, mission, origin, ticks, thr_columns, log.truncated_at)


def _literal(text: str):
    return literal_value(text)


# -- the run ---------------------------------------------------------------------------------
def replay_config(run: LoggedRun, config_path=None, overrides=(), state_dir: str = ""):
    """The log's configuration (or `config_path`'s), then `overrides`; with the replay's own state
    folder and no log of its own."""
    try:
        cfg = load_config(config_path, overrides=overrides, presets=None if config_path else run.cfg_values)
        return with_values(cfg, {"storage.state_dir": state_dir, "log.when": "off"}, source="replay")
    except ConfigError as exc:
        raise ReplayError(f"the configuration cannot be loaded by this code: {exc}") from None


@dataclass
class Replayed:
    """Per tick, what the replayed daemon did (and the log's, to compare)."""

    t_s: list = field(default_factory=list)
    n_logged: list = field(default_factory=list)
    n_replayed: list = field(default_factory=list)
    armed: list = field(default_factory=list)  # (logged, replayed)
    mode: list = field(default_factory=list)
    beyond: list = field(default_factory=list)
    eta_logged: list = field(default_factory=list)  # (x, y) or None
    eta_replayed: list = field(default_factory=list)
    ref_logged: list = field(default_factory=list)
    ref_replayed: list = field(default_factory=list)
    samples_refused: int = 0  # logged samples the replayed intake refused (never expected)
    beyond_seen: int = 0


def run_replay(run: LoggedRun, cfg) -> Replayed:
    from autopilot.mission.store import MissionStore
    from autopilot.runtime.daemon import Daemon

    first = run.ticks[0].tick
    t0_s, us0 = first[1], first[0]
    clock = ReplayClock(t0_s - us0 * 1e-6)  # the daemon's start, as the log's TimeUS counts from it
    if run.mission:
        MissionStore(Path(cfg.storage.state_dir)).save(run.mission)
    daemon = Daemon(cfg, clock=clock, guidance=run.guidance or None, ports=replay_ports)
    out = Replayed()
    try:
        _origin(daemon, run.origin)
        bus = daemon.driver.bus
        per_arming = run.cfg_values.get("log.when") == "armed"  # the file starts at an arming
        n = len(cfg.thrusters.names)
        logged_n = sum(1 for c in run.thr_columns if c.startswith("N"))
        if logged_n != n:
            raise ReplayError(f"the log commanded {logged_n} thrusters, the configuration has {n}")
        n_cols = [run.thr_columns.index(f"N{i}") for i in range(1, n + 1)]
        for k, inputs in enumerate(run.ticks):
            t_s = inputs.tick[1]
            for sensor, reason, count, last in inputs.rejects:
                if not last:
                    for _ in range(count):
                        daemon.intake.reject(sensor, reason)
            for arrival_s, sensor, sample in sorted(inputs.samples, key=lambda s: s[0]):
                if _already_offered(daemon, sensor, sample):
                    continue
                clock.set_s(arrival_s)
                if daemon.intake.offer(sensor, sample) is not None:
                    out.samples_refused += 1
            for sensor, reason, count, last in inputs.rejects:
                if last:
                    for _ in range(count):
                        daemon.intake.reject(sensor, reason)
            for i, status, arrival_s in inputs.escs:
                daemon.driver.esc_status[i].put(status, arrival_s)
            for info, arrival_s in inputs.battery:
                daemon.driver.battery.put(info, arrival_s)
            _origin(daemon, inputs.origin)
            if k == 0 and per_arming:
                _start_as_logged(daemon, inputs)
            for kind, request in inputs.requests:
                if kind == "NewMission":
                    request = v.NewMission(tuple(request))
                elif kind == "NewConfig":
                    key, value = request
                    request = v.NewConfig(with_values(daemon.cfg, {key: value}, source="PARAM_SET (replay)"), key)
                daemon.requests.put(request)
            gcs_t = inputs.tick[8]
            daemon.ground.gcs_last_heard_s = None if math.isnan(gcs_t) else gcs_t
            bus.fail = inputs.can_error
            clock.set_s(t_s)
            daemon.control(t_s)
            bus.fail = None
            _record(out, daemon, inputs, n_cols)
    finally:
        daemon.close()
    return out


def _origin(daemon, origin) -> None:
    """The first fix moved the frame's origin (gnss.origin = first_fix): as the wire's backend did."""
    frame = daemon.frame
    if origin is not None and origin != (frame.lat0_deg, frame.lon0_deg):
        frame.first_fix(*origin)


def _already_offered(daemon, sensor: str, sample) -> bool:
    """A sample logged as read but not fed, then again when fed: offered once."""
    latest, _ = daemon.mailboxes[sensor].get()
    return latest is not None and latest.t_s == sample.t_s


def _start_as_logged(daemon, inputs: TickInputs) -> None:
    """A per-arming file's first tick: the arming that opened it (its request is from before the
    file), forced (the pre-arm state is not in the log), and the mode it was in."""
    if inputs.arm and inputs.arm[0]["ArmState"] == 1:
        daemon.requests.put(v.Arm(True, True))
    if inputs.modes:
        mode = Mode(int(inputs.modes[-1]["ModeNum"]))
        daemon.requests.put(v.SetMode(mode))


def _record(out: Replayed, daemon, inputs: TickInputs, n_cols) -> None:
    t = inputs.tick
    out.t_s.append(t[1])
    thr = inputs.thr
    out.n_logged.append([thr[i] for i in n_cols] if thr is not None else [math.nan] * len(n_cols))
    out.n_replayed.append([float(x) for x in daemon.last_n_rps])
    c = daemon.commander
    out.armed.append((bool(t[5]), bool(c.armed)))
    out.mode.append((int(t[6]), int(c.mode)))
    count = daemon.commander.beyond_capacity_ticks
    out.beyond.append((bool(t[7]), count != out.beyond_seen))
    out.beyond_seen = count
    nav, ref = daemon.last_nav, daemon.last_reference
    out.eta_logged.append(None if inputs.est is None else (inputs.est[1], inputs.est[2]))
    out.ref_logged.append(None if inputs.ref is None else (inputs.ref[1], inputs.ref[2]))
    out.eta_replayed.append(None if nav is None or daemon.state != "active" else (float(nav.eta[0]), float(nav.eta[1])))
    out.ref_replayed.append(None if ref is None or nav is None else (float(ref.eta_d[0]), float(ref.eta_d[1])))



# -- what it says ----------------------------------------------------------------------------
def _run_figures(eta, ref, n) -> dict:
    """Position error of the estimate from the reference (ticks with both), command RMS and max."""
    errors = [math.hypot(e[0] - r[0], e[1] - r[1]) for e, r in zip(eta, ref) if e is not None and r is not None]
    cmd = np.array(n, dtype=float)
    finite = cmd[np.all(np.isfinite(cmd), axis=1)] if len(cmd) else cmd
    return {"position_error_mean_m": float(np.mean(errors)) if errors else None,
            "position_error_max_m": float(np.max(errors)) if errors else None,
            "ticks_with_reference": len(errors),
            "command_rms_rps": float(np.sqrt(np.mean(finite ** 2))) if finite.size else None,
            "command_max_rps": float(np.max(np.abs(finite))) if finite.size else None}


def compare(out: Replayed) -> dict:
    logged, replayed = np.array(out.n_logged, dtype=float), np.array(out.n_replayed, dtype=float)
    comparable = np.all(np.isfinite(logged), axis=1)
    diff = np.abs(replayed - logged)
    diff[~comparable] = 0.0
    per_thruster = diff.max(axis=0) if len(diff) else np.zeros(logged.shape[1] if logged.ndim == 2 else 0)
    differing = np.flatnonzero(np.any(diff != 0.0, axis=1))
    first = None
    if differing.size:
        k = int(differing[0])
        first = {"tick": k, "t_s": out.t_s[k], "logged_rps": out.n_logged[k], "replayed_rps": out.n_replayed[k]}
    mode_disagree = [k for k, (a, b) in enumerate(out.mode) if a != b]
    armed_disagree = [k for k, (a, b) in enumerate(out.armed) if a != b]
    beyond = np.array(out.beyond, dtype=bool).reshape(-1, 2)
    result = {
        "ticks_logged": len(out.t_s), "ticks_compared": int(comparable.sum()),
        "max_command_diff_rps": float(diff.max()) if diff.size else 0.0,
        "max_command_diff_rps_per_thruster": [float(x) for x in per_thruster],
        "ticks_differing": int(differing.size), "first_tick_differing": first,
        "mode_ticks_disagreeing": len(mode_disagree),
        "first_mode_disagreement": None if not mode_disagree else {
            "tick": mode_disagree[0], "t_s": out.t_s[mode_disagree[0]],
            "logged": MODE_NAMES.get(out.mode[mode_disagree[0]][0], str(out.mode[mode_disagree[0]][0])),
            "replayed": MODE_NAMES.get(out.mode[mode_disagree[0]][1], str(out.mode[mode_disagree[0]][1]))},
        "armed_ticks_disagreeing": len(armed_disagree),
        "samples_refused_in_replay": out.samples_refused,
        "logged": {**_run_figures(out.eta_logged, out.ref_logged, logged),
                   "beyond_capacity_ticks": int(beyond[:, 0].sum())},
        "replayed": {**_run_figures(out.eta_replayed, out.ref_replayed, replayed),
                     "beyond_capacity_ticks": int(beyond[:, 1].sum())},
    }
    return result


def replay(path, config_path=None, overrides=(), plot_dir=None) -> dict:
    """Read, replay and compare a log (raises CorruptLog, ReplayError)."""
    from autopilot.offline.logtools import load

    log = load(path)
    run = parse(log)
    quiet = logging.getLogger("autopilot")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # the replayed daemon's own log says again what the log holds
    try:
        with tempfile.TemporaryDirectory(prefix="autopilot-replay-") as state_dir:
            cfg = replay_config(run, config_path, overrides, state_dir)
            out = run_replay(run, cfg)
    finally:
        quiet.setLevel(level)
    result = {"file": str(path), "truncated_at": run.truncated_at, "config": str(config_path) if config_path else
              "the log's CFG records", "set": list(overrides), **compare(out)}
    when = run.cfg_values.get("log.when")
    dsf = log.get("DSF")
    dropped = int(dsf.rows[-1][dsf.columns.index("Dp")]) if dsf.rows else 0
    exact = when == "always" and not overrides and config_path is None and not dropped
    result["bit_exact_expected"], result["log_dropped"] = exact, dropped
    result["why"] = ("the same code and the log's configuration, a log.when = always file: every input is in it"
                     if exact else NOT_COMPLETE_NOTE if when != "always"
                     else f"the log dropped {dropped} records (its queue was full): inputs are missing" if dropped
                     else "the configuration was changed (--config/--set)")
    result["note"] = OPEN_LOOP_NOTE
    if plot_dir is not None:
        result["plot"] = str(plot(out, Path(plot_dir), path))
    return result


def _fmt(x, digits=4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def format_result(r: dict) -> str:
    lines = [f"{r['file']}: {r['ticks_compared']} of {r['ticks_logged']} ticks compared; "
             f"max command difference {r['max_command_diff_rps']!r} rev/s "
             f"(per thruster {', '.join(f'{x:.6g}' for x in r['max_command_diff_rps_per_thruster'])})"]
    if r["first_tick_differing"] is not None:
        f = r["first_tick_differing"]
        lines.append(f"  first differing tick {f['tick']} at T = {f['t_s']!r} s; {r['ticks_differing']} ticks differ")
    lines.append(f"  modes disagree in {r['mode_ticks_disagreeing']} ticks, arming in {r['armed_ticks_disagreeing']}"
                 + (f"; first: {r['first_mode_disagreement']}" if r["first_mode_disagreement"] else ""))
    if r["samples_refused_in_replay"]:
        lines.append(f"  {r['samples_refused_in_replay']} logged samples refused by the replay's intake")
    lines.append(f"  bit for bit expected: {'yes' if r['bit_exact_expected'] else 'no'} ({r['why']})")
    lo, re_ = r["logged"], r["replayed"]
    rows = [("position error from reference, mean (m)", lo["position_error_mean_m"], re_["position_error_mean_m"]),
            ("position error from reference, max (m)", lo["position_error_max_m"], re_["position_error_max_m"]),
            ("command RMS (rev/s)", lo["command_rms_rps"], re_["command_rms_rps"]),
            ("command max (rev/s)", lo["command_max_rps"], re_["command_max_rps"])]
    lines.append(f"  {'':42} {'logged':>10} {'replayed':>10}")
    for label, a, b in rows:
        lines.append(f"  {label:42} {_fmt(a):>10} {_fmt(b):>10}")
    lines.append(f"  {'beyond-capacity ticks':42} {lo['beyond_capacity_ticks']:>10} {re_['beyond_capacity_ticks']:>10}")
    lines.append(f"  {'max command difference (rev/s)':42} {'':>10} {_fmt(r['max_command_diff_rps'], 6):>10}")
    lines.append(f"  note: the replay is {r['note']}")
    if r.get("plot"):
        lines.append(f"  plot: {r['plot']}")
    return "\n".join(lines)


def plot(out: Replayed, out_dir: Path, path) -> Path:
    """Both runs: the estimate's path and the reference, and the shaft speeds logged and replayed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = np.array(out.t_s) - out.t_s[0]
    n_log, n_rep = np.array(out.n_logged, dtype=float), np.array(out.n_replayed, dtype=float)
    n = n_log.shape[1]
    fig = plt.figure(figsize=(12, 3 + 2.0 * n), constrained_layout=True)
    grid = fig.add_gridspec(n, 2)
    ax = fig.add_subplot(grid[:, 0])
    for points, style, label in ((out.ref_logged, "k--", "reference (logged)"),
                                 (out.eta_logged, "C0-", "estimate (logged)"),
                                 (out.ref_replayed, "C3:", "reference (replayed)"),
                                 (out.eta_replayed, "C1-", "estimate (replayed)")):
        xy = np.array([p if p is not None else (math.nan, math.nan) for p in points], dtype=float)
        ax.plot(xy[:, 1], xy[:, 0], style, lw=1.0, label=label)  # east right, north up
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("path")
    for i in range(n):
        a = fig.add_subplot(grid[i, 1])
        a.plot(t, n_log[:, i], "C0", lw=0.8, label="logged")
        a.plot(t, n_rep[:, i], "C1", lw=0.8, alpha=0.8, label="replayed")
        a.set_ylabel(f"N{i + 1} (rev/s)")
        a.grid(True, alpha=0.3)
        if i == 0:
            a.legend(fontsize=8)
            a.set_title("shaft-speed commands")
    a.set_xlabel("time (s)")
    fig.suptitle(f"{Path(path).name}: logged and replayed (open loop: the same measurements)")
    target = out_dir / "replay.png"
    fig.savefig(target, dpi=100)
    plt.close(fig)
    return target
