"""The simulator's CAN GNSS/compass module: Fix2 and MagneticFieldStrength2 (or ahrs.Solution) on the
thruster bus from their own node ids, beside the emulated ESCs, so that hardware-in-the-loop runs the
daemon's DroneCAN sensor path (drivers/dronecan_sensors.py) on the same frames a real module sends.

The truth is encoded honestly: latitude/longitude at the wire's 1e-8 degrees through the daemon's
origin, an RTK-fixed solution whose diagonal covariance claims the position's real spread (1 cm,
with the configured noise), and a magnetic field (simulator.mag_horizontal_ga / _vertical_ga) that
points to magnetic north given heading.declination_deg, seen from a sensor mounted
heading.mount_yaw_deg off the bow with heading.hard_iron_ga added: what the daemon is configured to
remove. The heading it encodes is the simulated one, the configured noise included.
"""
from __future__ import annotations

import math

from drivers.dronecan_codec import AhrsSolution, Fix2, MagneticFieldStrength2, encode_frames

RTK_STD_M = 0.01            # what the simulated receiver claims beyond the configured noise
VELOCITY_VARIANCE_M2PS2 = 1e-4
SATELLITES = 20
MODE_RTK, SUB_MODE_RTK_FIXED, STATUS_3D_FIX = 2, 1, 3


class CanSensorNodes:
    """Frames of the simulated GNSS receiver (gnss.source = dronecan) and compass or AHRS
    (heading.source = dronecan_mag / dronecan_ahrs); `gnss` / `heading` say which it plays."""

    def __init__(self, cfg, frame):
        self.frame = frame
        self.gnss = cfg.gnss.source == "dronecan"
        self.heading = {"dronecan_mag": "mag", "dronecan_ahrs": "ahrs"}.get(cfg.heading.source)
        self.gnss_node_id, self.heading_node_id = cfg.gnss.can_node_id, cfg.heading.can_node_id
        h = cfg.heading
        self.mag_sensor_id = h.mag_sensor_id
        self.declination_rad, self.mount_yaw_rad = math.radians(h.declination_deg), math.radians(h.mount_yaw_deg)
        self.hard_iron_ga = tuple(h.hard_iron_ga)
        self.horizontal_ga, self.vertical_ga = cfg.simulator.mag_horizontal_ga, cfg.simulator.mag_vertical_ga
        variance_m2 = RTK_STD_M ** 2 + cfg.sensors.position_noise_m ** 2
        self.covariance = (variance_m2, variance_m2, 4.0 * variance_m2, *(VELOCITY_VARIANCE_M2PS2,) * 3)
        self._transfer_ids = {"fix": 0, "heading": 0}
        self.fixes_tx = self.headings_tx = 0

    def _frames(self, kind: str, message, node_id: int) -> list[tuple[int, bytes]]:
        tid = self._transfer_ids[kind]
        self._transfer_ids[kind] = (tid + 1) % 32
        return encode_frames(message, node_id, tid)

    def fix_frames(self, x_n_m: float, y_e_m: float, v_n_mps: float = 0.0, v_e_mps: float = 0.0):
        lat_deg, lon_deg = self.frame.to_global(x_n_m, y_e_m)
        fix = Fix2(latitude_deg_1e8=round(lat_deg * 1e8), longitude_deg_1e8=round(lon_deg * 1e8),
                   status=STATUS_3D_FIX, mode=MODE_RTK, sub_mode=SUB_MODE_RTK_FIXED, sats_used=SATELLITES,
                   ned_velocity_mps=(v_n_mps, v_e_mps, 0.0), covariance=self.covariance, pdop=1.2)
        self.fixes_tx += 1
        return self._frames("fix", fix, self.gnss_node_id)

    def field_ga(self, psi_rad: float) -> tuple[float, float, float]:
        """The field a level magnetometer measures at hull heading psi_rad, offsets included."""
        psi_m = psi_rad + self.mount_yaw_rad - self.declination_rad  # magnetic heading of the sensor's x axis
        return (self.horizontal_ga * math.cos(psi_m) + self.hard_iron_ga[0],
                -self.horizontal_ga * math.sin(psi_m) + self.hard_iron_ga[1],
                self.vertical_ga + self.hard_iron_ga[2])

    def heading_frames(self, psi_rad: float):
        self.headings_tx += 1
        if self.heading == "mag":
            message = MagneticFieldStrength2(self.field_ga(psi_rad), sensor_id=self.mag_sensor_id)
        else:
            half = 0.5 * (psi_rad + self.mount_yaw_rad)
            message = AhrsSolution((0.0, 0.0, math.sin(half), math.cos(half)))
        return self._frames("heading", message, self.heading_node_id)

    def report(self) -> dict:
        return {"kind": "dronecan", "gnss_node_id": self.gnss_node_id if self.gnss else None,
                "heading_node_id": self.heading_node_id if self.heading else None, "fixes_tx": self.fixes_tx,
                "headings_tx": self.headings_tx}


def open_can_sensor_nodes(cfg, frame) -> CanSensorNodes | None:
    nodes = CanSensorNodes(cfg, frame)
    return nodes if nodes.gnss or nodes.heading else None
