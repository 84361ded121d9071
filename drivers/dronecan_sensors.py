"""DroneCAN GNSS and compass backend: a CAN GNSS/compass module on the thruster bus.

    uavcan.equipment.gnss.Fix2 (1063)                    -> PositionFix   (gnss.source = dronecan)
    uavcan.equipment.ahrs.MagneticFieldStrength2 (1002)  -> HeadingSample (heading.source = dronecan_mag)
    uavcan.equipment.ahrs.Solution (1000)                -> HeadingSample (heading.source = dronecan_ahrs)

The thruster driver's receive thread reassembles the transfers (drivers/dronecan_codec.py) and
hands these three types here (drivers/thruster_driver.py); this module only turns them into
samples for the sensor front end (drivers/sensor_intake.py), as AP_GPS_DroneCAN does for AP_GPS.

Trust no frame, as for the ESCs: a message counts only from the node configured for it
(gnss.can_node_id, heading.can_node_id, and a compass by its sensor_id, heading.mag_sensor_id);
another node's is counted by node and logged once. A message from the right node with a field
that is not finite or not plausible (drivers/can_checks.py) is counted by kind and never becomes a
sample. Counted too: `no_fix` (Fix2 status no fix or time only) and `weak_field` (a horizontal
field too weak to point anywhere, after the hard-iron offsets).

Position: latitude/longitude (1e-8 deg) into the daemon's LocalFrame (which gnss.origin =
first_fix moves to the first fix), the fix type from status/mode/sub_mode, the horizontal
accuracy from the covariance (the worse of the north and east variances; NaN when empty).
Heading from the compass: atan2(-B_y, B_x) of the field less the hard-iron offsets, plus the
declination, less the mounting yaw. There is no tilt compensation: a model boat in a calm tank
floats level to a fraction of a degree. A tilt costs up to about tilt x tan(inclination) of
heading (3.7x in Trondheim), so a vessel that rolls or heels wants an AHRS (dronecan_ahrs) that
fuses its own gyros (docs/sensors.md). Each sample is stamped at
the arrival time of its first frame less gnss.delay_s (positions; headings: none).
"""
from __future__ import annotations

import logging
import math
from collections import Counter

from autopilot.messages import FIX_2D, FIX_3D, FIX_DGPS, FIX_RTK_FIXED, FIX_RTK_FLOAT, HeadingSample, PositionFix
from drivers.can_checks import bad_field, diagonal
from drivers.dronecan_codec import AhrsSolution, Fix2, MagneticFieldStrength2
from drivers.sensor_intake import NO_FIX, NOT_FINITE

log = logging.getLogger("autopilot.sensors")

STATUS_2D_FIX, STATUS_3D_FIX = 2, 3
MODE_SINGLE, MODE_DGPS, MODE_RTK, MODE_PPP = 0, 1, 2, 3
SUB_MODE_RTK_FIXED = 1
# Earth's horizontal field is 0.1-0.4 G away from the magnetic poles; below this the heading is noise.
MIN_HORIZONTAL_GA = 0.02
HEARD_WITHIN_S = 2.0  # `connected` in the counters: a message from our node this recently
KINDS = ("fixes", "positions", "no_fix", "compass", "headings", "weak_field", "solutions", "foreign_fix2",
         "foreign_compass", "other_sensor_id", "foreign_solution")


def fix_type(status: int, mode: int, sub_mode: int) -> int | None:
    """Fix2's status/mode/sub_mode as GPS_FIX_TYPE (autopilot/messages.py); None without a fix.
    PPP counts as DGPS (as ArduPilot has it); an RTK sub-mode other than fixed as float."""
    if status == STATUS_2D_FIX:
        return FIX_2D
    if status != STATUS_3D_FIX:
        return None
    if mode == MODE_RTK:
        return FIX_RTK_FIXED if sub_mode == SUB_MODE_RTK_FIXED else FIX_RTK_FLOAT
    return FIX_DGPS if mode in (MODE_DGPS, MODE_PPP) else FIX_3D


def horizontal_std_m(covariance: tuple[float, ...]) -> float:
    """1-sigma horizontal accuracy from Fix2's 6x6 covariance: the worse of north and east (NaN: none)."""
    variances = diagonal(covariance, 6)
    return math.sqrt(max(variances[0], variances[1])) if variances else math.nan


