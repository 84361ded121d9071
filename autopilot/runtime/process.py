"""What every long-running command needs: logging, and SIGINT/SIGTERM turned into a stop event."""
from __future__ import annotations

import gc
import json
import logging
import math
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM; the loop checks it every tick."""
    stop = threading.Event()

    def handler(signum, _frame):
        logging.getLogger("process").info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_json(path: Path, payload: dict) -> None:
    """Strict JSON (non-finite numbers become null), written atomically."""
    write_text_atomic(Path(path), json.dumps(_json_safe(payload), indent=2) + "\n")


def remove_orphaned_temporaries(path: Path) -> int:
    """Delete the temporary files write_text_atomic(path) left behind when killed mid-save (the
    file itself is whole: old or new). Run at start, before anything writes; returns how many."""
    removed = 0
    for tmp in Path(path).parent.glob(f".{Path(path).name}.*.tmp"):
        try:
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def write_text_atomic(path: Path, text: str) -> None:
    """Write to a temporary file in the same folder, flush it to the disk, rename it over path and
    flush the folder: a crash or power cut leaves the old file or the new one, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a power cut
    finally:
        os.close(dir_fd)


def run_service(args, build) -> int:
    """The body of `autopilot run` and `simulator run`: log, load the config, build the service,
    run it until a signal or --duration, close it, write --report."""
    from autopilot.config import load_config

    setup_logging(args.log_level)
    cfg = load_config(args.config, overrides=args.overrides)
    stop = stop_on_signals()
    service = build(cfg)
    # Everything imported and built so far lives as long as the process: move it out of the
    # cyclic collector's sight, so that a full collection during the fixed-rate loop scans only
    # what the loop itself allocates (without this, one full pass over the ~10^5 start-up
    # objects stalls a tick by milliseconds).
    gc.collect()
    gc.freeze()
    try:
        report = service.run(stop, duration_s=args.duration)
    finally:
        service.close()
    if args.report:
        write_json(args.report, report)
    return 0
