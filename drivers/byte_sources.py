"""Byte wires for the sensor backends: a serial port (pyserial) or a UDP port, read on a thread.

Each read goes through a decoder (drivers/nmea.py, drivers/ubx.py) whose samples are offered to
the sensor front end (drivers/sensor_intake.py). A serial receiver that is unplugged (EOF,
ENODEV) or a port that cannot be opened is not fatal: the source says so once, marks its
sensors' newest sample as "receiver disconnected" (so the stale-sensor fault names the cause),
and keeps trying to reopen it every `reopen_s`, going on where it left off.
"""
from __future__ import annotations

import logging
import socket
import threading

from drivers.sensor_intake import DISCONNECTED

log = logging.getLogger("autopilot.sensors")

READ_BYTES = 4096


class ByteSource:
    """Reads one wire on its own thread; subclasses open it and read a chunk."""

    kind = "bytes"

    def __init__(self, decoder, intake, clock, sensors: tuple[str, ...], *, reopen_s: float = 1.0):
        self.decoder, self.intake, self.clock = decoder, intake, clock
        self.sensors = tuple(sensors)  # which of the decoder's samples this source feeds
        self.reopen_s = float(reopen_s)
        self.connected = False
        self.bytes_rx = 0
        self.disconnects = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the wire (subclasses) ------------------------------------------------------------------
    def _open(self) -> None:
        raise NotImplementedError

    def _read(self) -> bytes:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    # -- the thread --------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"{self.kind}-rx", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.connected and not self._connect():
                self._stop.wait(self.reopen_s)
                continue
            try:
                data = self._read()
            except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
                self._lost(exc)
                continue
            if data:
                self.bytes_rx += len(data)
                self.on_bytes(data)

    def on_bytes(self, data: bytes) -> None:
        for sensor, sample in self.decoder.feed(data, self.clock.now_s()):
            if sensor in self.sensors:
                self.intake.offer(sensor, sample)

    def _connect(self) -> bool:
        try:
            self._open()
        except (OSError, ValueError) as exc:
            if self.last_error != str(exc):
                log.warning("%s: cannot open: %s (retrying every %g s)", self.describe(), exc, self.reopen_s)
            self.last_error = str(exc)
            self._mark_disconnected()
            return False
        self.connected = True
        log.info("%s: open", self.describe())
        return True

    def _lost(self, exc) -> None:
        self.disconnects += 1
        self.last_error = str(exc)
        log.error("%s: lost (%s): reopening", self.describe(), exc)
        self.connected = False
        self._mark_disconnected()
        try:
            self._close()
        except (OSError, ValueError):
            pass

    def _mark_disconnected(self) -> None:
        for sensor in self.sensors:
            self.intake.reject(sensor, DISCONNECTED)

    def counters(self) -> dict:
        return {"source": self.describe(), "connected": self.connected, "bytes_rx": self.bytes_rx,
                "disconnects": self.disconnects, **{k: v for k, v in self.decoder.counters.items() if v}}

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.connected:
            try:
                self._close()
            except (OSError, ValueError):
                pass
            self.connected = False


class SerialSource(ByteSource):
    kind = "serial"

    def __init__(self, device: str, baud_bps: int, decoder, intake, clock, sensors, **kwargs):
        super().__init__(decoder, intake, clock, sensors, **kwargs)
        self.device, self.baud_bps = device, int(baud_bps)
        self._port = None

    def describe(self) -> str:
        return f"serial {self.device} at {self.baud_bps} bit/s"

    def _open(self) -> None:
        import serial  # pyserial; imported only where a serial sensor is configured

        self._port = serial.Serial(self.device, self.baud_bps, timeout=0.05)
        self._port.reset_input_buffer()  # what queued while nobody read is old: it would look fresh

    def _read(self) -> bytes:
        # pyserial raises SerialException ("returned no data") when the device has gone (EOF).
        return self._port.read(self._port.in_waiting or 1)

    def _close(self) -> None:
        if self._port is not None:
            self._port.close()


class UdpSource(ByteSource):
    """NMEA over UDP (10110 is the marine convention): one datagram, one or more sentences."""

    kind = "udp"

    def __init__(self, host: str, port: int, decoder, intake, clock, sensors, **kwargs):
        super().__init__(decoder, intake, clock, sensors, **kwargs)
        self.host, self.port = host, int(port)
        self._sock: socket.socket | None = None

    def describe(self) -> str:
        return f"udp {self.host}:{self.port}"

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, self.port))
        sock.settimeout(0.05)
        self._sock = sock

    def _read(self) -> bytes:
        try:
            return self._sock.recv(65535)
        except socket.timeout:
            return b""

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
