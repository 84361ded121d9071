"""Sensor-to-command latency: from a sensor sample's own time stamp to the CAN command that
answers it, i.e. the first esc.RawCommand sent after the sample was fed to the estimator.

It adds up the sensor link (publish to mailbox), the wait in the mailbox for the next control
tick (up to one loop period: samples and ticks are not synchronised), and the tick's own work
up to the frame being handed to the bus. Sample stamps must be on the daemon's clock
(CLOCK_MONOTONIC of the same host, as docs/runtime.md requires of the sensor link).

Counted in a fixed-bin histogram (autopilot/common/histogram.py), like the loop's lateness.
"""
from __future__ import annotations

import math

from autopilot.common.histogram import DurationHistogram

BIN_S = 10e-6        # 10 us resolution
RANGE_S = 0.1        # 0-100 ms in bins; longer waits go into one overflow bin


class SensorToCommandLatency:
    def __init__(self, name: str = "sensor_to_command") -> None:
        self.name = name  # the summary's key prefix
        self.histogram = DurationHistogram(BIN_S, RANGE_S)

    @property
    def samples(self) -> int:
        return self.histogram.count

    def answered(self, sample_times_s, sent_s: float) -> None:
        """A command was handed to the bus at sent_s; it answers the samples stamped sample_times_s."""
        for t_s in sample_times_s:
            self.histogram.record(sent_s - t_s)

    def quantile_s(self, q: float) -> float:
        return self.histogram.quantile_s(q)

    def summary(self) -> dict:
        ms = 1e3
        h, n = self.histogram, self.name
        return {
            f"{n}_samples": h.count,
            f"{n}_ms_p50": h.quantile_s(0.50) * ms,
            f"{n}_ms_p99": h.quantile_s(0.99) * ms,
            f"{n}_ms_max": h.max_s * ms if h.count else math.nan,
            f"{n}_ms_mean": h.mean_s() * ms,
        }
