"""Failures of the ground link's own work (building or sending one message), by message kind.

One bad value must not take the telemetry down: whatever fails is counted under its kind, logged
once with its traceback (the first time that kind fails), and the caller goes on with the next
message. The counts are the report's `mavlink.mavlink_stream_errors`.
"""
from __future__ import annotations

import logging
from collections import Counter


class FailureCounter:
    def __init__(self, log: logging.Logger):
        self.log = log
        self.counts: Counter = Counter()

    def run(self, kind: str, work, *args):
        """work(*args), or None when it raises (counted under kind; logged the first time)."""
        try:
            return work(*args)
        except Exception:
            if not self.counts[kind]:
                self.log.exception("MAVLink: %s failed (counted in mavlink_stream_errors, logged once; "
                                   "the other messages go on)", kind)
            self.counts[kind] += 1
            return None
