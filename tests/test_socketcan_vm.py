"""The `socketcan` tests, run for real: inside a small VM with a stock Debian kernel and vcan0.

This machine's kernel has no SocketCAN, so tests/vm/socketcan_vm.py boots Debian's kernel under
QEMU with the host's filesystem (read-only, overlaid) and runs ONE pytest inside:
`pytest -m socketcan` over the files below, with this venv. The outer tests pass only if that run
passed AND every `socketcan` test collected here ran and passed there (none skipped, none missing):
an inner run that silently skipped would fail them.

Skipped, with the reason, where no VM can start (no qemu and no way to install it, not root, no
package archive) unless AUTOPILOT_REQUIRE_VM=1 (.ci/run sets it): then that is a failure. Skipped
too where vcan0 already exists (the socketcan tests then run directly in this suite) and inside the
VM itself.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.vm import socketcan_vm

pytestmark = pytest.mark.vm

REPO = Path(__file__).resolve().parents[1]
INNER_FILES = ("tests/test_zenoh_can.py", "tests/vm/test_vcan.py", "tests/vm/test_vcan_gnss.py")
SELECT = ("-m", "socketcan", "-p", "no:cacheprovider", *INNER_FILES)
# -v: each test's name as it starts, so a VM killed at its timeout shows which test it was in;
# -r: a PASSED/SKIPPED/... line per test in the summary; a test that runs on past the fault
# handler's timeout prints every thread's stack.
INNER_ARGS = ("-v", "-rfEsxXp", "-o", "faulthandler_timeout=240", *SELECT)
# The whole VM run: 140 s alone here, 195 s beside one busy core. Longer than the inner tests'
# own timeouts (a HIL test waits up to 180 s twice), so that a slow test fails with its message
# rather than with a kill.
VM_TIMEOUT_S = 900.0


def _unavailable(reason: str):
    if os.environ.get("AUTOPILOT_REQUIRE_VM") == "1":
        pytest.fail(f"AUTOPILOT_REQUIRE_VM=1 but no VM: {reason}")
    pytest.skip(reason)


def _collect_expected() -> subprocess.Popen:
    """The socketcan test ids, collected here (collection ignores skipif): what must pass inside."""
    return subprocess.Popen([sys.executable, "-m", "pytest", "--collect-only", "-q", *SELECT], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.fixture(scope="module")
def image():
    """The cached VM image, built on first use (downloads from the Debian archive)."""
    if os.environ.get("AUTOPILOT_IN_VM") == "1":
        pytest.skip("already inside the VM")
    if os.path.exists("/sys/class/net/vcan0") and os.environ.get("AUTOPILOT_REQUIRE_VM") != "1":
        pytest.skip("vcan0 exists here: the socketcan tests run directly in this suite, no VM needed")
    t0 = time.monotonic()
    try:
        built = socketcan_vm.prepare()
    except socketcan_vm.VMUnavailable as exc:
        _unavailable(str(exc))
    built.prepare_s = time.monotonic() - t0
    return built


@pytest.fixture(scope="module")
def vm_run(image):
    prepare_s = image.prepare_s
    collector = _collect_expected()  # on the host's other core while the VM boots
    try:
        result = socketcan_vm.run([sys.executable, "-m", "pytest", *INNER_ARGS], cwd=REPO, timeout_s=VM_TIMEOUT_S,
                                  image=image)
    except socketcan_vm.VMUnavailable as exc:
        collector.kill()
        _unavailable(str(exc))
    finally:
        collected, _ = collector.communicate(timeout=120)
    expected = [line.strip() for line in collected.splitlines() if "::" in line]
    assert collector.returncode == 0 and expected, f"collecting the socketcan tests failed:\n{collected}"
    boot = "none" if result.boot_s is None else f"{result.boot_s:.1f} s"
    inner = result.output.strip().splitlines()[-1:] or ["no output"]
    print(f"\nVM ({image.manifest['kernel_package']}): prepare {prepare_s:.1f} s, boot {boot}, "
          f"whole run {result.elapsed_s:.1f} s, QEMU's niceness {result.niceness}; inside: {inner[0]}")
    return result, expected


def _diagnosis(result) -> str:
    return (f"exit code {result.returncode} {result.error} (QEMU's niceness {result.niceness})\n--- inner output (tail)\n{result.output[-6000:]}"
            f"\n--- kernel console (tail)\n{result.console[-2000:]}")


def test_the_vm_booted_and_the_inner_pytest_passed(vm_run):
    result, expected = vm_run
    assert result.returncode == 0, _diagnosis(result)
    if os.geteuid() == 0:  # permitted here: the guest's real-time processes get the host's CPU first
        assert result.niceness == max(-20, os.getpriority(os.PRIO_PROCESS, 0) + socketcan_vm.QEMU_NICENESS)
    summary = result.output.strip().splitlines()[-1]
    counts = dict((word, int(n)) for n, word in re.findall(r"(\d+) (\w+)", summary.split(" in ")[0]))
    assert counts.get("passed") == len(expected) and set(counts) <= {"passed", "deselected"}, \
        f"inner summary {summary!r}, expected {len(expected)} passed\n{_diagnosis(result)}"


def test_every_socketcan_test_ran_inside_and_passed(vm_run):
    result, expected = vm_run
    passed = {line.split(" ", 1)[1].strip() for line in result.output.splitlines() if line.startswith("PASSED ")}
    others = [line for line in result.output.splitlines()
              if line.split(" ", 1)[0] in ("FAILED", "ERROR", "SKIPPED", "XFAIL", "XPASS")]
    assert not others, "\n".join(others)
    missing = sorted(set(expected) - passed)
    assert not missing, f"socketcan tests that did not pass in the VM: {missing}\n{_diagnosis(result)}"
    assert len(expected) >= 15  # 10 back-to-back on socketcan + 5 on the daemon, driver and ESCs


# ---------------------------------------------------------------- the image cache

def _no_apt(args, **_kwargs):
    pytest.fail(f"apt was called: {args}")


def test_a_warm_prepare_checks_the_hashes_and_downloads_nothing(image, monkeypatch):
    monkeypatch.setattr(socketcan_vm, "_apt", _no_apt)
    again = socketcan_vm.prepare()
    assert again.manifest == image.manifest
    for entry in again.manifest["files"].values():
        assert socketcan_vm.sha256(again.root / entry["path"]) == entry["sha256"]
    assert again.manifest["kernel_package"].startswith("linux-image-6.") and "vcan" in again.manifest["modules"]


def test_a_damaged_image_is_rebuilt_the_same_from_the_cached_debs(image, tmp_path, monkeypatch):
    copy = tmp_path / "vm"
    for key in ("kernel_deb", "busybox_deb"):  # the .debs as they are (linked, not copied, where possible)
        path = image.manifest["files"][key]["path"]
        (copy / path).parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(image.root / path, copy / path)
        except OSError:
            shutil.copyfile(image.root / path, copy / path)
    shutil.copytree(image.root / "image", copy / "image")
    shutil.copyfile(image.root / "manifest.json", copy / "manifest.json")
    (copy / image.manifest["files"]["initramfs"]["path"]).write_bytes(b"not an initramfs")
    monkeypatch.setenv("AUTOPILOT_VM_CACHE", str(copy))
    monkeypatch.setattr(socketcan_vm, "_apt", _no_apt)  # nothing to download: the .debs match their hashes
    rebuilt = socketcan_vm.prepare()
    assert rebuilt.root == copy.resolve()
    assert rebuilt.manifest["files"] == image.manifest["files"]  # same bytes: the build is reproducible
    assert rebuilt.manifest["modules"] == image.manifest["modules"]
