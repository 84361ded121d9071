"""`autopilot log list|summary|plot|export` on a log the real daemon wrote (in-process, on the
simulated clock), checked against pymavlink's DFReader; and logs cut short or corrupted."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
from pymavlink import DFReader

from autopilot.cli import main
from testing.closed_loop_daemon import run_ticks


@pytest.fixture(scope="module")
def daemon_log(tmp_path_factory) -> Path:
    _durations, daemon = run_ticks(4.0)  # guidance circle: it arms itself, so a log per arming starts
    daemon.flightlog.close()
    report = daemon.flightlog.report()
    assert report["log_dropped"] == 0 and report["log_error"] is None
    path = tmp_path_factory.mktemp("logcli") / "00000001.BIN"
    shutil.copy(report["log_file"], path)
    return path


def dfreader_counts(path: Path) -> dict[str, int]:
    reader = DFReader.DFReader_binary(str(path))
    counts: dict[str, int] = {}
    while (m := reader.recv_msg()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_export_writes_one_csv_per_type_with_every_record(daemon_log, tmp_path, capsys):
    assert main(["log", "export", str(daemon_log), "--csv", str(tmp_path)]) == 0
    counts = dfreader_counts(daemon_log)
    for name, n in counts.items():
        with open(tmp_path / f"{name}.csv") as f:
            assert sum(1 for _ in csv.reader(f)) - 1 == n, name
    with open(tmp_path / "TICK.csv") as f:
        assert next(csv.reader(f))[:2] == ["TimeUS [1e-06 s]", "T [s]"]


def test_summary_names_the_mode_arming_and_the_circles_error(daemon_log, tmp_path, capsys):
    assert main(["log", "summary", str(daemon_log), "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "CIRCLE" in out and "armed at" in out and "faults: none" in out
    assert "position error from the reference mean" in out
    assert f"{dfreader_counts(daemon_log)['TICK']} ticks" in out


def test_summary_names_the_longest_gap_between_ticks(tmp_path, capsys):
    """A 0.25 s stall of the control task: the loop skips what it missed and starts on time again,
    so the log's lateness shows nothing of it; the gap between logged ticks does."""
    stalled = []

    def stall_once(daemon):
        if daemon.flightlog.report()["log_file"] and not stalled:
            stalled.append(daemon.clock.now_s())
            daemon.clock.sleep_until(daemon.clock.now_s() + 0.25)

    _durations, daemon = run_ticks(3.0, on_tick=stall_once)
    daemon.flightlog.close()
    path = daemon.flightlog.report()["log_file"]
    assert main(["log", "summary", str(path), "--json", str(tmp_path / "s.json")]) == 0
    summary = json.loads((tmp_path / "s.json").read_text())
    assert 249.0 < summary["tick_gap_ms_max"] < 270.0 and summary["long_tick_gaps"] == 1, summary
    assert "longest gap between ticks 2" in capsys.readouterr().out


def test_plot_draws_the_four_panels_and_the_innovations(daemon_log, tmp_path, capsys):
    assert main(["log", "plot", str(daemon_log), "--out", str(tmp_path)]) == 0
    for name in ("tracking.png", "innovations.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_list_shows_the_files_with_their_ids(daemon_log, capsys):
    assert main(["log", "list", "--dir", str(daemon_log.parent)]) == 0
    out = capsys.readouterr().out
    assert "00000001.BIN" in out and f"{daemon_log.stat().st_size}" in out


def test_a_log_cut_short_is_read_up_to_the_cut_with_a_warning_naming_it(daemon_log, tmp_path, capsys):
    cut = tmp_path / "cut.BIN"
    data = daemon_log.read_bytes()
    cut.write_bytes(data[:-5])
    assert main(["log", "summary", str(cut)]) == 0
    captured = capsys.readouterr()
    assert "cut short at offset" in captured.err
    offset = int(captured.err.split("offset ")[1].split()[0])
    assert 0 < len(data) - 5 - offset < 256  # the last record's start


def test_a_corrupt_log_is_an_error_naming_the_offset_not_a_traceback(daemon_log, tmp_path, capsys):
    data = bytearray(daemon_log.read_bytes())
    middle = data.index(b"\xa3\x95", len(data) // 2)
    data[middle:middle + 2] = b"\x00\x00"
    bad = tmp_path / "bad.BIN"
    bad.write_bytes(bytes(data))
    assert main(["log", "summary", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"corrupt log at offset {middle}" in err and "Traceback" not in err
    assert main(["log", "summary", str(tmp_path / "missing.BIN")]) == 2
    assert "No such file" in capsys.readouterr().err
