"""Which backend feeds which sensor, from config (gnss.source, heading.source).

Zenoh JSON (drivers/sensor_link.py) serves whatever no other wire does, and always the yaw rate.
A serial or UDP wire carries the position and, where heading.source names the same protocol,
the heading too (a gyrocompass or a dual-antenna receiver on the GNSS wire).
"""
from __future__ import annotations

from drivers.byte_sources import ByteSource, SerialSource, UdpSource
from drivers.nmea import NmeaDecoder


def zenoh_sensors(cfg) -> tuple[str, ...]:
    """The sensors that still come as Zenoh JSON."""
    out = ["yaw_rate"]
    if cfg.gnss.source == "zenoh":
        out.append("position")
    if cfg.heading.source == "zenoh":
        out.append("heading")
    return tuple(out)


def sensor_timeouts_s(cfg) -> dict[str, float]:
    """Per sensor: how long without a sample is stale (two periods of its slowest rate, and never
    less than failsafe.sensor_timeout_s)."""
    floor = cfg.failsafe.sensor_timeout_s
    return {"position": max(floor, 2.0 / cfg.gnss.min_rate_hz), "heading": max(floor, 2.0 / cfg.heading.min_rate_hz),
            "yaw_rate": floor}


def open_wire_source(cfg, frame, intake, clock) -> ByteSource | None:
    """The serial or UDP backend gnss.source names (not yet started), or None for zenoh."""
    g = cfg.gnss
    if g.source in ("zenoh", "mavlink"):  # (mavlink: the ground link feeds the intake)
        return None
    sensors = ("position", "heading") if g.source.startswith(cfg.heading.source) else ("position",)
    if g.source.startswith("nmea"):
        decoder = NmeaDecoder(frame, uere_m=g.uere_m, delay_s=g.delay_s)
    else:
        from drivers.ubx import UbxDecoder  # pyubx2 only where a u-blox receiver is configured

        decoder = UbxDecoder(frame, delay_s=g.delay_s)
    if g.source == "nmea_udp":
        return UdpSource(g.udp_host, g.udp_port, decoder, intake, clock, sensors)
    return SerialSource(g.device, g.baud_bps, decoder, intake, clock, sensors)
