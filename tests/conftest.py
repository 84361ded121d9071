"""Test tiers. `hil` starts processes (daemon, simulator, ground stations), `scenario` runs long
experiments in-process, `vm` boots the SocketCAN VM; every other test is `unit`, marked here so
that `python3 dev.py test -m unit` runs the fast tier and a test needs no mark to belong to it.
How dev.py distributes them over the two workers: docs/testing.md."""
from __future__ import annotations

import os

import pytest
from hypothesis import settings

from testing import batch

# No per-example deadline: on a shared 2-core machine one example can take seconds of wall time
# for reasons that are not the code's (hypothesis' DeadlineExceeded was a flake, not a finding).
settings.register_profile("shared-machine", deadline=None)
settings.load_profile("shared-machine")

TIERS = ("hil", "scenario", "vm")

# The order the tiers are handed to the two workers. The VM first, beside the unit tests and then
# the simulated hour of the soak (BESIDE_THE_VM): one process each, and nothing in real time,
# which together outlast the VM. Beside anything more the emulated guest's daemon and simulator
# stall: beside the experiments (the docs' claims run two processes of their own) and, in CI,
# beside the HIL tests' daemons and simulators, its sensors went stale and its CAN frames were
# lost. Then the HIL tests, and the long experiments last, the longest first (SLOWEST_FIRST, as
# measured in docs/testing.md), so that no worker waits long on the other.
FIRST_TO_LAST = ("vm", "unit", "hil", "scenario")
BESIDE_THE_VM = ("tests/test_soak.py::test_a_simulated_hour_of_dense_faults_breaks_no_invariant",)
SLOWEST_FIRST = ("tests/test_robust_controller.py", "tests/test_paper_claims.py")
# The modules whose fixture runs long experiments through testing.batch, and that fixture: under
# xdist they start ahead of time at a low priority, in the CPU the real-time tests leave idle.
AHEAD = {"tests/test_robust_controller.py": "claims", "tests/test_paper_claims.py": "results"}


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.parent.name == "vm":  # tests/vm/: run inside the VM by test_socketcan_vm
            item.add_marker(pytest.mark.vm)
        if not any(item.get_closest_marker(tier) for tier in TIERS):
            item.add_marker(pytest.mark.unit)
        module = item.nodeid.partition("::")[0]
        if _uses_a_fixture_of(module, item):
            # One worker for the module's tests (dev.py runs xdist's loadgroup): a module-scoped
            # fixture split over two workers is built twice. Outside the unit tier these are the
            # experiments behind the docs' claims, the VM, a daemon and simulator; inside it, a
            # batch of free decays, logged runs to replay (docs/testing.md: what it saved).
            item.add_marker(pytest.mark.xdist_group(module))
    items.sort(key=_place)


def _place(item) -> tuple[int, int]:
    if item.nodeid in BESIDE_THE_VM:
        return FIRST_TO_LAST.index("unit"), len(SLOWEST_FIRST) + 1  # after the unit tests
    tier = next(i for i, tier in enumerate(FIRST_TO_LAST) if item.get_closest_marker(tier))
    module = item.nodeid.partition("::")[0]
    slow = module in SLOWEST_FIRST and item.get_closest_marker("scenario")
    return tier, SLOWEST_FIRST.index(module) if slow else len(SLOWEST_FIRST)


def _uses_a_fixture_of(module: str, item) -> bool:
    """Whether item uses a fixture the module defines that outlives one test."""
    return any(d.scope in ("module", "package", "session") and d.baseid == module
               for defs in item._fixtureinfo.name2fixturedefs.values() for d in defs)


def pytest_collection_finish(session):
    worker = getattr(session.config, "workerinput", None)
    factory = getattr(session.config, "_tmp_path_factory", None)  # what tmp_path uses
    if worker is None or factory is None or os.environ.get("AUTOPILOT_TEST_AHEAD") == "0":
        return  # one process: each fixture runs its experiments when first used
    wanted = {item.module.__name__: path for item in session.items
              for path, fixture in AHEAD.items()
              if item.nodeid.startswith(path + "::") and fixture in item.fixturenames}
    if wanted:
        # The session's folder, which both workers' temporary folders are in (pytest keeps the last three).
        modules = sorted(wanted, key=lambda module: list(AHEAD).index(wanted[module]))
        batch.start_ahead(factory.getbasetemp().parent / "batch-ahead", modules, session_pid=os.getppid())
