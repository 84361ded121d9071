"""Offline tools: what runs on a bench or a laptop, never on the vessel. The experiment runner
and its scenarios, the demo, the ground-station client it drives, the AIS importer and the
synthetic river. Onboard code never imports this package (import-linter checks it)."""
