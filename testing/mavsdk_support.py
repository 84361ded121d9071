"""What the MAVSDK tests share (MAVSDK itself is imported by the tests, which skip without it)."""
from __future__ import annotations

import asyncio
import time


async def armable_becomes(telemetry, wanted: bool, timeout_s: float) -> bool:
    """Polls health() (it returns the current value) until is_armable is `wanted`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (await telemetry.health()).is_armable == wanted:
            return True
        await asyncio.sleep(0.2)  # the poll interval; the deadline bounds the wait
    return False
