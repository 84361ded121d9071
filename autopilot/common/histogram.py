"""A fixed-bin histogram of durations: bounded memory however long the daemon runs, quantiles
that never under-estimate by more than one bin. The loop's lateness and the sensor-to-command
latency both count in one."""
from __future__ import annotations

import math
from bisect import bisect_left
from itertools import accumulate


class DurationHistogram:
    def __init__(self, bin_s: float, range_s: float) -> None:
        self.bin_s = float(bin_s)
        self.n_bins = round(range_s / bin_s)
        self.bins = [0] * (self.n_bins + 1)  # the last one counts everything beyond range_s
        self.count = 0
        self.total_s = 0.0
        self.max_s = -math.inf

    def record(self, value_s: float) -> None:
        self.count += 1
        self.total_s += value_s
        if value_s > self.max_s:
            self.max_s = value_s
        # Negative values (a clock waking early) count in bin 0.
        self.bins[min(max(int(value_s / self.bin_s), 0), self.n_bins)] += 1

    def quantile_s(self, q: float) -> float:
        """Nearest-rank quantile, reported as its bin's upper edge capped at the exact maximum;
        NaN when empty."""
        if not self.count:
            return math.nan
        rank = max(1, math.ceil(q * self.count - 1e-9))
        i = bisect_left(list(accumulate(self.bins)), rank)
        edge_s = (i + 1) * self.bin_s if i < self.n_bins else math.inf
        return min(edge_s, self.max_s)

    def mean_s(self) -> float:
        return self.total_s / self.count if self.count else math.nan
