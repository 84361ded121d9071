"""`autopilot replay`: a log of the real daemon (in-process, `log.when = always`, with faults thrown
at it) run back through a fresh daemon gives exactly the commands it sent, tick for tick; a changed
gain gives others, with the table and the figure; a corrupt or cut-short log gets a clear error."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import can
import pytest

from autopilot import vehicle as v
from autopilot.cli import main
from autopilot.config import load_config
from autopilot.messages import PositionFix
from autopilot.mission import items as mi
from autopilot.modes import Mode
from autopilot.offline import logtools
from autopilot.offline.replay import ReplayError, format_result, replay
from drivers.dronecan_codec import BatteryInfo, encode_frames
from simulator.inprocess import InProcessVessel

MONITOR = 60  # the battery monitor's node id


def waypoint(seq: int, x_m: float, y_m: float) -> mi.MissionItem:
    return mi.MissionItem(seq=seq, frame=mi.FRAME_LOCAL_NED, command=mi.NAV_WAYPOINT, x=round(x_m * 1e4),
                          y=round(y_m * 1e4))


class Monitor:
    """A battery monitor on the in-process bus (a real BatteryInfo transfer every second) and a
    ground station heard every tick."""

    def __init__(self):
        self.volts, self.k, self.tid = 11.8, 0, 0

    def __call__(self, vs: InProcessVessel) -> None:
        vs.ground.heartbeat(vs.clock.now_s())  # a ground station heard every tick
        if self.k % 100 == 0:
            info = BatteryInfo(300.0, self.volts, 2.5, 30.0, 20.0, 50.0, 0.0, 1, 127, 80, 1)
            for arbitration_id, data in encode_frames(info, MONITOR, self.tid):
                vs.esc_bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))
            self.tid = (self.tid + 1) % 32
        self.k += 1


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """About 27 s of the real daemon in-process: armed, LOITER, a gain set, a mission uploaded and
    flown in AUTO, a position glitch, a position dropout (a fault, then the estimator restarts), a
    sample refused, an ESC gone silent, the CAN bus off, a battery failsafe; its log."""
    state = tmp_path_factory.mktemp("replay-state")
    cfg = load_config(overrides=[f"storage.state_dir={state}", "log.when=always",
                                 f"esc.battery_node_id={MONITOR}", "failsafe.batt_voltage_v=10.5",
                                 "failsafe.batt_timer_s=1.0", "failsafe.batt_action=hold"])
    vs = InProcessVessel(cfg, guidance="hold")
    each = Monitor()
    try:
        vs.run(1.0, each)
        vs.ground.send(v.Arm(True))
        vs.run(1.0, each)
        vs.ground.send(v.SetMode(Mode.LOITER))
        vs.run(4.0, each)
        assert vs.ground.set_param("RBST_KV", 0.8)
        vs.run(2.0, each)
        assert vs.ground.upload([waypoint(0, 10.0, 0.0), waypoint(1, 10.5, 0.5), waypoint(2, 11.0, -0.5)]) is None
        vs.ground.send(v.SetMode(Mode.AUTO))
        vs.run(6.0, each)
        vs.position = lambda t_s, fix: replace(fix, x_n_m=fix.x_n_m + 4.0)  # a glitch: the gate refuses it
        vs.run(0.5, each)
        vs.position = lambda t_s, fix: None  # a dropout: stale, a fault, zero thrust
        vs.run(1.0, each)
        vs.position = None  # fresh again: the estimator restarts
        vs.run(2.0, each)
        vs.daemon.intake.offer("position", PositionFix(vs.clock.now_s() - 100.0, 0.0, 0.0))  # refused: too old
        vs.esc_silent = {2}
        vs.run(1.5, each)
        vs.esc_silent = set()
        vs.ground.send(v.SetMode(Mode.LOITER))
        vs.run(2.0, each)
        vs.bus.off = True  # every send fails: the CAN fault
        vs.run(0.3, each)
        vs.bus.off = False
        vs.run(2.0, each)
        each.volts = 10.0  # below FS_BATT_VOLTAGE for FS_BATT_TIMER: the failsafe holds
        vs.run(3.0, each)
        vs.ground.send(v.Arm(False))
        vs.run(0.5, each)
        texts = vs.ground.texts()
        path = Path(vs.daemon.flightlog.report()["log_file"])
    finally:
        vs.close()
    # The faults happened as meant (else the replay below proves less than it claims).
    for text in ("Armed", "Fault: position", "Fault: can: send failed", "Failsafe: battery low"):
        assert any(text in t for t in texts), (text, texts)
    return path


def test_a_logged_run_replays_bit_for_bit(flown, tmp_path):
    log = logtools.read_log(flown)
    kinds = {name for name, _ in log.sequence}
    assert {"BAT", "CANF", "REJ", "CMD", "REQ", "ESC", "SPOS", "SHDG"} <= kinds
    result = replay(flown)
    ticks = len(log.get("TICK").rows)
    assert result["ticks_logged"] == ticks and result["ticks_compared"] == ticks > 2500
    assert result["max_command_diff_rps"] == 0.0, format_result(result)
    assert result["max_command_diff_rps_per_thruster"] == [0.0] * 4
    assert result["first_tick_differing"] is None and result["ticks_differing"] == 0
    assert result["mode_ticks_disagreeing"] == 0 and result["armed_ticks_disagreeing"] == 0
    assert result["samples_refused_in_replay"] == 0 and result["bit_exact_expected"] is True
    # It commanded something: the comparison is of real commands, not of zeros.
    assert result["logged"]["command_max_rps"] > 1.0
    assert result["logged"]["command_rms_rps"] == result["replayed"]["command_rms_rps"]


def test_a_changed_gain_changes_the_commands_and_writes_the_table_and_the_figure(flown, tmp_path, capsys):
    out = tmp_path / "replay.json"
    run = cli(capsys, flown, "--set", "robust.lookahead_s=1.0", "--json", out, "--plot", tmp_path / "plots")
    assert run.returncode == 0, run.stderr
    result = json.loads(out.read_text())
    assert result["max_command_diff_rps"] > 0.0 and result["first_tick_differing"] is not None
    assert result["bit_exact_expected"] is False and result["set"] == ["robust.lookahead_s=1.0"]
    assert "command RMS (rev/s)" in run.stdout and "open loop with respect to the plant" in run.stdout
    assert result["logged"]["command_rms_rps"] != result["replayed"]["command_rms_rps"]
    figure = tmp_path / "plots" / "replay.png"
    assert figure.stat().st_size > 10_000 and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str


def cli(capsys, *args) -> Run:
    """`autopilot replay ARGS` through the CLI's own main, as the shell runs it."""
    capsys.readouterr()
    code = main(["replay", *map(str, args)])
    out = capsys.readouterr()
    return Run(code, out.out, out.err)


