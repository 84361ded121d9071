"""Token buckets: how much of something a peer may have per second. Pure: time comes in as now_s."""
from __future__ import annotations

from collections import OrderedDict


class TokenBucket:
    """`rate_per_s` tokens a second, at most `burst` saved up; take() spends one if there is one."""

    __slots__ = ("rate_per_s", "burst", "tokens", "t_s")

    def __init__(self, rate_per_s: float, burst: float, now_s: float = 0.0):
        self.rate_per_s, self.burst = float(rate_per_s), float(burst)
        self.tokens, self.t_s = float(burst), now_s

    def take(self, now_s: float) -> bool:
        if now_s > self.t_s:
            self.tokens = min(self.burst, self.tokens + (now_s - self.t_s) * self.rate_per_s)
            self.t_s = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class KeyedBuckets:
    """One bucket per key (a peer, or a peer and a kind of answer), at most max_keys of them:
    the least recently used is forgotten, so a flood from many ports cannot grow the table."""

    def __init__(self, rate_per_s: float, burst: float, max_keys: int = 256):
        self.rate_per_s, self.burst, self.max_keys = rate_per_s, burst, max_keys
        self._buckets: OrderedDict = OrderedDict()

    def take(self, key, now_s: float) -> bool:
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = self._buckets[key] = TokenBucket(self.rate_per_s, self.burst, now_s)
            if len(self._buckets) > self.max_keys:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(key)
        return bucket.take(now_s)

    def set_rate(self, rate_per_s: float, burst: float) -> None:
        self.rate_per_s, self.burst = rate_per_s, burst
        for bucket in self._buckets.values():
            bucket.rate_per_s, bucket.burst = rate_per_s, burst