def mag_heading(field_ga, hard_iron_ga, declination_rad: float, mount_yaw_rad: float) -> tuple[float, float]:
    """(true heading in rad wrapped to (-pi, pi], horizontal field in G) of a level magnetometer
    (x forward, y starboard, z down) whose x axis points mount_yaw_rad clockwise of the bow.
    Level: B_x = H cos(psi_m), B_y = -H sin(psi_m), psi_m the magnetic heading of its x axis."""
    bx, by = field_ga[0] - hard_iron_ga[0], field_ga[1] - hard_iron_ga[1]
    psi = math.atan2(-by, bx) + declination_rad - mount_yaw_rad
    return math.remainder(psi, 2.0 * math.pi), math.hypot(bx, by)


def quaternion_yaw(xyzw) -> float:
    """Yaw (rad, from north towards east) of a body-to-NED quaternion (x, y, z, w)."""
    x, y, z, w = xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class CanSensors:
    """Takes the sensor transfers the thruster driver's receive thread hands over (`take`) and
    offers samples to the intake. Which of position and heading it feeds comes from config."""

    kind = "dronecan"

    def __init__(self, frame, intake, clock, *, gnss_node_id: int | None, heading: str | None,
                 heading_node_id: int = 0, mag_sensor_id: int = 0, declination_rad: float = 0.0,
                 hard_iron_ga=(0.0, 0.0, 0.0), mount_yaw_rad: float = 0.0, mag_std_rad: float = math.nan,
                 delay_s: float = 0.0):
        if heading not in (None, "mag", "ahrs"):
            raise ValueError(f"heading must be None, 'mag' or 'ahrs', got {heading!r}")
        self.frame, self.intake, self.clock = frame, intake, clock
        self.gnss_node_id = gnss_node_id  # None: the position comes from another wire
        self.heading = heading
        self.heading_node_id, self.mag_sensor_id = int(heading_node_id), int(mag_sensor_id)
        self.declination_rad, self.mount_yaw_rad = float(declination_rad), float(mount_yaw_rad)
        self.hard_iron_ga = tuple(float(v) for v in hard_iron_ga)
        self.mag_std_rad, self.delay_s = float(mag_std_rad), float(delay_s)
        self.kinds = Counter(dict.fromkeys(KINDS, 0))
        self.foreign: Counter = Counter()  # "<message> from node <n>" -> count
        self.satellites = -1
        self._heard_s: dict[str, float] = {}  # "position" / "heading" -> when our node was last heard

    def describe(self) -> str:
        parts = []
        if self.gnss_node_id is not None:
            parts.append(f"Fix2 from node {self.gnss_node_id}")
        if self.heading == "mag":
            parts.append(f"MagneticFieldStrength2 from node {self.heading_node_id} sensor {self.mag_sensor_id}")
        elif self.heading == "ahrs":
            parts.append(f"ahrs.Solution from node {self.heading_node_id}")
        return "DroneCAN " + ", ".join(parts)

    # -- the receive thread's side ------------------------------------------------------------
    def take(self, decoded) -> None:
        """One reassembled Fix2, MagneticFieldStrength2 or ahrs.Solution, on the CAN receive thread."""
        message, node = decoded.message, decoded.source_node_id
        if isinstance(message, Fix2):
            if self.gnss_node_id is None:
                return  # a receiver we do not read: nobody's business
            if node != self.gnss_node_id:
                return self._foreign("fix2", node)
            self._believe("position", message, decoded.timestamp_s - self.delay_s, self._position)
        elif isinstance(message, MagneticFieldStrength2):
            if self.heading != "mag":
                return
            if node != self.heading_node_id:
                return self._foreign("compass", node)
            if message.sensor_id != self.mag_sensor_id:
                self.kinds["other_sensor_id"] += 1
                return
            self._believe("heading", message, decoded.timestamp_s, self._compass)
        elif isinstance(message, AhrsSolution):
            if self.heading != "ahrs":
                return
            if node != self.heading_node_id:
                return self._foreign("solution", node)
            self._believe("heading", message, decoded.timestamp_s, self._solution)

    def _foreign(self, kind: str, node: int) -> None:
        key = f"{kind} from node {node}"
        if not self.foreign[key]:
            log.warning("CAN: %s, not the configured node: ignored (counted in sensor_wire)", key)
        self.foreign[key] += 1
        self.kinds[f"foreign_{kind}"] += 1

    def _believe(self, sensor: str, message, t_s: float, decode) -> None:
        self._heard_s[sensor] = self.clock.now_s()
        kind = bad_field(message)
        if kind is not None:
            if not self.kinds[kind]:
                log.warning("CAN: %s sent %s (dropped; counted in sensor_wire)", self.describe(), kind)
            self.kinds[kind] += 1
            if kind.endswith("_not_finite"):
                self.intake.reject(sensor, NOT_FINITE)
            return
        sample = decode(message, t_s)
        if sample is not None:
            self.intake.offer(sensor, sample)

    def _position(self, m: Fix2, t_s: float):
        self.kinds["fixes"] += 1
        self.satellites = m.sats_used
        kind = fix_type(m.status, m.mode, m.sub_mode)
        if kind is None:
            self.kinds["no_fix"] += 1
            self.intake.reject("position", NO_FIX)
            return None
        lat_deg, lon_deg = m.latitude_deg_1e8 / 1e8, m.longitude_deg_1e8 / 1e8
        if kind >= FIX_3D:  # a 2D fix is refused by the intake: not an origin either
            self.frame.first_fix(lat_deg, lon_deg)
        x_n_m, y_e_m = self.frame.to_local(lat_deg, lon_deg)
        self.kinds["positions"] += 1
        return PositionFix(t_s, x_n_m, y_e_m, std_m=horizontal_std_m(m.covariance), fix_type=kind,
                           satellites=m.sats_used)

    def _compass(self, m: MagneticFieldStrength2, t_s: float):
        self.kinds["compass"] += 1
        psi_rad, horizontal_ga = mag_heading(m.magnetic_field_ga, self.hard_iron_ga, self.declination_rad,
                                             self.mount_yaw_rad)
        if horizontal_ga < MIN_HORIZONTAL_GA:
            self.kinds["weak_field"] += 1
            return None
        self.kinds["headings"] += 1
        return HeadingSample(t_s, psi_rad, std_rad=self.mag_std_rad)

    def _solution(self, m: AhrsSolution, t_s: float):
        self.kinds["solutions"] += 1
        variances = diagonal(m.orientation_covariance, 3)
        std_rad = math.sqrt(variances[2]) if variances and variances[2] > 0.0 else math.nan
        self.kinds["headings"] += 1
        psi_rad = math.remainder(quaternion_yaw(m.orientation_xyzw) - self.mount_yaw_rad, 2.0 * math.pi)
        return HeadingSample(t_s, psi_rad, std_rad=std_rad)

    # -- the daemon's side ----------------------------------------------------------------------
    def counters(self) -> dict:
        """As a byte source's (drivers/byte_sources.py): what it is, whether it hears its nodes, the counts."""
        now_s = self.clock.now_s()
        heard = [now_s - t <= HEARD_WITHIN_S for t in dict(self._heard_s).values()]
        return {"source": self.describe(), "connected": bool(heard) and all(heard),
                **{k: v for k, v in dict(self.kinds).items() if v},
                **({"foreign": dict(self.foreign)} if self.foreign else {})}

    def start(self) -> None:
        """Nothing to start: the thruster driver's receive thread reads the bus."""

    def close(self) -> None:
        """Nothing to close: the bus is the thruster driver's."""


def open_can_sensors(cfg, frame, intake, clock) -> CanSensors | None:
    """The DroneCAN backend for whichever of gnss.source and heading.source are on the CAN bus."""
    g, h = cfg.gnss, cfg.heading
    heading = {"dronecan_mag": "mag", "dronecan_ahrs": "ahrs"}.get(h.source)
    if g.source != "dronecan" and heading is None:
        return None
    return CanSensors(frame, intake, clock, gnss_node_id=g.can_node_id if g.source == "dronecan" else None,
                      heading=heading, heading_node_id=h.can_node_id, mag_sensor_id=h.mag_sensor_id,
                      declination_rad=math.radians(h.declination_deg), hard_iron_ga=h.hard_iron_ga,
                      mount_yaw_rad=math.radians(h.mount_yaw_deg), mag_std_rad=h.mag_std_rad, delay_s=g.delay_s)