def test_a_corrupt_log_is_a_clear_error_naming_the_offset(flown, tmp_path, capsys):
    data = bytearray(flown.read_bytes())
    offset = len(data) // 2
    start = data.index(b"\xa3\x95", offset)
    data[start:start + 2] = b"\x00\x00"
    bad = tmp_path / "corrupt.bin"
    bad.write_bytes(bytes(data))
    run = cli(capsys, bad)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert f"corrupt log at offset {start}" in run.stderr


def test_a_log_cut_short_replays_what_precedes_the_cut(flown, tmp_path, capsys):
    data = flown.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[:len(data) // 3 + 5])
    out = tmp_path / "cut.json"
    run = cli(capsys, cut, "--json", out)
    assert run.returncode == 0, run.stderr
    assert "the log ends in a record cut short at offset" in run.stderr
    result = json.loads(out.read_text())
    assert result["truncated_at"] is not None and result["ticks_compared"] > 500
    assert result["max_command_diff_rps"] == 0.0


def test_a_log_without_ticks_or_with_a_foreign_config_is_a_clear_error(flown, tmp_path, capsys):
    log = logtools.read_log(flown)
    first_tick = next(i for i, (name, _) in enumerate(log.sequence) if name == "TICK")
    # The header and the configuration only: nothing ran.
    data = flown.read_bytes()
    header_only = tmp_path / "header.bin"
    offset = _offset_of_record(data, first_tick - 40)
    header_only.write_bytes(data[:offset])
    run = cli(capsys, header_only)
    assert run.returncode == 2 and "no TICK and THR records" in run.stderr and "Traceback" not in run.stderr
    # A key this code does not know (a log from another version).
    with pytest.raises(ReplayError, match="cannot be loaded by this code"):
        from autopilot.offline.replay import parse, replay_config

        run_ = parse(log)
        run_.cfg_values["controller.no_such_key"] = 1.0
        replay_config(run_, state_dir=str(tmp_path))
    run = cli(capsys, flown, "--set", "controller.type=nonsense")
    assert run.returncode == 2 and "controller.type" in run.stderr and "Traceback" not in run.stderr


def _offset_of_record(data: bytes, index: int) -> int:
    """Where the index-th record starts (walking the file as the reader does)."""
    from autopilot.flightlog.dataflash import FMT_TYPE

    sizes = {FMT_TYPE: 89}
    ofs = 0
    for _ in range(index):
        kind = data[ofs + 2]
        if kind == FMT_TYPE:
            sizes[data[ofs + 3]] = data[ofs + 4]
        ofs += sizes[kind]
    return ofs


def test_a_per_arming_log_says_it_is_not_complete_and_still_compares(tmp_path):
    cfg = load_config(overrides=[f"storage.state_dir={tmp_path / 'state'}", "log.when=armed"])
    vs = InProcessVessel(cfg, guidance="hold")
    try:
        vs.run(2.0)
        vs.ground.send(v.Arm(True))
        vs.ground.send(v.SetMode(Mode.LOITER))
        vs.run(3.0)
        vs.ground.send(v.Arm(False))
        vs.run(0.2)
        path = vs.daemon.flightlog.report()["log_file"]
    finally:
        vs.close()
    result = replay(path)
    assert result["bit_exact_expected"] is False and "not in the log" in result["why"]
    assert result["ticks_compared"] > 250 and math.isfinite(result["max_command_diff_rps"])
    assert "bit for bit expected: no" in format_result(result)


def test_a_vessel_file_instead_of_the_logs_configuration(flown):
    # The vessel file has the defaults: no battery failsafe at 10.5 V, so the replay stays in its
    # mode where the logged run held, and it says it was not the log's configuration.
    result = replay(flown, config_path=Path(__file__).parents[1] / "configs" / "cybership2.toml")
    assert result["bit_exact_expected"] is False and result["config"].endswith("cybership2.toml")
    assert result["mode_ticks_disagreeing"] > 0 and result["max_command_diff_rps"] > 0.0
