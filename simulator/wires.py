"""The simulator's sensors on the wires real sensors use: NMEA 0183 on a pseudo-terminal or over
UDP, u-blox UBX on a pseudo-terminal, so that hardware-in-the-loop runs the daemon's real parsing
path (drivers/nmea.py, drivers/ubx.py).

The truth is encoded honestly: lat/lon from the local pose through the same origin as the
daemon's, the configured noise (simulator/sensors.py), and the wire's own precision
(simulator.nmea_decimals decimals of minutes).
"""
from __future__ import annotations

import errno
import logging
import math
import os
import socket
from pathlib import Path

from drivers.nmea import encode_gga, encode_hdt

log = logging.getLogger("simulator")


class PtyWire:
    """A pseudo-terminal whose slave end is linked at `link_path`, where the daemon opens it as a
    serial port. Writes never block: with nobody reading, the terminal's buffer fills and what
    does not fit is dropped and counted, as bytes on an unread serial line are lost (whole frames:
    see write)."""

    def __init__(self, link_path: str):
        self.master_fd, self._slave_fd = os.openpty()  # the slave stays open: no EIO while the reader is away
        os.set_blocking(self.master_fd, False)
        self.slave_path = os.ttyname(self._slave_fd)
        self.link_path = Path(link_path).expanduser()
        self.link_path.parent.mkdir(parents=True, exist_ok=True)
        if self.link_path.is_symlink() or self.link_path.exists():
            self.link_path.unlink()
        self.link_path.symlink_to(self.slave_path)
        self.bytes_tx = self.bytes_dropped = 0
        self._rest = b""  # the part of a frame the terminal had no room for
        log.info("sensors on pseudo-terminal %s (linked at %s)", self.slave_path, self.link_path)

    def describe(self) -> dict:
        return {"kind": "pty", "slave_path": self.slave_path, "link": str(self.link_path)}

    def write(self, data: bytes) -> None:
        # Never cut a frame: a full terminal buffer takes part of one, and a reader arriving
        # later would see it truncated (a bad checksum that is the bench's, not the wire's).
        # The rest goes first on the next write; new frames are dropped whole meanwhile.
        if self._rest:
            self._rest = self._rest[self._send(self._rest):]
            if self._rest:
                self.bytes_dropped += len(data)
                return
        sent = self._send(data)
        if 0 < sent < len(data):
            self._rest = data[sent:]
        elif sent == 0:
            self.bytes_dropped += len(data)

    def _send(self, data: bytes) -> int:
        try:
            sent = os.write(self.master_fd, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                raise
            return 0
        self.bytes_tx += sent
        return sent

    def close(self) -> None:
        for fd in (self.master_fd, self._slave_fd):
            os.close(fd)
        if self.link_path.is_symlink():
            self.link_path.unlink()


class UdpWire:
    def __init__(self, host: str, port: int):
        self.address = (host, int(port))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.bytes_tx = self.bytes_dropped = 0
        log.info("sensors as NMEA over UDP to %s:%d", *self.address)

    def describe(self) -> dict:
        return {"kind": "udp", "to": f"{self.address[0]}:{self.address[1]}"}

    def write(self, data: bytes) -> None:
        try:
            self.bytes_tx += self._sock.sendto(data, self.address)
        except OSError:  # nobody listening yet (ECONNREFUSED): a UDP sender goes on
            self.bytes_dropped += len(data)

    def close(self) -> None:
        self._sock.close()


class NmeaSensors:
    """Turns the simulated fix and heading into GGA and HDT sentences on a wire."""

    def __init__(self, wire, frame, decimals: int, with_heading: bool):
        self.wire, self.frame, self.decimals, self.with_heading = wire, frame, int(decimals), with_heading

    def fix(self, utc_s: float, x_n_m: float, y_e_m: float) -> None:
        lat, lon = self.frame.to_global(x_n_m, y_e_m)
        self.wire.write(encode_gga(lat, lon, utc_s=utc_s, decimals=self.decimals))

    def heading(self, psi_rad: float) -> None:
        if self.with_heading:
            self.wire.write(encode_hdt(psi_rad))

    def report(self) -> dict:
        return {**self.wire.describe(), "bytes_tx": self.wire.bytes_tx, "bytes_dropped": self.wire.bytes_dropped}

    def close(self) -> None:
        self.wire.close()


class UbxSensors(NmeaSensors):
    """NAV-PVT (1e-7 deg, the wire's precision; hAcc 10 mm, RTK fixed) and NAV-RELPOSNED."""

    def fix(self, utc_s: float, x_n_m: float, y_e_m: float) -> None:
        from drivers.ubx import encode_nav_pvt

        lat, lon = self.frame.to_global(x_n_m, y_e_m)
        self.wire.write(encode_nav_pvt(lat, lon, itow_ms=int(utc_s * 1000.0) % 604_800_000))

    def heading(self, psi_rad: float) -> None:
        from drivers.ubx import encode_nav_relposned

        if self.with_heading:
            self.wire.write(encode_nav_relposned(psi_rad))


class MocapSensors:
    """A motion-capture system: the true pose as MAVLink ODOMETRY (local NED, which is the daemon's
    local frame), with the configured noise and its 1 cm / 0.3 degree accuracy in the covariance."""

    with_heading = True

    def __init__(self, address: str, system_id: int):
        from autopilot.mavlink.link import mavlink  # MAVLink 2, the dialect the daemon speaks (ODOMETRY is v2)

        host, port = address.rsplit(":", 1)
        self.address, self._to = address, (host, int(port))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink.MAVLink(None, srcSystem=system_id or 42, srcComponent=197)  # VISUAL_INERTIAL_ODOMETRY
        self.sent = self.send_errors = 0
        self._fix: tuple[float, float] | None = None
        log.info("sensors as MAVLink ODOMETRY to %s", address)

    def fix(self, utc_s: float, x_n_m: float, y_e_m: float) -> None:
        self._fix = (x_n_m, y_e_m)  # sent with the next heading: one pose message, as a mocap sends

    def heading(self, psi_rad: float) -> None:
        if self._fix is None:
            return
        x, y = self._fix
        cov = [0.0] * 21
        cov[0] = cov[6] = 0.01 ** 2
        cov[20] = math.radians(0.3) ** 2
        q = [math.cos(psi_rad / 2), 0.0, 0.0, math.sin(psi_rad / 2)]
        nan21 = [math.nan] + [0.0] * 20
        msg = self.mav.odometry_encode(0, 1, 12, x, y, 0.0, q, math.nan, math.nan, math.nan, math.nan, math.nan,
                                       math.nan, cov, nan21, 0, 0, 100)  # frame LOCAL_NED, child BODY_FRD
        try:
            self._sock.sendto(msg.pack(self.mav), self._to)
            self.sent += 1
        except OSError:  # nobody listening yet
            self.send_errors += 1

    def report(self) -> dict:
        return {"kind": "mavlink", "to": self.address, "odometry_sent": self.sent, "send_errors": self.send_errors}

    def close(self) -> None:
        self._sock.close()


def open_sensor_wire(cfg, frame) -> NmeaSensors | None:
    """What gnss.source asks the daemon to read, spoken by the simulator; None for zenoh and
    dronecan (simulator/can_sensors.py speaks that, on the CAN bus)."""
    g = cfg.gnss
    if g.source in ("zenoh", "dronecan"):
        return None
    if g.source == "mavlink":
        return MocapSensors(cfg.simulator.odometry_to, g.mavlink_system_id)
    if g.source == "ubx_serial":
        return UbxSensors(PtyWire(g.device), frame, 7, with_heading=cfg.heading.source == "ubx")
    wire = PtyWire(g.device) if g.source == "nmea_serial" else UdpWire(g.udp_host, g.udp_port)
    return NmeaSensors(wire, frame, cfg.simulator.nmea_decimals, with_heading=cfg.heading.source == "nmea")
