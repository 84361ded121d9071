"""MAVLink ground-station figures: a 500-item mission uploaded by MAVSDK-Python, the real client.

The daemon runs alone (no simulator: the mission protocol does not need the vessel to move) on
loopback UDP; MAVSDK listens on the daemon's udpout port as QGroundControl would. The figure is
the wall time of MissionRaw.upload_mission (MISSION_COUNT to the vehicle's MISSION_ACK, the
mission written to disk atomically before that ACK), the median of a few uploads; the download
of the same mission is timed beside it.
"""
from __future__ import annotations

import time

from benchmarks.common import Context, Figure, median
from testing.hil_support import START_TIMEOUT_S, bench_overrides, free_udp_port, spawn, stop

ITEMS = 500
REPEATS = {"full": 5, "quick": 3, "smoke": 1}
ORIGIN_LAT_DEG, ORIGIN_LON_DEG = 63.4389, 10.3990  # the default local origin


def _items(raw_item):
    return [raw_item(seq=i, frame=6, command=16, current=int(i == 0), autocontinue=1, param1=0.0,
                     param2=0.5, param3=0.0, param4=0.0, x=round((ORIGIN_LAT_DEG + 1e-6 * i) * 1e7),
                     y=round((ORIGIN_LON_DEG + 2e-6 * (i % 7)) * 1e7), z=0.0, mission_type=0)
            for i in range(ITEMS)]


def run(ctx: Context) -> list[Figure]:
    try:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
    except ImportError as exc:  # MAVSDK is a test extra
        return [Figure("mission_upload_500_s", None, "s", "MAVSDK uploads 500 items", f"no MAVSDK: {exc}")]
    work = ctx.work_dir / "mavlink"
    work.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    overrides = bench_overrides([f'mavlink.endpoints=["udpout:127.0.0.1:{port}"]'], state_dir=work / "state")
    daemon = spawn("autopilot.cli", ["run"], overrides, work / "autopilot.log")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(START_TIMEOUT_S)
        if system is None:
            return [Figure("mission_upload_500_s", None, "s", "MAVSDK uploads 500 items", "no vehicle heartbeat")]
        mission = MissionRaw(system)
        items = _items(MissionItem)
        uploads, downloads = [], []
        for _ in range(REPEATS[ctx.mode]):
            start = time.perf_counter()
            mission.upload_mission(items)
            uploads.append(time.perf_counter() - start)
            start = time.perf_counter()
            got = mission.download_mission()
            downloads.append(time.perf_counter() - start)
            assert len(got) == ITEMS, f"downloaded {len(got)} of {ITEMS}"
        ctx.log(f"  mission upload of {ITEMS} items: {', '.join(f'{u:.3f}' for u in uploads)} s; "
                f"download {', '.join(f'{d:.3f}' for d in downloads)} s")
    finally:
        if hasattr(sdk, "destroy"):
            sdk.destroy()
        stop(daemon)
    return [Figure("mission_upload_500_s", median(uploads), "s",
                   f"MAVSDK-Python {ITEMS}-item MissionRaw upload to the daemon over loopback UDP, stored on disk "
                   f"before the ACK; median of {len(uploads)}"),
            Figure("mission_download_500_s", median(downloads), "s",
                   f"the same mission downloaded back by MAVSDK; median of {len(downloads)}")]
