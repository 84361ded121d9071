"""`simulator`: the plant on its own.

    simulator run [--config FILE] [--set K=V]      the plant in real time, for hardware-in-the-loop
    simulator trial --n 20,20,0,0 --duration 60     open-loop speed trial at fixed shaft speeds

A speed trial is how one checks a hull model against a tank test: hold the shaft speeds, let
the vessel settle, read off speed, drift and turn rate.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from autopilot.config import ConfigError, load_config


def _speeds(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated shaft speeds in rev/s, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"shaft speeds must be finite, got {text!r}")
    return values


def _trial(args) -> int:
    from simulator.plant import Plant

    cfg = load_config(args.config, overrides=args.overrides)
    count = len(cfg.thrusters.names)
    if len(args.n) != count:
        print(f"error: --n needs {count} shaft speeds ({', '.join(cfg.thrusters.names)}), got {len(args.n)}",
              file=sys.stderr)
        return 2
    plant = Plant(cfg)
    plant.command(args.n)
    dt_s = 0.01
    for _ in range(int(round(args.duration / dt_s))):
        plant.step(dt_s)
    x, y, psi, u, v, r = plant.state
    thrust = ", ".join(f"{name} {f:+.3f} N" for name, f in zip(cfg.thrusters.names, plant.thrust_n()))
    print(f"after {args.duration:g} s at n = {args.n} rev/s:")
    print(f"  surge u = {u:+.4f} m/s, sway v = {v:+.4f} m/s, yaw rate r = {r:+.5f} rad/s")
    print(f"  position x = {x:+.3f} m north, y = {y:+.3f} m east, heading {math.degrees(psi):+.1f} deg")
    print(f"  thrust: {thrust}")
    return 0


def _run(args) -> int:
    from autopilot.runtime.process import run_service
    from simulator.hil import Simulator

    return run_service(args, Simulator)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="simulator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="the plant in real time: sensors on Zenoh, emulated DroneCAN ESCs on CAN")
    run.add_argument("--duration", type=float, help="stop after this many seconds (default: until signalled)")
    run.add_argument("--report", type=Path, help="write loop and bus statistics as JSON here on exit")
    run.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    run.add_argument("--config", type=Path, help="vessel config file (TOML)")
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    run.set_defaults(handler=_run)
    trial = commands.add_parser("trial", help="open-loop speed trial at fixed shaft speeds")
    trial.add_argument("--n", type=_speeds, required=True, help="shaft speeds, rev/s, one per thruster")
    trial.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    trial.add_argument("--config", type=Path, help="vessel config file (TOML)")
    trial.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    trial.set_defaults(handler=_trial)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        print("error: --duration must be a positive number of seconds", file=sys.stderr)
        return 2
    try:
        return args.handler(args)
    except (ConfigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
