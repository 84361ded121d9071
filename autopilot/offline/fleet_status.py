"""`autopilot fleet status`: every live vessel's state, mode, position and faults, read from the
router (its telemetry and its liveliness token), one line per vessel, refreshed as `watch` would.
It is a client of link.router with the shore station's credentials (link.user, link.password_file)."""
from __future__ import annotations

import json
import sys
import threading
import time

from autopilot.fleet.presence import live_vessels
from drivers.zenoh_session import link_session

STALE_S = 3.0  # telemetry older than this is shown as silent


class FleetWatch:
    def __init__(self, session):
        self.session = session
        self.latest: dict[str, tuple[float, dict]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber("vessel/*/telemetry", self._on)

    def _on(self, sample) -> None:
        try:
            row = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.latest[str(sample.key_expr).split("/")[1]] = (time.monotonic(), row)

    def lines(self) -> list[str]:
        live = {v.vessel_id: v.system_id for v in live_vessels(self.session)}
        now = time.monotonic()
        with self._lock:
            latest = dict(self.latest)
        out = [f"{'vessel':<16} {'sys':>3} {'state':<8} {'mode':<7} {'armed':<5} {'x_n_m':>8} {'y_e_m':>8} "
               f"{'psi_rad':>7}  faults"]
        for vessel in sorted(set(live) | set(latest)):
            seen_s, row = latest.get(vessel, (None, {}))
            silent = seen_s is None or now - seen_s > STALE_S
            eta = row.get("eta") or [float("nan")] * 3
            state = "silent" if silent else row.get("state", "?")
            out.append(f"{vessel:<16} {live.get(vessel, '-'):>3} {state:<8} {row.get('mode', '?'):<7} "
                       f"{str(row.get('armed', '?')):<5} {eta[0]:8.2f} {eta[1]:8.2f} {eta[2]:7.2f}  "
                       f"{', '.join(row.get('faults') or []) or '-'}" + ("" if vessel in live else "  (no token: gone)"))
        return out

    def close(self) -> None:
        self._sub.undeclare()


def run_status(cfg, once: bool = False, period_s: float = 1.0) -> int:
    if not cfg.link.router:
        print("error: fleet status reads from a router: set link.router (and the shore's link.user, "
              "link.password_file)", file=sys.stderr)
        return 2
    session = link_session(cfg.link)
    watch = FleetWatch(session)
    try:
        time.sleep(min(period_s, 1.0))  # one telemetry period to hear everyone
        while True:
            text = "\n".join(watch.lines())
            if once:
                print(text)
                return 0
            sys.stdout.write("\x1b[H\x1b[2J" + time.strftime("%H:%M:%S ") + f"router {cfg.link.router}\n" + text + "\n")
            sys.stdout.flush()
            time.sleep(period_s)
    except KeyboardInterrupt:
        return 0
    finally:
        watch.close()
        session.close()
