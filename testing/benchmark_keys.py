"""The figures every benchmark run must report (a null with a note when a group fails), and the
group that measures each: shared by `python -m benchmarks` and its smoke test."""

REQUIRED_KEYS = (
    "controller_step_us_median", "controller_step_us_p99", "estimator_update_us_median", "tick_us_median",
    "circle_realtime_factor", "river_wall_s", "hil_100hz_lateness_p99_ms", "hil_100hz_overrun_fraction",
    "hil_200hz_lateness_p99_ms", "sensor_to_command_ms_p99", "mission_upload_500_s", "can_bus_load_fraction",
    "daemon_rss_mb_start", "daemon_rss_mb_10min",
    "noflood_lateness_p99_ms", "flood_lateness_p99_ms", "noflood_gcs_rtt_p95_ms", "flood_gcs_rtt_p95_ms",
    "fleet_100hz_vessels_carried", "fleet_router_alone_vessels",
)
KEY_GROUP = {"controller_step": "controller", "estimator": "controller", "tick": "tick", "circle": "experiments",
             "river": "experiments", "hil": "hil", "sensor_to_command": "hil", "mission": "mavlink",
             "can": "can_load", "daemon_rss": "memory", "flood": "flood", "noflood": "flood", "fleet": "fleet"}
