"""The daemon's flight recorder: one object built from config, a one-line call at each place
the daemon does something worth keeping, one `write()` underneath.

Records are packed here (on the caller's thread, a microsecond or two each) and queued to the
writer thread (writer.py). With `log.when = armed` a file starts at each arming and ends at the
disarm after it; with `always` one file covers the daemon's whole run; `off` writes nothing.
Each file starts with the configuration (CFG, every key) and the MAVLink parameters (PARM), so
each is complete on its own.
"""
from __future__ import annotations

import functools
import logging
import math
from pathlib import Path
from typing import Callable

from autopilot.config import Config, get_value, iter_params, mavlink_params
from autopilot.flightlog import records as r
from autopilot.flightlog.dataflash import LogFormatError, header
from autopilot.flightlog.store import LogStore
from autopilot.flightlog.writer import LogWriter

log = logging.getLogger("autopilot.flightlog")
NAN = math.nan
FAILSAFE_REASONS = ("ground station lost", "battery low")
STATES = r.STATES
DEFAULTS = Config()


def _never_raises(method):
    """The log must never stop a tick: a record it cannot make is counted (`errors`) and logged
    once, and the daemon goes on."""
    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except Exception:
            self.errors += 1
            if self.errors == 1:
                log.exception("flight log: a record not made (counted; logged once)")
    return guarded


def log_folder(cfg) -> Path:
    return Path(cfg.storage.state_dir).expanduser() / "logs"


def _param_value(cfg, p) -> float:
    value = get_value(cfg, p.key)
    if isinstance(value, str):
        choices = p.values or ()
        return float(choices.index(value)) if value in choices else NAN
    return float(value)


def cfg_chunks(text: str, size: int = 64) -> list[str]:
    """Pieces of at most `size` UTF-8 bytes, never splitting a character."""
    chunks, piece = [], ""
    for ch in text:
        if len((piece + ch).encode("utf-8")) > size:
            chunks.append(piece)
            piece = ""
        piece += ch
    return [*chunks, piece]


class _Tap:
    """The daemon's event inbox, seen by the log on its way: STATUSTEXT and items reached."""

    def __init__(self, inbox, recorder: "FlightRecorder"):
        self._inbox, self._recorder = inbox, recorder

    def put(self, event) -> None:
        self._recorder.event(event)
        self._inbox.put(event)

    def drain(self) -> list:
        return self._inbox.drain()


