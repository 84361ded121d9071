"""`python -m benchmarks [--quick | --smoke] [--json FILE] [--only GROUP,...]`

Runs the benchmark groups in order, prints one table of figures (and the growth tables), and
writes every figure to the JSON file as a flat `key: value` map, with units, methods, notes,
the tables and the machine beside it. A figure that could not be measured is null with its
reason in `notes`. Run from the repository root (the HIL groups use testing/hil_support.py).
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time
import traceback
from pathlib import Path

from autopilot.common.files import write_json
from testing.benchmark_keys import KEY_GROUP, REQUIRED_KEYS
from benchmarks.common import ROOT, Context, machine

# In run order: cheap and CPU-bound first, the long real-time runs last.
GROUPS = ("controller", "tick", "experiments", "can_load", "hil", "memory", "mavlink", "flood", "fleet")
# The keys the issue asks for; every run writes each of them (null, with a note, if not measured).
def _group_of(key: str) -> str:
    return next(g for prefix, g in KEY_GROUP.items() if key.startswith(prefix))


def _format_value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, int):
        return str(value)
    if value == 0 or 0.01 <= abs(value) < 1e5:
        return f"{value:.4g}" if abs(value) < 1 else f"{value:.1f}" if abs(value) >= 100 else f"{value:.3g}"
    return f"{value:.3e}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="shortened runs (a few minutes); the output says which")
    mode.add_argument("--smoke", action="store_true", help="every run cut to seconds, for the test suite")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--only", help=f"comma-separated groups to run (of {', '.join(GROUPS)})")
    parser.add_argument("--work-dir", type=Path, default=ROOT / "out" / "bench",
                        help="logs and reports of the processes the HIL groups start")
    args = parser.parse_args(argv)
    selected = GROUPS if not args.only else tuple(g.strip() for g in args.only.split(",") if g.strip())
    unknown = [g for g in selected if g not in GROUPS]
    if unknown:
        parser.error(f"unknown group(s) {', '.join(unknown)}; choose from {', '.join(GROUPS)}")
    ctx = Context("smoke" if args.smoke else "quick" if args.quick else "full", args.work_dir,
                  log=lambda line: print(line, flush=True))
    info = machine()
    print(f"benchmarks, {ctx.mode} mode, on {info['nproc']} x {info['cpu']}, Python {info['python']}, "
          f"numpy {info['numpy']}; load average {info['load_average_at_start']}", flush=True)

    figures, notes, errors, timings = [], {}, {}, {}
    for name in selected:
        print(f"[{name}] ...", flush=True)
        started = time.monotonic()
        try:
            group = importlib.import_module(f"benchmarks.{name}")
            figures += group.run(ctx)
        except Exception as exc:  # one broken group must not lose the others' figures
            errors[name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
        timings[name] = time.monotonic() - started
        print(f"[{name}] {timings[name]:.1f} s", flush=True)

    values = {f.key: f.value for f in figures}
    for f in figures:
        if f.note:
            notes[f.key] = f.note
    for key in REQUIRED_KEYS:
        if key not in values:
            values[key] = None
            group = _group_of(key)
            notes[key] = (f"group {group} failed: {errors[group]}" if group in errors
                          else f"group {group} not run (--only)")

    width = max(len(k) for k in values)
    print(f"\n{'figure':<{width}}  {'value':>10}  unit      how")
    for f in figures:
        print(f"{f.key:<{width}}  {_format_value(f.value):>10}  {f.unit:<8}  {f.how}"
              + (f"  [{f.note}]" if f.note else ""))
    for key in REQUIRED_KEYS:
        if key not in {f.key for f in figures}:
            print(f"{key:<{width}}  {'null':>10}  {'':<8}  [{notes[key]}]")
    for module in ("experiments", "can_load", "fleet"):
        if module in selected and module not in errors:
            for line in importlib.import_module(f"benchmarks.{module}").format_tables(ctx.tables):
                print(line)

    if args.json:
        payload = {**values, "mode": ctx.mode, "machine": info, "notes": notes, "errors": errors,
                   "group_wall_s": timings,
                   "figures": {f.key: {"unit": f.unit, "how": f.how, "note": f.note} for f in figures},
                   "tables": ctx.tables, "command": "python -m benchmarks " + " ".join(argv if argv is not None
                                                                                       else sys.argv[1:])}
        write_json(args.json, payload)
        print(f"\njson: {args.json}")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
