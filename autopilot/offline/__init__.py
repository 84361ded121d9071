"""Offline tools: what runs on a bench or a laptop, never on the vessel. The experiment runner
and its scenarios, the demo, the ground-station client it drives, the AIS importer, the
synthetic river, and the flight-log tools (logtools.py). Onboard code never imports this package
(import-linter checks it)."""
