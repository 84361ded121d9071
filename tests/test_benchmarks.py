"""The benchmark suite: its arithmetic (CAN bit counts, bus load, latency histogram) and one
end-to-end run in smoke mode. Structure and correctness only: no speed is asserted here."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from autopilot.config import load_config
from autopilot.runtime.latency import SensorToCommandLatency
from testing import can_bus_load as can_load
from testing.benchmark_keys import REQUIRED_KEYS
from testing.stats import median, percentile
from drivers.dronecan_codec import EscStatus, RawCommand, encode_frames

ROOT = can_load.__file__.rsplit("/testing/", 1)[0]


def _bits_of(data: bytes) -> list[int]:
    return [(byte >> (7 - i)) & 1 for byte in data for i in range(8)]


def test_crc15_is_cans_crc():
    # The CRC catalogue's check value of CRC-15/CAN over the ASCII "123456789".
    assert can_load.crc15(_bits_of(b"123456789")) == 0x059E


@pytest.mark.parametrize("bits, stuffed", [
    ([0] * 4, 0), ([0] * 5, 1), ([0] * 9, 1), ([0] * 10, 2),   # after a stuffed 1, zeros run anew
    ([0] * 5 + [1] * 4, 2),                        # the stuffed 1 starts the run of ones: 1 + 4 = 5
    ([0] * 5 + [1] * 3, 1), ([0, 1] * 10, 0), ([1] * 10, 2),
])
def test_stuff_bit_count(bits, stuffed):
    assert can_load.stuff_bit_count(bits) == stuffed


def test_frame_bit_counts():
    assert can_load.nominal_frame_bits(0) == 67 and can_load.nominal_frame_bits(8) == 131
    assert can_load.worst_case_frame_bits(8) == 131 + (54 + 64 - 1) // 4 == 160
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(0, 9))
        can_id = int(rng.integers(0, 1 << 29))
        data = bytes(rng.integers(0, 256, n).tolist())
        exact = can_load.exact_frame_bits(can_id, data)
        assert can_load.nominal_frame_bits(n) <= exact <= can_load.worst_case_frame_bits(n)
    # all-zero data and identifier: long runs of zeros, many stuff bits (one per 5 data zeros)
    assert can_load.exact_frame_bits(0, bytes(8)) >= can_load.nominal_frame_bits(8) + 64 // 5


def test_bus_load_is_frames_times_bits_over_bitrate():
    cfg = load_config()
    rows, exact, nominal, worst = can_load.bus_load(cfg, 2.0)
    by_name = {r["message"]: r for r in rows}
    # DroneCAN framing of the configured traffic: RawCommand for 4 ESCs is 7 payload bytes, one
    # frame; esc.Status is 14 bytes plus the 2-byte transfer CRC, three frames.
    assert len(encode_frames(RawCommand((1, 2, 3, 4)), 10, 0)) == 1
    assert len(encode_frames(EscStatus(0, 12.0, 1.0, 293.0, 600, 10, 0), 20, 0)) == 3
    assert by_name["esc.RawCommand"]["frames_per_s"] == cfg.loop.rate_hz
    assert by_name["esc.Status"]["frames_per_s"] == 3 * cfg.esc.status_rate_hz * 4
    assert by_name["NodeStatus"]["frames_per_s"] == 4
    assert by_name["esc.RawCommand"]["bits_per_frame_nominal"] == 131
    expected_nominal = (100 * 131 + 240 * by_name["esc.Status"]["bits_per_frame_nominal"] + 4 * 131) / 1e6
    assert nominal == pytest.approx(expected_nominal)
    assert exact == pytest.approx(sum(r["bits_per_s"] for r in rows) / cfg.can.bitrate_bps)
    assert nominal <= exact <= worst < 0.1


def test_latency_histogram_quantiles():
    latency = SensorToCommandLatency()
    assert math.isnan(latency.summary()["sensor_to_command_ms_p99"])
    rng = np.random.default_rng(1)
    stamps = rng.uniform(0.0, 0.01, 5000)
    sent_s = 1.0
    for t in stamps:
        latency.answered([sent_s - t], sent_s)      # latency == t
    summary = latency.summary()
    assert summary["sensor_to_command_samples"] == 5000
    # bins are 10 us wide and report their upper edge: within one bin of the exact percentile
    assert summary["sensor_to_command_ms_p50"] == pytest.approx(np.percentile(stamps, 50) * 1e3, abs=0.011)
    assert summary["sensor_to_command_ms_p99"] == pytest.approx(np.percentile(stamps, 99) * 1e3, abs=0.011)
    assert summary["sensor_to_command_ms_max"] == pytest.approx(stamps.max() * 1e3)
    latency.answered([0.0], 1.0)                    # 1 s: beyond the histogram, still the max
    assert latency.summary()["sensor_to_command_ms_max"] == pytest.approx(1000.0)


def test_statistics_helpers():
    assert median([3, 1, 2]) == 2 and median([4, 1, 2, 3]) == 2.5
    assert percentile(range(1, 101), 0.99) == 99 and percentile([5.0], 0.5) == 5.0


@pytest.mark.hil
def test_smoke_run_writes_every_required_key(tmp_path):
    out = tmp_path / "bench.json"
    result = subprocess.run([sys.executable, "-m", "benchmarks", "--smoke", "--json", str(out),
                             "--work-dir", str(tmp_path / "work")],
                            cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    payload = json.loads(out.read_text())
    assert payload["mode"] == "smoke" and not payload["errors"]
    for key in REQUIRED_KEYS:
        assert key in payload, key
        assert isinstance(payload[key], (int, float)) and math.isfinite(payload[key]), (key, payload[key])
    assert payload["machine"]["nproc"] >= 1 and payload["machine"]["python"]
    assert {"cost_vs_neurons", "cost_vs_duration", "can_traffic"} <= set(payload["tables"])
    assert [row["neurons"] for row in payload["tables"]["cost_vs_neurons"]] == [50, 100, 300, 1000, 2000]
    assert "mission_upload_500_s" in result.stdout and payload["mission_download_500_s"] > 0
