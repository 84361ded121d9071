"""The daemon's state and counters, serialised in one place.

Telemetry (`publish_telemetry`), the MAVLink snapshot (`publish_snapshot`) and the exit report
(`report()`) all take what they say about the vehicle from here, so a counter is named, counted
and converted once:

    vehicle(d)            state, armed, mode, guidance, mission progress, warnings, capacity
    counters(d, now_s)    sensor samples, CAN frames, untrusted ESC and battery nodes, the
                          estimator's gates, the battery, commands sent, capacity episodes,
                          the ground link's counters (JSON: telemetry and the report)
    readings(d, now_s)    the same sources as typed readings for the ground-station link
                          (ESCs, GNSS, the estimator's test ratios, the loop's load, the battery,
                          the geofence)
"""
from __future__ import annotations

from autopilot import vehicle as v
from drivers.can_bus import kernel_drops


def vehicle(d) -> dict:
    c, nav = d.commander, d.navigator
    return {"state": c.state, "armed": c.armed, "mode": c.mode.name, "guidance": d.guidance_name,
            "guidance_t0_s": d.guidance_t0_s, "mission_seq": nav.mission_seq, "mission_items": len(nav.mission),
            "mission_finished": nav.mission_finished, "warnings": sorted(c.warnings),
            "beyond_capacity": c.capacity_since_s is not None}


def counters(d, now_s: float) -> dict:
    drv, c, b = d.driver, d.commander, d._battery
    return {
        "sensor_samples_rx": d.intake.samples_received, "sensor_samples_malformed": d.ports.malformed,
        "sensor_samples_rejected": d.intake.rejected_by_kind(),
        "sensor_wire": wire_counters(d), "can_sensors": None if d.can_sensors is None else d.can_sensors.counters(),
        "estimator": None if d.pipeline is None else d.pipeline.estimator.summary(now_s),
        "can_frames_tx": drv.frames_tx, "can_frames_rx": drv.frames_rx, "can_bad_frames": drv.bad_frames,
        "can_bad_frame_kinds": drv.bad_frame_kinds(), "can_send_errors": drv.send_errors,
        "can_rx_kernel_drops": kernel_drops(drv.bus),
        # per node (a copy: the receive thread adds nodes)
        "esc_foreign_status": {str(node): n for node, n in dict(drv.foreign_esc_status).items()},
        "battery_foreign_info": {str(node): n for node, n in dict(drv.foreign_battery_info).items()},
        "battery_v": None if b is None else b.voltage_v, "battery_a": None if b is None else b.current_a,
        "battery_source": None if b is None else b.source, "battery_failsafe": c.battery_failsafe.triggered,
        "commands_sent": d.commands_sent,
        "beyond_capacity_ticks": c.beyond_capacity_ticks, "beyond_capacity_episodes": c.capacity_episodes,
        "heading_recoveries": c.heading_recoveries, "fence_breaches": c.fence.breaches,
        "mavlink": None if d.ground is None else d.ground.counters(),
    }


def wire_counters(d) -> dict | None:
    """The position's wire: a serial or UDP source, the CAN receiver, or the ground link's
    external navigation (None: Zenoh)."""
    if d.wire is not None:
        return d.wire.counters()
    if d.cfg.gnss.source == "dronecan":
        return d.can_sensors.counters()
    nav = d.ground.external_nav if d.ground is not None else None
    return None if nav is None else nav.counters()


def readings(d, now_s: float) -> dict:
    """VehicleSnapshot's readings: escs, gnss, estimator, loop_load, battery, fence."""
    escs = []
    for mailbox in d.driver.esc_status:
        status, t_s = mailbox.get()
        escs.append(None if status is None else v.EscReading(
            status.rpm, status.voltage_v, status.current_a, status.temperature_k, now_s - t_s))
    fix, received_s = d.mailboxes["position"].get()
    gnss = None if fix is None else v.GnssReading(now_s - received_s, fix.x_n_m, fix.y_e_m, fix.fix_type,
                                                   fix.satellites, fix.std_m)
    estimator = None
    if d.pipeline is not None:
        est = d.pipeline.estimator
        health = est.health(now_s, d.estimate_timeout_s)
        estimator = v.EstimatorReading(health.ok, est.position.test_ratio, est.heading.test_ratio,
                                       health.position_glitch, health.heading_glitch)
    stats = d.loop.stats if d.loop else None
    load = stats.work_total_s / stats.ticks / d.dt_s if stats and stats.ticks else 0.0
    f = d.commander.fence
    fence = v.FenceReading(f.enabled, f.defined, bool(f.breached), f.breaches, f.breach_t_s)
    return {"escs": tuple(escs), "gnss": gnss, "estimator": estimator, "loop_load": load, "battery": d._battery,
            "fence": fence}
