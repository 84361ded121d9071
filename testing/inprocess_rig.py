"""The real Daemon in-process on a simulated clock, on its in-process ports (simulator/inprocess.py):
the plant, the simulated ESCs on a python-can virtual bus decoding its esc.RawCommand frames, and
no socket at all. A test may transform the samples (a glitch) through the `position(t, fix)` and
`heading(t, sample)` hooks. Deterministic and far faster than real time, so a test can walk a table
of faults.
"""
from __future__ import annotations

import logging
import tempfile

from autopilot.config import load_config
from simulator.inprocess import InProcessVessel as _Vessel


def overrides(extra=()) -> list[str]:
    # A state folder of its own, so no stored mission or parameters of the user's come in.
    return [f"storage.state_dir={tempfile.mkdtemp(prefix='inprocess-')}", *extra]


class InProcessVessel(_Vessel):
    def __init__(self, extra=(), guidance: str = "station_keeping", ground: bool = False):
        logging.getLogger("autopilot").setLevel(logging.ERROR)
        super().__init__(load_config(overrides=overrides(extra)), guidance=guidance, ground=ground)
