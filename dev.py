#!/usr/bin/env python3
"""Set-up and the two everyday jobs, with nothing but python3 on the machine.

    python3 dev.py demo [ARGS...]   create .venv, install, run the main job
    python3 dev.py test [ARGS...]   create .venv, install with test extras, run pytest on both cores

The virtual environment is re-installed only when pyproject.toml changes.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
DEMO = ["demo", "--duration", "120", "--out", "out/demo"]


def ensure_venv() -> None:
    stamp = VENV / ".installed"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        return
    if not (BIN / "python").exists():
        print(f"creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    pip = [str(BIN / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    subprocess.run([*pip, "--upgrade", "pip"], check=True)
    subprocess.run([*pip, "-e", f"{ROOT}[test]"], check=True)
    stamp.write_text(digest)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("demo", "test"):
        print(__doc__, file=sys.stderr)
        return 2
    ensure_venv()
    job, rest = argv[0], argv[1:]
    env = None  # this environment
    if job == "demo":
        command = [str(BIN / "autopilot"), *(rest or DEMO)]
    else:
        # Both cores (pytest-xdist): most of the suite waits on processes and sockets. `-n 0`
        # (or any -n) overrides. loadgroup keeps a module's tests on one worker where they share
        # a module-scoped fixture (tests/conftest.py marks them), so it is built once.
        workers = [] if any(a == "-n" or a.startswith(("-n", "--numprocesses")) for a in rest) else ["-n", "2"]
        # The order is tests/conftest.py's (VM, HIL, experiments, unit), not xdist's largest group first.
        dist = [] if any(a.startswith("--dist") for a in rest) else ["--dist", "loadgroup", "--no-loadscope-reorder"]
        command = [str(BIN / "python"), "-m", "pytest", *workers, *dist, *rest]
        # The suite starts hundreds of Python processes (daemons, simulators, ground stations);
        # with PYTHONDONTWRITEBYTECODE each compiled every source again, and pytest re-rewrote
        # every test module in each worker. The byte code goes into .venv, not the tree.
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(VENV / "pycache")
    return subprocess.run(command, cwd=ROOT, env=env).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
