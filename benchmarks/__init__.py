"""Benchmarks for every hot path of the autopilot: `python -m benchmarks [--quick] [--json FILE]`.

One module per group of figures (controller, tick, experiments, can_load, hil, memory,
mavlink), each with `run(ctx) -> list[Figure]`; __main__ runs them in order, prints a table and
writes the JSON. docs/benchmarks.md says what each figure means and how it is measured.
"""
