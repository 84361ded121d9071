"""`python -m benchmarks.flood_sender HOST:PORT RATE SECONDS [PORTS]`: the flood of the ground-link issue,
from a process of its own (so it does not share the measuring process's interpreter lock).

A third random bytes, a third random valid messages (commands with random parameters, parameter
requests and sets, set-current), a third mission abuse (counts, items out of order, clears),
from one UDP port (or PORTS of them, in turn), paced in batches every 10 ms. Loopback only: the target must be 127.x.
"""
from __future__ import annotations

import os
import random
import socket
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mv  # noqa: E402

POOL = 3000


def _pool(rng: random.Random) -> list[bytes]:
    mav = mv.MAVLink(None, srcSystem=rng.randrange(2, 250), srcComponent=190)
    out = []
    for i in range(POOL):
        kind = i % 3
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 280))))
            continue
        if kind == 1:
            choice = rng.randrange(4)
            if choice == 0:
                msg = mav.command_long_encode(1, 1, rng.choice([400, 176, 300, 20, 17, 224, 178, 192, 511, 512, 0]), 0,
                                              *(rng.uniform(-1e6, 1e6) for _ in range(7)))
            elif choice == 1:
                msg = mav.param_request_list_encode(1, 1)
            elif choice == 2:
                msg = mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", rng.random(), 9)
            else:
                msg = mav.mission_set_current_encode(1, 1, rng.randrange(0, 100))
        else:
            choice = rng.randrange(3)
            if choice == 0:
                msg = mav.mission_count_encode(1, 1, rng.randrange(0, 5000), 0)
            elif choice == 1:
                msg = mav.mission_item_int_encode(1, 1, rng.randrange(0, 5000), 5, 16, 0, 1, 0, 0, 0, 0,
                                                  rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), 0, 0)
            else:
                msg = mav.mission_clear_all_encode(1, 1, 0)
        out.append(msg.pack(mav))
    return out


def main(argv=None) -> int:
    args = list(argv or sys.argv[1:])
    target, rate, seconds = args[:3]
    ports = int(args[3]) if len(args) > 3 else 1
    host, port = target.rsplit(":", 1)
    if not host.startswith("127."):
        print("flood_sender: loopback targets only", file=sys.stderr)
        return 2
    rate, seconds = float(rate), float(seconds)
    pool = _pool(random.Random(1))
    socks = []
    for _ in range(ports):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        socks.append(sock)
    address = (host, int(port))
    per_batch = max(1, round(rate * 0.01))
    sent, i = 0, 0
    start = time.monotonic()
    next_t = start
    while time.monotonic() - start < seconds:
        for _ in range(per_batch):
            try:
                socks[i % ports].sendto(pool[i], address)
                sent += 1
            except OSError:
                pass
            i = (i + 1) % POOL
        next_t += 0.01
        time.sleep(max(0.0, next_t - time.monotonic()))
    print(f"sent {sent} datagrams in {time.monotonic() - start:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
