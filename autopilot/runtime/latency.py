"""Sensor-to-command latency: from a sensor sample's own time stamp to the CAN command that
answers it, i.e. the first esc.RawCommand sent after the sample was fed to the estimator.

It adds up the sensor link (publish to mailbox), the wait in the mailbox for the next control
tick (up to one loop period: samples and ticks are not synchronised), and the tick's own work
up to the frame being handed to the bus. Sample stamps must be on the daemon's clock
(CLOCK_MONOTONIC of the same host, as docs/runtime.md requires of the sensor link).

A fixed-bin histogram, like the loop's lateness: bounded memory however long the daemon runs.
"""
from __future__ import annotations

import math
from bisect import bisect_left
from itertools import accumulate

BIN_S = 10e-6        # 10 us resolution
RANGE_S = 0.1        # 0-100 ms in bins; longer waits go into one overflow bin
_N_BINS = round(RANGE_S / BIN_S)


class SensorToCommandLatency:
    def __init__(self, name: str = "sensor_to_command") -> None:
        self.name = name  # the summary's key prefix
        self.samples = 0
        self.max_s = -math.inf
        self.total_s = 0.0
        self._bins = [0] * (_N_BINS + 1)

    def answered(self, sample_times_s, sent_s: float) -> None:
        """A command was handed to the bus at sent_s; it answers the samples stamped sample_times_s."""
        for t_s in sample_times_s:
            latency_s = sent_s - t_s
            self.samples += 1
            self.total_s += latency_s
            if latency_s > self.max_s:
                self.max_s = latency_s
            self._bins[min(max(int(latency_s / BIN_S), 0), _N_BINS)] += 1

    def quantile_s(self, q: float) -> float:
        """Nearest-rank quantile as its bin's upper edge, capped at the maximum; NaN if empty."""
        if not self.samples:
            return math.nan
        rank = max(1, math.ceil(q * self.samples - 1e-9))
        i = bisect_left(list(accumulate(self._bins)), rank)
        return min((i + 1) * BIN_S if i < _N_BINS else math.inf, self.max_s)

    def summary(self) -> dict:
        ms = 1e3
        empty = not self.samples
        n = self.name
        return {
            f"{n}_samples": self.samples,
            f"{n}_ms_p50": self.quantile_s(0.50) * ms,
            f"{n}_ms_p99": self.quantile_s(0.99) * ms,
            f"{n}_ms_max": math.nan if empty else self.max_s * ms,
            f"{n}_ms_mean": math.nan if empty else self.total_s / self.samples * ms,
        }
