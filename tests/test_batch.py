"""testing/batch.py: the experiments behind the claims, run ahead of time in a process of their own.

This module is itself the experiments' module: `python -m testing.batch` imports it and runs
RUNS through _run, as it does tests/test_robust_controller.py's."""
from __future__ import annotations

import os
import subprocess
import threading
import time
from pathlib import Path

import pytest

from testing import batch

RUNS = {"square of 3": 3, "niceness": "niceness", "fails": "fail", "blocks": "block"}


def _run(job):
    if job == "niceness":
        return os.getpriority(os.PRIO_PROCESS, 0)
    if job == "fail":
        raise ValueError("a run that fails")
    if job == "block":
        threading.Event().wait()  # until the runner is stopped
    return job * job


def _not_here(job):
    raise AssertionError(f"{job!r} ran in the test's process, not ahead of time")


@pytest.fixture
def ahead(monkeypatch, tmp_path):
    monkeypatch.setattr(batch, "_ahead", None)
    session = subprocess.Popen(["sleep", "600"])  # stands in for the test session's process
    yield tmp_path, session
    session.kill()
    session.wait()


def _wait(predicate, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def test_results_come_from_the_runs_ahead_of_time_at_a_low_priority(ahead):
    directory, session = ahead
    batch.start_ahead(directory, [__name__], session_pid=session.pid)
    runner = (directory / "started").read_text()
    batch.start_ahead(directory, [__name__], session_pid=session.pid)  # the other worker: no second runner
    assert (directory / "started").read_text() == runner
    got = batch.results(__name__, {"square of 3": 3, "niceness": "niceness"}, _not_here)
    assert got == {"square of 3": 9, "niceness": min(19, os.getpriority(os.PRIO_PROCESS, 0) + batch.BATCH_NICENESS)}
    with pytest.raises(RuntimeError, match="ValueError: a run that fails"):
        batch.results(__name__, {"fails": "fail"}, _not_here)


def test_a_module_not_started_ahead_runs_in_the_fixture_at_the_same_low_priority(ahead):
    directory, session = ahead
    batch.start_ahead(directory, [__name__], session_pid=session.pid)
    got = batch.results("tests.another_module", {"square of 3": 3, "niceness": "niceness"}, _run)
    assert got == {"square of 3": 9, "niceness": min(19, os.getpriority(os.PRIO_PROCESS, 0) + batch.BATCH_NICENESS)}


def test_the_runs_stop_with_the_session_and_the_fixture_says_so(ahead):
    directory, session = ahead
    batch.start_ahead(directory, [__name__], session_pid=session.pid)
    runner = int((directory / "started").read_text())
    assert _wait(lambda: len(_children(runner)) >= 2), "the runner's pool did not start"
    pool = _children(runner)
    assert batch.results(__name__, {"square of 3": 3}, _not_here) == {"square of 3": 9}
    session.kill()
    session.wait()
    assert _wait(lambda: not any(map(batch._alive, [runner, *pool]))), "the runs outlived the session"
    with pytest.raises(RuntimeError, match="stopped before"):
        batch.results(__name__, {"blocks": "block"}, _not_here)
