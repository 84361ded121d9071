"""The flight log's parts: records as pymavlink's DFReader (the independent reference) reads
them, the bounded queue, rotation under log.max_total_mb, and writes that fail (a folder that
cannot hold the log, a file-size limit as a full disk gives) stopping the log while control
goes on."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import DFReader

import numpy as np

from autopilot.config import load_config
from autopilot.flightlog import records as r
from autopilot.flightlog.dataflash import LogFormatError, MessageType, header, message
from autopilot.flightlog.recorder import FlightRecorder
from autopilot.flightlog.store import LogStore
from autopilot.flightlog.writer import LogWriter
from autopilot.modes import Mode
from autopilot.vehicle import Inbox, ItemReached, StatusText
from autopilot.runtime.clock import SimulatedClock
from testing.closed_loop_daemon import run_ticks
from testing.hil_support import ROOT


class Intake:
    rejections_total = 0
    last_rejection = None


def read_all(path) -> list:
    reader = DFReader.DFReader_binary(str(path))
    out = []
    while (m := reader.recv_msg()) is not None:
        out.append(m)
    return out


def recorder(tmp_path, *sets, say=None):
    cfg = load_config(overrides=[f"storage.state_dir={tmp_path}", *sets])
    clock = SimulatedClock(100.0)
    return FlightRecorder(cfg, clock, 0.0, say=say or (lambda sev, text: None)), clock


def test_every_type_reads_back_with_its_units_and_exact_doubles(tmp_path):
    rec, clock = recorder(tmp_path, "log.when=always")
    rec.mode(0.0, Mode.AUTO, "ground station")
    rec.arm(0.25, True, "ground station", forced=True)
    t = 1.0 / 3.0  # not a round number in binary: a double must come back bit for bit
    rec.write(r.TICK, 333_333, t, 1e-4, 2e-4, 1, 1, 10, 0, math.nan)
    rec.write_text(r.REQ, 1, t, "GuidedTarget", 1.5, -2.25, math.pi, "why")
    events = rec.tap(Inbox())  # the daemon's event inbox, seen by the log on its way
    events.put(StatusText(2, "Fault: position: stale: thrusters stopped"))
    events.put(ItemReached(2))
    assert len(events.drain()) == 2
    rec.close()
    got = read_all(rec.writer.path)
    by_type = {}
    for m in got:
        by_type.setdefault(m.get_type(), []).append(m)
    tick = by_type["TICK"][0]
    assert tick.T == t and tick.TimeUS == 333_333
    assert tick.fmt.units[1] == "s" and tick.fmt.get_unit("Late") == "s"
    assert by_type["REQ"][0].Kind == "GuidedTarget" and by_type["REQ"][0].C == math.pi
    assert (by_type["MODE"][0].Mode, by_type["MODE"][0].Rsn) == (10, 1)
    assert (by_type["ARM"][0].ArmState, by_type["ARM"][0].Forced) == (1, 1)
    assert by_type["MSG"][0].Message == "2 Fault: position: stale: thrusters stopped"
    assert by_type["MISR"][0].Seq == 2
    # Each file starts with the whole configuration and the MAVLink parameters, as ArduPilot's do.
    cfg_keys = {m.Key: m.Value for m in by_type["CFG"]}
    assert cfg_keys["log.when"] == "'always'" and cfg_keys["loop.rate_hz"] == "100.0"
    parm = {m.Name: (m.Value, m.Default) for m in by_type["PARM"]}
    assert parm["ANN_K"] == (500.0, 500.0)
    thr = next(f for f in DFReader.DFReader_binary(str(rec.writer.path)).formats.values() if f.name == "THR")
    assert thr.columns == ["TimeUS", "TX", "TY", "TN", "F1", "F2", "F3", "F4", "N1", "N2", "N3", "N4"]


def test_declarations_the_format_cannot_carry_are_refused():
    with pytest.raises(LogFormatError):
        message(60, "TOOLONG", "TimeUS:Q")
    with pytest.raises(LogFormatError):
        message(60, "X", "TimeUS:Q,A:x")  # no such format character
    with pytest.raises(LogFormatError):
        message(60, "X", ",".join(f"C{i}:f" for i in range(17)))
    with pytest.raises(LogFormatError):
        header([r.TICK, MessageType(r.TICK.type_id, "TWIN", r.TICK.columns)])


def test_parameter_changes_are_parm_records_of_the_changed_ones(tmp_path):
    rec, clock = recorder(tmp_path, "log.when=always")
    before = sum(1 for m in read_all_after_close(rec) if m.get_type() == "PARM")
    rec2, _ = recorder(tmp_path / "b", "log.when=always")
    rec2.params(1.0, load_config(overrides=[f"storage.state_dir={tmp_path / 'b'}", "log.when=always",
                                            "controller.k=250"]))
    parms = [m for m in read_all_after_close(rec2) if m.get_type() == "PARM"]
    assert len(parms) == before + 1
    assert (parms[-1].Name, parms[-1].Value, parms[-1].Default, parms[-1].TimeUS) == ("ANN_K", 250.0, 500.0, 1_000_000)


def read_all_after_close(rec):
    rec.close()
    return read_all(rec.writer.path)


def test_the_queue_is_bounded_and_counts_what_it_drops(tmp_path):
    store = LogStore(tmp_path)
    writer = LogWriter(store, header([r.TICK]), max_queue_bytes=16 * 1024, max_total_bytes=10**7,
                       time_us=lambda: 0, on_error=lambda why: None)
    record = r.TICK.pack(0, 0.0, 0.0, 0.0, 1, 1, 10, 0, 0.0)
    writer.open()
    for k in range(1000):  # the thread is not running yet: nothing drains the queue
        writer.put(r.TICK.pack(k, float(k), 0.0, 0.0, 1, 1, 10, 0, 0.0))
    fits = 16 * 1024 // len(record)
    assert (writer.records, writer.dropped) == (fits, 1000 - fits)
    writer.start()
    writer.stop()
    # The accepted records are in the file, in order, all of them after the header.
    ticks = [m.T for m in read_all(writer.path) if m.get_type() == "TICK"]
    assert ticks == [float(k) for k in range(fits)]
    assert writer.records_written == fits


def test_the_oldest_logs_go_first_and_the_total_stays_bounded(tmp_path):
    rec, clock = recorder(tmp_path, "log.when=armed", "log.max_total_mb=0.1")
    folder = tmp_path / "logs"
    for k in range(8):  # eight arming, each log about 33 kB (the configuration) plus its records
        rec.arm(float(k), True, "ground station")
        for i in range(100):
            rec.write(r.TICK, i, float(i), 0.0, 0.0, 1, 1, 10, 0, 0.0)
        rec.arm(float(k) + 0.5, False, "ground station")
        rec.tick(float(k) + 0.5, 0.0, float(k) + 0.5, "active", False, Mode.HOLD, False, None, None,
                 np.zeros(4), None, Intake(), [], [])  # the disarm's tick ends the file
        rec.writer.stop()  # drain each one (the thread ends; the next arming starts another)
    files = LogStore(folder).files()
    assert sum(f.size_bytes for f in files) <= 100_000
    numbers = [f.number for f in files]
    assert numbers == list(range(9 - len(numbers), 9)), "the newest kept, the oldest removed"
    assert [f.id for f in files] == list(range(1, len(files) + 1))
    assert rec.writer.error is None


def test_a_folder_that_cannot_hold_the_log_stops_it_with_a_fault_statustext(tmp_path):
    (tmp_path / "logs").write_text("a file where the log folder should be")  # (root ignores chmod)
    said = []
    rec, clock = recorder(tmp_path, "log.when=always", say=lambda sev, text: said.append((sev, text)))
    rec.write(r.TICK, 1, 0.0, 0.0, 0.0, 1, 1, 10, 0, 0.0)
    rec.close()
    assert said and said[0][0] == 2 and said[0][1].startswith("Log: cannot open a log")
    assert rec.report()["log_error"] and rec.report()["log_file"] is None


CHILD = r"""
import json, logging, resource, sys
sys.path.insert(0, sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))  # as a full disk: writes past it fail
said = []
class Catch(logging.Handler):
    def emit(self, record):
        said.append(record.getMessage())
