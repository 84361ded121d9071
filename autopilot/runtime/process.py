"""What every long-running command needs: logging, and SIGINT/SIGTERM turned into a stop event."""
from __future__ import annotations

import gc
import logging
import signal
import sys
import threading

from autopilot.common.files import write_json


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
