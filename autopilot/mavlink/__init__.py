"""The ground-station link over MAVLink 2: link, protocols (mission, parameters, commands),
telemetry, and a small ground-station client (docs/mavlink.md)."""
