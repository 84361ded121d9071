"""Test tiers. `hil` starts processes (daemon, simulator, ground stations), `scenario` runs long
experiments in-process, `vm` boots the SocketCAN VM; every other test is `unit`, marked here so
that `python3 dev.py test -m unit` runs the fast tier (under a minute) and a test needs no mark
to belong to it."""
from __future__ import annotations

import pytest
from hypothesis import settings

# No per-example deadline: on a shared 2-core machine one example can take seconds of wall time
# for reasons that are not the code's (hypothesis' DeadlineExceeded was a flake, not a finding).
settings.register_profile("shared-machine", deadline=None)
settings.load_profile("shared-machine")

TIERS = ("hil", "scenario", "vm")


def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.parent.name == "vm":  # tests/vm/: run inside the VM by test_socketcan_vm
            item.add_marker(pytest.mark.vm)
        if not any(item.get_closest_marker(tier) for tier in TIERS):
            item.add_marker(pytest.mark.unit)
