"""Test tiers. `hil` starts processes (daemon, simulator, ground stations), `scenario` runs long
experiments in-process, `vm` boots the SocketCAN VM; every other test is `unit`, marked here so
that `python3 dev.py test -m unit` runs the fast tier and a test needs no mark to belong to it.
How dev.py distributes them over the two workers: docs/testing.md."""
from __future__ import annotations

import pytest
from hypothesis import settings

# No per-example deadline: on a shared 2-core machine one example can take seconds of wall time
# for reasons that are not the code's (hypothesis' DeadlineExceeded was a flake, not a finding).
settings.register_profile("shared-machine", deadline=None)
settings.load_profile("shared-machine")

TIERS = ("hil", "scenario", "vm")
# The order the tiers are handed to the two workers. The VM first, beside the HIL tests (real
# time, light on CPU): beside the CPU-bound experiments the emulated guest's daemon and simulator
# missed their deadlines and its HIL tests failed (the docs' claims run two processes of their
# own). Then the long experiments, and the many short unit tests fill the end of the run instead
# of one worker waiting on the other's last long test.
FIRST_TO_LAST = ("vm", "hil", "scenario", "unit")


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.parent.name == "vm":  # tests/vm/: run inside the VM by test_socketcan_vm
            item.add_marker(pytest.mark.vm)
        if not any(item.get_closest_marker(tier) for tier in TIERS):
            item.add_marker(pytest.mark.unit)
        module = item.nodeid.partition("::")[0]
        if not item.get_closest_marker("unit") and _uses_a_fixture_of(module, item):
            # One worker for the module's tests (dev.py runs xdist's loadgroup): a module-scoped
            # fixture split over two workers is built twice, and outside the unit tier these are
            # costly (the experiments behind the docs' claims, the VM, a daemon and simulator).
            item.add_marker(pytest.mark.xdist_group(module))
    items.sort(key=lambda item: next(i for i, tier in enumerate(FIRST_TO_LAST) if item.get_closest_marker(tier)))


def _uses_a_fixture_of(module: str, item) -> bool:
    """Whether item uses a fixture the module defines that outlives one test."""
    return any(d.scope in ("module", "package", "session") and d.baseid == module
               for defs in item._fixtureinfo.name2fixturedefs.values() for d in defs)
