"""MAVLink as a sensor wire: motion capture in a test tank, a companion computer, a GPS on another
system (gnss.source / heading.source = mavlink).

    ODOMETRY                  local NED pose and quaternion, pose covariance, quality
    VISION_POSITION_ESTIMATE  local NED position and Euler angles, covariance
    ATT_POS_MOCAP             quaternion and local NED position, covariance
    GPS_INPUT                 latitude/longitude, fix type, accuracy, satellites, optional yaw

Local NED is this autopilot's own local frame (x north, y east), so positions are taken as they
are; GPS_INPUT's lat/lon go through the daemon's LocalFrame. A covariance's first element NaN
means "unknown" (the accuracy is then NaN: the configured noise). Counted by kind and dropped:
`wrong_frame` (ODOMETRY in another frame than LOCAL_NED), `not_finite`, `out_of_range` (a
latitude beyond 90 degrees, a negative variance), `no_fix` (GPS_INPUT below a 3D fix, ODOMETRY
quality -1). Stamped at arrival less the configured delay: the sender's own time stamps are on
its clock, not ours. Pure: messages in, samples out.
"""
from __future__ import annotations

import math
from collections import Counter

from autopilot.messages import FIX_3D, HeadingSample, PositionFix

MESSAGES = frozenset({"ODOMETRY", "VISION_POSITION_ESTIMATE", "ATT_POS_MOCAP", "GPS_INPUT"})
MAV_FRAME_LOCAL_NED = 1
KINDS = ("messages", "positions", "headings", "wrong_frame", "not_finite", "out_of_range", "no_fix")
# Upper triangle of a 6x6 (x, y, z, roll, pitch, yaw) covariance, row-major: where x, y and yaw sit.
COV_X, COV_Y, COV_YAW = 0, 6, 20


def _yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _std(covariance, index: int) -> float:
    """The standard deviation at `index`, NaN when the covariance is unknown (first element NaN)."""
    if covariance is None or len(covariance) <= index or math.isnan(covariance[0]):
        return math.nan
    var = float(covariance[index])
    if var == 0.0:  # senders fill unused covariances with zeros: it claims nothing
        return math.nan
    return math.sqrt(var) if var > 0.0 else -1.0  # -1: out of range, refused by the caller


class ExternalNavDecoder:
    def __init__(self, frame, *, delay_s: float = 0.0):
        self.frame, self.delay_s = frame, float(delay_s)
        self.counters = Counter(dict.fromkeys(KINDS, 0))

    def decode(self, msg, arrival_s: float) -> list[tuple[str, object]]:
        name = msg.get_type()
        if name not in MESSAGES:
            return []
        self.counters["messages"] += 1
        t_s = arrival_s - self.delay_s
        return getattr(self, "_" + name.lower())(msg, t_s)

    # -- per message -------------------------------------------------------------------------------
    def _local(self, t_s, x, y, yaw, covariance) -> list:
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            self.counters["not_finite"] += 1
            return []
        std_x, std_y, std_yaw = (_std(covariance, i) for i in (COV_X, COV_Y, COV_YAW))
        std_xy = max(std_x, std_y) if not (math.isnan(std_x) or math.isnan(std_y)) else math.nan
        if std_x < 0.0 or std_y < 0.0 or std_yaw < 0.0:
            self.counters["out_of_range"] += 1
            return []
        self.counters["positions"] += 1
        self.counters["headings"] += 1
        return [("position", PositionFix(t_s, float(x), float(y), std_m=std_xy, fix_type=FIX_3D)),
                ("heading", HeadingSample(t_s, math.remainder(float(yaw), 2.0 * math.pi), std_rad=std_yaw))]

    def _odometry(self, msg, t_s: float) -> list:
        if msg.frame_id != MAV_FRAME_LOCAL_NED:
            self.counters["wrong_frame"] += 1
            return []
        if getattr(msg, "quality", 0) == -1:  # the sender says its estimate has failed
            self.counters["no_fix"] += 1
            return []
        w, qx, qy, qz = msg.q
        if not all(math.isfinite(v) for v in (w, qx, qy, qz)):
            self.counters["not_finite"] += 1
            return []
        return self._local(t_s, msg.x, msg.y, _yaw_from_quaternion(w, qx, qy, qz), msg.pose_covariance)

    def _vision_position_estimate(self, msg, t_s: float) -> list:
        return self._local(t_s, msg.x, msg.y, msg.yaw, getattr(msg, "covariance", None))

    def _att_pos_mocap(self, msg, t_s: float) -> list:
        w, qx, qy, qz = msg.q
        if not all(math.isfinite(v) for v in (w, qx, qy, qz)):
            self.counters["not_finite"] += 1
            return []
        return self._local(t_s, msg.x, msg.y, _yaw_from_quaternion(w, qx, qy, qz), getattr(msg, "covariance", None))

    def _gps_input(self, msg, t_s: float) -> list:
        if msg.fix_type < FIX_3D:
            self.counters["no_fix"] += 1
            return []
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            self.counters["out_of_range"] += 1
            return []
        h_acc = float(msg.horiz_accuracy)
        std_m = h_acc if math.isfinite(h_acc) and h_acc > 0.0 else math.nan
        self.frame.first_fix(lat, lon)
        x_n_m, y_e_m = self.frame.to_local(lat, lon)
        satellites = msg.satellites_visible if msg.satellites_visible != 255 else -1
        self.counters["positions"] += 1
        out = [("position", PositionFix(t_s, x_n_m, y_e_m, std_m=std_m, fix_type=int(msg.fix_type),
                                        satellites=satellites))]
        yaw_cdeg = getattr(msg, "yaw", 0)
        if yaw_cdeg:  # 0: no yaw; 36000: north
            self.counters["headings"] += 1
            out.append(("heading", HeadingSample(t_s, math.remainder(math.radians(yaw_cdeg / 100.0), 2.0 * math.pi))))
        return out




class ExternalNavSource:
    """The ground link's side: which sender counts, and the decoded samples into the sensor front
    end (drivers/sensor_intake.py). With signing on, only signed messages count: a position is as
    much a command to the vessel as a waypoint is."""

    def __init__(self, decoder: ExternalNavDecoder, intake, sensors: tuple[str, ...], *, system_id: int = 0,
                 signing: bool = False):
        self.decoder, self.intake, self.sensors = decoder, intake, tuple(sensors)
        self.system_id, self.signing = int(system_id), bool(signing)
        self.refused = Counter()

    def on_message(self, msg, signed: bool, now_s: float) -> None:
        if self.signing and not signed:
            self.refused["unsigned (signing on)"] += 1
            return
        if self.system_id and msg.get_srcSystem() != self.system_id:
            self.refused["another system"] += 1
            return
        for sensor, sample in self.decoder.decode(msg, now_s):
            if sensor in self.sensors:
                self.intake.offer(sensor, sample)

    def counters(self) -> dict:
        return {"source": "mavlink", **{k: v for k, v in self.decoder.counters.items() if v},
                **{f"refused: {k}": v for k, v in self.refused.items()}}
