"""What every benchmark group shares: a figure record, timing statistics, the machine's identity.

Timing on a shared 2-core machine is noisy (other processes take the CPU in bursts), so every
per-call figure is a median or a high percentile of many samples, never a mean, and the
groups that time whole runs take the best of a few repeats where the issue asks for a typical
figure. Nothing here asserts a speed: the numbers are reported, the README compares them.
"""
from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from testing.stats import median, percentile  # noqa: F401  (the groups import them from here)

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Figure:
    """One reported number: key (as in the JSON), value (None: not measured, see note), unit,
    what was measured and how (`how`), and anything the reader must know (`note`)."""

    key: str
    value: float | int | None
    unit: str
    how: str
    note: str = ""


MODES = ("full", "quick", "smoke")


@dataclass
class Context:
    """Run-wide settings every group receives. mode: "full" (the README's figures), "quick"
    (every run shortened, a few minutes in all) or "smoke" (seconds: for the test suite; the
    numbers mean nothing)."""

    mode: str
    work_dir: Path
    log: Callable[[str], None] = print
    tables: dict = field(default_factory=dict)   # name -> list of row dicts, for the JSON

    def table(self, name: str, rows: list[dict]) -> None:
        self.tables[name] = rows


def time_calls_us(call: Callable[[int], object], count: int, warmup: int = 200) -> list[float]:
    """Durations of call(i) for i in range(count), in microseconds, after `warmup` untimed calls."""
    clock = time.perf_counter
    for i in range(warmup):
        call(i)
    out = []
    for i in range(count):
        start = clock()
        call(i)
        out.append((clock() - start) * 1e6)
    return out


def machine() -> dict:
    """nproc, CPU model, Python and the libraries whose speed the figures depend on."""
    import numpy

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import filterpy
        filterpy_version = filterpy.__version__
    except ImportError:
        filterpy_version = None
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "implementation": sys.implementation.name, "numpy": numpy.__version__,
            "filterpy": filterpy_version, "platform": platform.platform(),
            "load_average_at_start": list(load) if load else None}


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process from /proc (MiB), None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None
