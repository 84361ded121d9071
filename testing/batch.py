"""The long in-process experiments the tests re-measure: run at a low priority, and ahead of time.

They run beside tests that work in real time (the HIL daemons and simulators, the SocketCAN VM),
which miss their deadlines when a batch of experiments takes their cores: in one clean-clone run
the host's sensor-wire circles lost tracking and positions beside the docs' claims. Their results
do not depend on when they get the CPU, so their processes ask for less of it (a higher nice,
which needs no privilege).

At that priority they can also start ahead of the tests that read them: under pytest-xdist the
first worker to finish collecting starts `python -m testing.batch DIR MODULE...`, which runs every
module's RUNS through its `_run` in a pool at nice 10 and writes each result to DIR as it ends.
While the real-time tests wait on their sockets, the experiments take the idle CPU; the fixtures
then read the results (`results`). Without xdist the fixture runs them itself, as before.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import pickle
import subprocess
import sys
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

BATCH_NICENESS = 10  # CFS weight 110 against 1024 at 0: about a tenth of a contended core
WAIT_TIMEOUT_S = 3600.0  # for all of a module's runs ahead of time (about 10 minutes of CPU)
# Set by start_ahead: the folder of this session's results ahead of time, and the modules in it.
_ahead: tuple[Path, frozenset[str]] | None = None


def batch_pool(workers: int = 2) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=workers, initializer=os.nice, initargs=(BATCH_NICENESS,))


def results(module: str, runs: dict, run) -> dict:
    """{name: run(job)} for the module's runs: from the runs started ahead of time, else here."""
    if _ahead is not None and module in _ahead[1]:
        return _read_ahead(_ahead[0], module, list(runs))
    with batch_pool() as pool:
        return dict(zip(runs, pool.map(run, runs.values())))


def start_ahead(directory: Path, modules: list[str], session_pid: int) -> None:
    """Run the modules' experiments ahead of time into directory, unless another process already
    started them there (both xdist workers call this with the same folder). They stop when the
    process session_pid (the test session's) ends: one worker may end before the other has read
    its results, so not the worker."""
    global _ahead
    directory.mkdir(parents=True, exist_ok=True)
    _ahead = directory, frozenset(modules)
    try:
        fd = os.open(directory / "started", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    log = open(directory / "log", "w")  # noqa: SIM115 - the child's, for as long as it runs
    process = subprocess.Popen([sys.executable, "-m", "testing.batch", str(directory), str(session_pid), *modules],
                               stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                               cwd=Path(__file__).resolve().parents[1])
    os.write(fd, f"{process.pid}\n".encode())
    os.close(fd)


def _result_path(directory: Path, module: str, name: str) -> Path:
    return directory / hashlib.sha256(f"{module}::{name}".encode()).hexdigest()[:20]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError):  # a zombie (a child not yet reaped) has ended too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return True


def _runner_alive(directory: Path) -> bool:
    pid = (directory / "started").read_text().strip()
    return not pid or _alive(int(pid))  # no pid yet: the other worker is starting it


def _done(path: Path) -> bool:
    return path.with_suffix(".pkl").exists() or path.with_suffix(".err").exists()


def _read_ahead(directory: Path, module: str, names: list[str]) -> dict:
    deadline = time.monotonic() + WAIT_TIMEOUT_S
    out = {}
    for name in names:
        path = _result_path(directory, module, name)
        while not _done(path):
            if not _runner_alive(directory) and not _done(path):
                raise RuntimeError(f"the runs ahead of time stopped before {module} {name!r}:\n"
                                   f"{(directory / 'log').read_text()[-4000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{module} {name!r} not done ahead of time in {WAIT_TIMEOUT_S:.0f} s")
            time.sleep(0.2)
        if path.with_suffix(".err").exists():
            raise RuntimeError(f"{module} {name!r} failed ahead of time:\n{path.with_suffix('.err').read_text()}")
        out[name] = pickle.loads(path.with_suffix(".pkl").read_bytes())
    return out


def _run_one(module: str, job):
    return importlib.import_module(module)._run(job)


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)  # whole or absent: the reader polls for the name


def _exit_with_session(session_pid: int, pool: ProcessPoolExecutor) -> None:
    """An interrupted test run must not leave minutes of experiments running."""
    while not threading.Event().wait(1.0):
        if not _alive(session_pid):
            for child in list(getattr(pool, "_processes", {}).values()):
                child.terminate()
            os._exit(1)


def main(argv: list[str]) -> int:
    directory, session_pid, modules = Path(argv[0]), int(argv[1]), argv[2:]
    jobs = [(module, name, job) for module in modules
            for name, job in importlib.import_module(module).RUNS.items()]
    with batch_pool() as pool:
        threading.Thread(target=_exit_with_session, args=(session_pid, pool), daemon=True).start()
        futures = {pool.submit(_run_one, module, job): (module, name) for module, name, job in jobs}
        for future in as_completed(futures):
            module, name = futures[future]
            path = _result_path(directory, module, name)
            try:
                _write(path.with_suffix(".pkl"), pickle.dumps(future.result()))
            except Exception:  # noqa: BLE001 - the reader raises it, with its traceback
                _write(path.with_suffix(".err"), traceback.format_exc().encode())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
