"""CAN bus load at the configured bit rate, from the real DroneCAN frames and their rates: the
benchmark group. The model (frame bits, stuffing, traffic) is testing/can_bus_load.py."""
from __future__ import annotations

from autopilot.config import load_config
from benchmarks.common import Context, Figure
from testing.can_bus_load import bus_load


SECONDS = {"full": 60.0, "quick": 20.0, "smoke": 5.0}


def run(ctx: Context) -> list[Figure]:
    cfg = load_config()
    rows, exact, nominal, worst = bus_load(cfg, SECONDS[ctx.mode])
    ctx.table("can_traffic", rows)
    frames_per_s = sum(r["frames_per_s"] for r in rows)
    rate = f"{cfg.can.bitrate_bps / 1e6:g} Mbit/s"
    return [
        Figure("can_bus_load_fraction", exact, "fraction",
               f"bus load at {rate}: RawCommand at {cfg.loop.rate_hz:g} Hz + esc.Status at {cfg.esc.status_rate_hz:g} Hz "
               f"and NodeStatus at 1 Hz from {len(cfg.thrusters.names)} ESCs, real frames with their real stuff bits"),
        Figure("can_bus_load_fraction_worst_case", worst, "fraction", "the same with worst-case bit stuffing"),
        Figure("can_bus_load_fraction_no_stuffing", nominal, "fraction", "the same without stuff bits"),
        Figure("can_frames_per_s", frames_per_s, "1/s", "frames on the bus per second, all nodes"),
    ]


def format_tables(tables: dict) -> list[str]:
    if "can_traffic" not in tables:
        return []
    lines = ["", "CAN traffic (per message type):",
             f"  {'message':<16}{'transfers/s':>12}{'frames/tr':>10}{'frames/s':>10}{'bits/frame':>11}"
             f"{'worst':>7}{'kbit/s':>9}"]
    lines += [f"  {r['message']:<16}{r['transfers_per_s']:>12g}{r['frames_per_transfer']:>10g}{r['frames_per_s']:>10g}"
              f"{r['bits_per_frame_exact_mean']:>11.1f}{r['bits_per_frame_worst_case']:>7.0f}"
              f"{r['bits_per_s'] / 1e3:>9.1f}" for r in tables["can_traffic"]]
    return lines
