"""Process pools for the long in-process experiments the tests re-measure.

They run beside tests that work in real time (the HIL daemons and simulators, the SocketCAN VM),
which miss their deadlines when a batch of experiments takes their cores: in one clean-clone run
the host's sensor-wire circles lost tracking and positions beside the docs' claims. Their results
do not depend on when they get the CPU, so their processes ask for less of it (a higher nice,
which needs no privilege).
"""
from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

BATCH_NICENESS = 10  # CFS weight 110 against 1024 at 0: about a tenth of a contended core


def batch_pool(workers: int = 2) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=workers, initializer=os.nice, initargs=(BATCH_NICENESS,))