class FlightRecorder:
    def __init__(self, cfg, clock, boot_t_s: float, say: Callable[[int, str], None] = lambda sev, text: None, *,
                 mission: Callable[[], list] = list, frame=None, guidance: str = ""):
        """mission: the mission in use now; frame: the local frame (its origin); guidance: the start
        guidance. Each file starts with them, so a replay starts where the file does."""
        self.cfg, self.clock, self.boot_t_s, self._say = cfg, clock, boot_t_s, say
        self._mission, self._frame, self._guidance = mission, frame, guidance
        self.when = cfg.log.when
        self.store = LogStore(log_folder(cfg))
        self.writer: LogWriter | None = None
        self.active = False  # a file is open (or being opened) and takes records
        self.errors = 0  # records the recorder could not make (a bug: see _never_raises)
        n = len(cfg.thrusters.names)
        self._thr_nan = (NAN,) * n
        try:
            self.thr, self.lrn = r.per_thruster(n)
            self._header = header(r.all_types(n))
        except LogFormatError as exc:  # more thrusters than a record has columns for
            log.error("flight log off: %s", exc)
            self.when = "off"
        self._learned_period_s = 1.0 / cfg.log.learned_rate_hz
        self._learned_due_s = -math.inf
        self._out = None  # this tick's ControlOutput, if the controller ran
        self._closing = False
        self._batch: list[bytes] = []  # this tick's records until tick() queues them
        self._early: list[bytes] = []  # this tick's events while no file was open (one may start)
        self._mode_seen = None  # the last commander mode_log entry logged
        self._armed_seen = False
        self._faults_seen = 0
        self._rejected_seen = 0
        self._esc_seen: list = []  # each ESC's esc.Status last logged (the object: each decode is new)
        self._accepted_seen = {"position": 0, "heading": 0}
        self._sample_seen = {"position": None, "heading": None}  # the last sample object logged
        self._rejected_counts: dict = {}  # per sensor and reason, the counts last logged
        self._battery_seen = None  # the BatteryInfo last logged
        self._can_errors_seen = 0
        self._origin_seen = None
        if self.when == "always":
            self._open(clock.now_s())

    # -- one write ----------------------------------------------------------------------------
    def write(self, msg, *values) -> None:
        if self.active:
            self.writer.put(msg.pack(*values))

    def write_text(self, msg, *values) -> None:
        if self.active:
            self.writer.put(msg.pack_text(*values))

    def _us(self, t_s: float) -> int:
        return max(0, round((t_s - self.boot_t_s) * 1e6))

    # -- files --------------------------------------------------------------------------------
    def _open(self, now_s: float) -> None:
        if self.writer is None:
            self.writer = LogWriter(self.store, self._header, max_queue_bytes=self.cfg.log.queue_kb * 1024,
                                    max_total_bytes=int(self.cfg.log.max_total_mb * 1e6),
                                    time_us=lambda: self._us(self.clock.now_s()), on_error=self._failed)
        if self.writer.error is not None:
            return
        self.writer.open()
        self.writer.start()
        self.active = True
        self._start_records(now_s)

    def _failed(self, why: str) -> None:
        # The writer thread's: the loop goes on, the ground station hears it once.
        self.active = False
        log.error("flight log stopped: %s", why)
        self._say(2, f"Log: {why}; logging stopped"[:50])

    def _start_records(self, now_s: float) -> None:
        us = self._us(now_s)
        c = self.cfg
        self.write_text(r.SRC, us, c.gnss.source, c.heading.source, c.controller.type, c.estimator.type,
                        self._guidance)
        for info in iter_params():
            self._cfg(us, info.key, get_value(c, info.key))
        self.params(now_s, c, everything=True)
        items = list(self._mission())  # the stored mission in use, as ArduPilot writes CMD at a log's start
        for item in items:
            self._cmd(us, len(items), item)
        self._origin_seen = None
        self._note_origin(us)

    def close(self) -> None:
        """End the current file and the writer thread (at the daemon's stop)."""
        self.active = False
        if self.writer is not None:
            self.writer.stop()

    def transfer(self):
        """The MAVLink log-download handler over this recorder's files."""
        from autopilot.mavlink.log_protocol import LogTransfer

        return LogTransfer(self.store, current=lambda: self.writer.path if self.active else None)

    # -- events -------------------------------------------------------------------------------
    def tap(self, inbox) -> _Tap:
        return _Tap(inbox, self)

    @_never_raises
    def event(self, event) -> None:
        text = getattr(event, "text", None)
        now_us = self._us(self.clock.now_s())
        if text is not None:
            record = r.MSG.pack_text(now_us, f"{event.severity} {text}")
        elif hasattr(event, "seq"):
            record = r.MISR.pack(now_us, event.seq)
        else:
            return
        if self.active:
            self.writer.put(record)
        elif self.when == "armed" and len(self._early) < 100:
            self._early.append(record)

    @_never_raises
    def arm(self, now_s: float, armed: bool, why: str, forced: bool = False, mode=None) -> None:
        """Arming or disarming; with log.when = armed a file starts here (with the mode it is in,
        as ArduPilot writes MODE at a log's start) and ends with the disarm's tick."""
        if armed and self._closing:  # disarmed and armed again within one tick: still a new file
            self._flush_batch()
            self._closing = self.active = False
            self.writer.close_file()
        if armed and self.when == "armed" and not self.active:
            self._open(now_s)
            if mode is not None:
                self.mode(now_s, mode, "")
        self.write(r.ARM, self._us(now_s), int(armed), 0, int(forced), r.MODE_REASONS.get(why, 0))
        # The file ends with this tick's records (the "Disarmed" STATUSTEXT is among them).
        self._closing = not armed and self.when == "armed" and self.active

    @_never_raises
    def mode(self, now_s: float, mode, why: str) -> None:
        reason = next((n for k, n in r.MODE_REASONS.items() if why.startswith(k)), 0)
        self.write(r.MODE, self._us(now_s), int(mode), int(mode), reason)

    @_never_raises
    def params(self, now_s: float, cfg, everything: bool = False) -> None:
        """PARM for each MAVLink parameter that changed (all of them at a file's start), as
        ArduPilot writes them: name, value, default."""
        old, self.cfg = self.cfg, cfg
        us = self._us(now_s)
        for p in mavlink_params():
            value = _param_value(cfg, p)
            if everything or value != _param_value(old, p):
                self.write_text(r.PARM, us, p.name, value, _param_value(DEFAULTS, p))

    @_never_raises
    def request(self, now_s: float, req) -> None:
        kind = type(req).__name__
        a = b = c = NAN
        text = getattr(req, "why", "")
        if kind == "Arm":
            a, b = float(req.armed), float(req.force)
        elif kind == "SetMode":
            a = float(int(req.mode))
        elif kind == "SetMissionCurrent":
            a = float(req.seq)
        elif kind == "GuidedTarget":
            a, b, c = req.x_n_m, req.y_e_m, NAN if req.psi_rad is None else req.psi_rad
        elif kind == "ChangeSpeed":
            a = req.speed_mps
        elif kind == "ManualSticks":
            a, b, c, text = req.surge, req.sway, req.yaw, repr(req.t_s)
        elif kind == "NewConfig":
            text = req.key
        elif kind == "NewMission":
            a = float(len(req.items))
        us = self._us(now_s)
        self.write_text(r.REQ, us, now_s, kind, a, b, c, text)
        if kind == "NewMission":
            n = len(req.items)
            for item in req.items:
                self._cmd(us, n, item)
        elif kind == "NewConfig":  # the value exactly (PARM's is a float32)
            self._cfg(us, req.key, get_value(req.cfg, req.key))

    def _cfg(self, us: int, key: str, value) -> None:
        """CFG: the value's repr, exact; one longer than a record's text goes on in the next CFG
        records of the same key (a reader joins them)."""
        for chunk in cfg_chunks(repr(value)):
            self.write_text(r.CFG, us, key, chunk)

    def _cmd(self, us: int, n: int, item) -> None:
        self.write(r.CMD, us, n, item.seq, item.command, item.param1, item.param2, item.param3, item.param4,
                   item.x, item.y, item.z, item.frame)

    def _note_origin(self, us: int) -> None:
        frame = self._frame
        if frame is not None and (frame.lat0_deg, frame.lon0_deg) != self._origin_seen:
            self._origin_seen = (frame.lat0_deg, frame.lon0_deg)
            self.write(r.ORGN, us, *self._origin_seen)

    # -- samples ------------------------------------------------------------------------------
    @_never_raises
    def position(self, fix, arrival_s: float, channel) -> None:
        """A fix offered to the estimator; `channel` is its gate (accepted count, innovation, ratio)."""
        if not self.active:
            return
        accepted = channel.accepted
        used = accepted != self._accepted_seen["position"]
        self._accepted_seen["position"] = accepted
        innovation = channel.innovation
        ix, iy = innovation if len(innovation) == 2 else (NAN, NAN)
        us = int((arrival_s - self.boot_t_s) * 1e6) if arrival_s == arrival_s else 0  # (NaN: not known)
        self._sample_seen["position"] = fix
        self._batch.append((r.SPOS, (us, fix.t_s, arrival_s, fix.x_n_m, fix.y_e_m, fix.std_m, fix.fix_type,
                                     max(-128, min(127, fix.satellites)), used, ix, iy, channel.test_ratio)))

    @_never_raises
    def heading(self, sample, arrival_s: float, channel) -> None:
        if not self.active:
            return
        accepted = channel.accepted
        used = accepted != self._accepted_seen["heading"]
        self._accepted_seen["heading"] = accepted
        us = int((arrival_s - self.boot_t_s) * 1e6) if arrival_s == arrival_s else 0
        self._sample_seen["heading"] = sample
        self._batch.append((r.SHDG, (us, sample.t_s, arrival_s, sample.psi_rad, sample.std_rad, used,
                                     channel.innovation[0], channel.test_ratio)))

    @_never_raises
    def restarted(self, channel_position, channel_heading) -> None:
        """A new estimator (its counters start again)."""
        self._accepted_seen = {"position": channel_position.accepted, "heading": channel_heading.accepted}

    def _flush_batch(self) -> None:
        batch, self._batch = self._batch, []
        if batch and self.active:
            self.writer.put_many(batch)

    @_never_raises
    def control(self, out) -> None:
        self._out = out

    # -- the tick -----------------------------------------------------------------------------
    @_never_raises
    def tick(self, now_s: float, late_s: float, started_s: float, state: str, armed: bool, mode, beyond: bool,
             nav, ref, n_rps, controller, intake, escs, faults, gcs_heard_s=None, mode_log=None, *, samples=None,
             battery=None, driver=None) -> None:
        """The control tick's records: what it believed, wanted and sent, and what came in.
        Queued at once (one lock a tick). escs: each ESC's (esc.Status, arrival) as the tick read
        them; samples: the sensors' (sample, arrival) as it read them; battery: the monitor's
        (BatteryInfo, arrival); driver: its failed sends. mode_log: the commander's arm, disarm and
        mode changes ({"t_s", "mode", "armed", "why"}); the new ones become ARM and MODE records
        (and, with log.when = armed, start and end files)."""
        if mode_log:
            self._mode_changes(mode_log)
        early, self._early = self._early, []
        if not self.active:
            self._out, self._batch = None, []
            self._faults_seen = len(faults)
            return
        if early:  # this tick's events from before a file started in it (the "Armed" STATUSTEXT)
            self.writer.put_many(early)
        us = int((now_s - self.boot_t_s) * 1e6)
        batch, self._batch = self._batch, []  # the samples fed this tick first
        add = batch.append
        if len(faults) != self._faults_seen:
            for fault in faults[self._faults_seen:]:
                reason = fault["reason"]
                add(r.FLT.pack_text(us, int(reason in FAILSAFE_REASONS), reason))
            self._faults_seen = len(faults)
        if samples is not None:  # what the tick read but did not feed (a restart's samples, a fault's)
            self._unfed(samples, add)
        total = intake.rejections_total
        if total != self._rejected_seen:
            self._rejections(us, intake, add)
            self._rejected_seen = total
        seen = self._esc_seen
        if len(seen) != len(escs):
            seen[:] = [None] * len(escs)
        for i, (status, t_s) in enumerate(escs):
            if status is not seen[i]:
                seen[i] = status
                add((r.ESC, (round((t_s - self.boot_t_s) * 1e6), i, status.rpm, status.voltage_v,
                             status.current_a, status.temperature_k - 273.15, t_s)))
        if battery is not None and battery[0] is not self._battery_seen:
            info, t_s = battery
            self._battery_seen = info
            add((r.BAT, (round((t_s - self.boot_t_s) * 1e6), info.voltage_v, info.current_a,
                         info.temperature_k - 273.15, info.state_of_charge_pct, t_s)))
        if driver is not None and driver.send_errors != self._can_errors_seen:
            self._can_errors_seen = driver.send_errors
            add(r.CANF.pack_text(us, now_s, driver.send_errors, driver.last_send_error))
        if self._frame is not None and (self._frame.lat0_deg, self._frame.lon0_deg) != self._origin_seen:
            self._note_origin(us)
        # (MessageType, values) pairs: the writer thread packs them, off this thread's time.
        if nav is not None:
            bias = nav.accel_bias_ned
            add((r.EST, (us, *nav.eta.tolist(), *nav.nu.tolist(),
                         *(bias.tolist() if bias is not None else (NAN, NAN, NAN)))))
        if ref is not None:
            add((r.REF, (us, *ref.eta_d.tolist(), *ref.eta_d_dot.tolist())))
        out, self._out = self._out, None
        if out is not None:
            add((self.thr, (us, *out.tau_n.tolist(), *out.thrust_n.tolist(), *n_rps.tolist())))
        else:
            add((self.thr, (us, NAN, NAN, NAN, *self._thr_nan, *(float(x) for x in n_rps))))
        if controller is not None and now_s >= self._learned_due_s:
            self._learned_due_s = now_s + self._learned_period_s
            add(self._learned(us, controller))
        add((r.TICK, (us, now_s, late_s, self.clock.now_s() - started_s, STATES.get(state, 255), armed,
                      int(mode), beyond, NAN if gcs_heard_s is None else gcs_heard_s)))
        self.writer.put_many(batch)
        if self._closing:
            self._closing = self.active = False
            self.writer.close_file()

    def _unfed(self, samples, add) -> None:
        for sensor, kind in (("position", r.SPOS), ("heading", r.SHDG)):
            sample, arrival_s = samples[sensor]
            if sample is None or sample is self._sample_seen[sensor]:
                continue
            self._sample_seen[sensor] = sample
            us = round((arrival_s - self.boot_t_s) * 1e6)
            if kind is r.SPOS:
                add((kind, (us, sample.t_s, arrival_s, sample.x_n_m, sample.y_e_m, sample.std_m,
                             sample.fix_type, max(-128, min(127, sample.satellites)), 2, NAN, NAN, NAN)))
            else:
                add((kind, (us, sample.t_s, arrival_s, sample.psi_rad, sample.std_rad, 2, NAN, NAN)))

    def _rejections(self, us: int, intake, add) -> None:
        """REJ per sensor and reason refused since the last tick (rare: only then is this read)."""
        for sensor, kinds in intake.rejected.items():
            seen = self._rejected_counts.setdefault(sensor, {})
            latest = intake.latest_rejection.get(sensor)
            for reason, n in list(kinds.items()):
                if n != seen.get(reason, 0):
                    add(r.REJ.pack_text(us, sensor, reason, n - seen.get(reason, 0), int(reason == latest)))
                    seen[reason] = n

    def _mode_changes(self, mode_log) -> None:
        last, new = self._mode_seen, []
        for entry in reversed(mode_log):  # the entries after the last one seen (a bounded deque)
            if entry is last:
                break
            new.append(entry)
        if not new:
            return
        self._mode_seen = new[0]
        from autopilot.modes import Mode

        for entry in reversed(new):
            mode = Mode[entry["mode"]]
            if entry["armed"] != self._armed_seen:
                self._armed_seen = entry["armed"]
                self.arm(entry["t_s"], entry["armed"], entry["why"], mode=mode)
            else:
                self.mode(entry["t_s"], mode, entry["why"])

    def _learned(self, us: int, controller) -> None:
        n = len(self._thr_nan)
        weights = getattr(controller, "weights", None)
        norms = ((weights * weights).sum(axis=0) ** 0.5).tolist() if weights is not None else self._thr_nan
        forward = getattr(controller, "gain_forward", None)
        reverse = getattr(controller, "gain_reverse", None)
        bias = getattr(controller, "held_bias_ned", None)
        return (self.lrn, (us, *norms[:n], *(forward.tolist() if forward is not None else self._thr_nan),
                   *(reverse.tolist() if reverse is not None else self._thr_nan),
                   *(tuple(bias) if bias is not None else (NAN, NAN, NAN))))

    # -- what the report says -----------------------------------------------------------------
    def report(self) -> dict:
        w = self.writer
        return {"log_file": None if w is None or w.path is None else str(w.path),
                "log_files": [] if w is None else [str(p) for p in w.paths],
                "log_records": 0 if w is None else w.records_written, "log_dropped": 0 if w is None else w.dropped,
                "log_bytes": 0 if w is None else w.bytes_written, "log_error": None if w is None else w.error,
                "log_recorder_errors": self.errors}