logging.getLogger("autopilot").addHandler(Catch())
from testing.closed_loop_daemon import run_ticks
sent = []
durations, daemon = run_ticks(20.0, extra=["log.when=always"], on_tick=lambda d: sent.append(d.commands_sent))
print(json.dumps({"report": daemon.flightlog.report(), "said": said, "state": daemon.state,
                  "sent_first": sent[100], "sent_last": sent[-1], "ticks": len(sent)}))
"""


@pytest.mark.hil
def test_a_full_disk_stops_the_log_and_control_goes_on(tmp_path):
    child = subprocess.run([sys.executable, "-c", CHILD, str(ROOT)], capture_output=True, text=True, timeout=300,
                           cwd=ROOT)
    assert child.returncode == 0, child.stderr[-3000:]
    out = json.loads(child.stdout.strip().splitlines()[-1])
    report = out["report"]
    assert report["log_error"] and "File too large" in report["log_error"], report
    assert report["log_dropped"] > 0
    assert any(text.startswith("Log: write failed") for text in out["said"]), out["said"]
    # The loop never noticed: every tick after the failure still commanded the thrusters.
    assert out["state"] == "active" and out["sent_last"] - out["sent_first"] == out["ticks"] - 101
    # What reached the disk before the limit still parses.
    path = Path(report["log_file"])
    assert path.stat().st_size <= 200_000
    assert any(m.get_type() == "TICK" for m in read_all(path))


def test_docs_logging_documents_every_record_type_and_column():
    doc = (ROOT / "docs" / "logging.md").read_text()
    assert r.records_markdown() in doc, "regenerate: python -m autopilot.flightlog.records (docs/logging.md's end)"
    for t in r.all_types(4):
        assert t.doc and f"### {t.name} " in doc


def test_the_daemons_log_holds_the_commands_it_sent_bit_for_bit_and_what_it_saw(tmp_path):
    """The real daemon's control task (in-process, simulated clock): every command it sent is in
    THR exactly, each fix it fused in SPOS with its stamp, a sample its front end refused in REJ,
    each esc.Status in ESC, each STATUSTEXT in MSG."""
    from autopilot.messages import PositionFix

    sent, fed, statuses, counts = [], [], [], {}

    def probe(daemon):
        for i, mailbox in enumerate(daemon.driver.esc_status):  # each esc.Status the control task saw
            if mailbox.count != counts.get(i):
                counts[i] = mailbox.count
                status, t_s = mailbox.get()
                statuses.append((i, status.voltage_v, t_s))
        sent.append(daemon.last_n_rps.tolist() if daemon.state == "active" else None)
        fix = daemon.mailboxes["position"].get()[0]
        if fix is not None and (not fed or fed[-1] != fix.t_s):
            fed.append(fix.t_s)
        if len(sent) == 150:  # a fix from the past: the front end refuses it (too old)
            daemon.intake.offer("position", PositionFix(daemon.clock.now_s() - 100.0, 0.0, 0.0))

    _durations, daemon = run_ticks(3.0, on_tick=probe)
    daemon.flightlog.close()
    got: dict[str, list] = {}
    for m in read_all(daemon.flightlog.report()["log_file"]):
        got.setdefault(m.get_type(), []).append(m)
    logged = [[m.N1, m.N2, m.N3, m.N4] for m in got["THR"]]
    armed_sent = [s for s in sent if s is not None][-len(logged):]
    assert logged == armed_sent and len(logged) > 250
    assert [m.T for m in got["SPOS"]] == fed[-len(got["SPOS"]):]
    assert [(m.Sens, m.Why, m.N) for m in got["REJ"]] == [("position", "too old", 1)]
    logged_esc = [(m.Instance, m.Volt, m.Arr) for m in got["ESC"]]
    assert len(logged_esc) > 100 and logged_esc == [(i, pytest.approx(v, rel=1e-6), t) for i, v, t in
                                                    statuses[-len(logged_esc):]]
    assert any("Armed" in m.Message for m in got["MSG"])
    assert daemon.flightlog.report()["log_dropped"] == 0


def test_a_record_the_recorder_cannot_make_never_stops_the_caller(tmp_path):
    from autopilot.vehicle import GuidedTarget

    rec, clock = recorder(tmp_path, "log.when=always")
    rec.request(1.0, GuidedTarget(1.0, 2.0))  # psi None: "keep the heading" is NaN in the record
    rec.request(1.0, GuidedTarget(1.0, "not a number", 0.0))  # a bug's value: counted, not raised
    rec.close()
    reqs = [m for m in read_all(rec.writer.path) if m.get_type() == "REQ"]
    assert len(reqs) == 1 and reqs[0].A == 1.0 and math.isnan(reqs[0].C)
    assert rec.report()["log_recorder_errors"] == 1
