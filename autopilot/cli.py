"""`autopilot`: the command line. Sub-commands parse arguments and call into the library."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from autopilot.config import ConfigError, load_config, to_toml, with_values
from autopilot.common.files import write_json

CONTROLLER_CHOICES = ("adaptive", "robust", "pid")


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="vessel config file (TOML); defaults: configs/cybership2.toml")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set controller.k=250 (repeatable)")


class _ProgressBar:
    """A one-line bar on stderr, drawn only on a terminal."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled, self._last = label, enabled and sys.stderr.isatty(), -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        percent = int(fraction * 100)
        if percent == self._last:
            return
        self._last = percent
        filled = percent * 30 // 100
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {percent:3d}%")
        if percent >= 100:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _format_summary(name: str, controller: str, summary: dict) -> str:
    if summary["diverged"]:
        return f"{name} ({controller}): DIVERGED at t = {summary['diverged_at_s']:.2f} s"
    settling = summary["settling_time_s"]
    return (
        f"{name} ({controller}): steady mean error {summary['rse_steady_mean_m']:.4f} m, "
        f"steady max {summary['rse_steady_max_m']:.4f} m, max {summary['rse_max_m']:.3f} m, "
        f"settled {'never' if settling is None else f'{settling:.1f} s'}, "
        f"|n| max {summary['shaft_speed_abs_max_rps']:.1f} rps, chatter {summary['shaft_accel_mean_rps2']:.2f} rps/s; "
        f"{summary['duration_s']:.0f} s simulated in {summary['wall_time_s']:.1f} s "
        f"({summary['realtime_factor']:.0f}x real time)"
    )


def _run_experiment(args) -> int:
    from autopilot.estimation.registry import estimator_for
    from autopilot.offline.experiments.runner import run_closed_loop
    from autopilot.offline.experiments.scenarios import EXPERIMENTS, K_SWEEP_VALUES

    if args.name == "robustness":
        return _run_robustness(args)
    sweep = args.name == "k-sweep"
    experiment = EXPERIMENTS["circle" if sweep else args.name]
    overrides = list(args.overrides) + ([f"controller.type={args.controller}"] if args.controller else [])
    # The k-sweep is of the paper's gain k (Fig. 6): the paper-faithful controller unless asked.
    presets = {**experiment.presets, **({"controller.type": "adaptive"} if sweep else {})}
    cfg = load_config(args.config, overrides=overrides, presets=presets)
    setup = experiment.build(args.duration, args.track)
    controller = cfg.controller.type
    header = {"experiment": args.name, "controller": controller, "estimator": estimator_for(cfg),
              "duration_s": setup.duration_s,
              "control_period_s": 1.0 / cfg.loop.rate_hz}

    def run(run_cfg, label):
        guidance = experiment.build(args.duration, args.track).guidance  # fresh guidance per run
        bar = _ProgressBar(label, enabled=not args.quiet and setup.duration_s >= 600)
        return run_closed_loop(run_cfg, guidance, setup.eta0, setup.duration_s, progress=bar)

    if sweep:
        runs = []
        for k in K_SWEEP_VALUES:
            result = run(with_values(cfg, {"controller.k": k}, source="k-sweep"), f"k = {k:g}")
            print(_format_summary(f"k-sweep k={k:g}", controller, result.summary))
            runs.append({"k": k, "experiment": "circle", "controller": controller, **result.summary})
        means = [r["rse_steady_mean_m"] for r in runs]
        payload = {**header, "k_values": list(K_SWEEP_VALUES), "runs": runs,
                   "error_falls_with_k": all(a > b for a, b in zip(means, means[1:]))}
        if args.plot:
            from autopilot.offline.experiments.plots import plot_k_sweep

            plot_k_sweep(runs, args.plot, f"Effect of k on the circle ({controller})")
    else:
        result = run(cfg, args.name)
        print(_format_summary(args.name, controller, result.summary))
        payload = {**header, **result.summary}
        if args.plot:
            from autopilot.offline.experiments.plots import plot_run

            plot_run(result.recording, args.plot, f"{experiment.description} ({controller})", cfg.thrusters.names)
    if args.json:
        write_json(args.json, payload)
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def _run_daemon(args) -> int:
    from autopilot.runtime.daemon import Daemon
    from autopilot.runtime.process import run_service

    return run_service(args, lambda cfg: Daemon(cfg, guidance=args.guidance))


def _run_router(args) -> int:
    from autopilot.fleet.router import Router
    from autopilot.runtime.process import run_service

    return run_service(args, Router)


def _fleet(args) -> int:
    if args.action == "acl":
        from autopilot.fleet.acl import acl_text

        if not args.vessel:
            print("error: fleet acl needs at least one --vessel ID", file=sys.stderr)
            return 2
        text = acl_text(args.vessel, args.shore_user)
        if args.out:
            Path(args.out).write_text(text)
            print(f"access control for {', '.join(args.vessel)} and shore user {args.shore_user!r}: {args.out}")
        else:
            sys.stdout.write(text)
        return 0
    if args.action == "status":
        from autopilot.offline.fleet_status import run_status

        return run_status(load_config(args.config, overrides=args.overrides), once=args.once, period_s=args.period)
    from autopilot.offline.fleet import run_fleet

    return run_fleet(args.vessels, args.duration or 60.0, args.out or Path("out/fleet"), args.config, args.overrides,
                     gcs_port=args.gcs_port)


def _run_demo(args) -> int:
    from autopilot.offline.demo import run_demo

    return run_demo(args.duration or 120.0, args.out, args.config, args.overrides, sensors=args.sensors)


def _run_robustness(args) -> int:
    from autopilot.offline.experiments.robustness import (BASELINE, grid_table, plot_grids, plot_heatmap, run_grids,
                                                  run_sweep, table)

    baseline = args.config or BASELINE
    load_config(baseline, overrides=args.overrides)  # fail fast on a bad config, before the pool starts
    duration_s = args.duration or 200.0
    runs = run_sweep(duration_s, baseline, args.overrides)
    print(f"circle, {duration_s:g} s, one departure at a time from {baseline}: steady mean position error")
    print(table(runs))
    grid_runs = run_grids(duration_s, baseline, args.overrides)
    print(f"\ncircle, {duration_s:g} s, two departures at once from {baseline}:")
    print(grid_table(grid_runs))
    if args.json:
        write_json(args.json, {"experiment": "robustness", "baseline": str(baseline), "duration_s": duration_s,
                               "runs": runs, "grid_runs": grid_runs})
    if args.plot:
        plot_heatmap(runs, args.plot, f"Robustness on the circle ({duration_s:g} s, from {Path(baseline).name})")
        grid_plot = args.plot.with_name(args.plot.stem + "_grid" + args.plot.suffix)
        plot_grids(grid_runs, grid_plot, f"Two departures at once, circle ({duration_s:g} s, from {Path(baseline).name})")
        print(f"plot: {args.plot}, {grid_plot}")
    return 0


def _mission(args) -> int:
    from autopilot.offline.gcs_client import ClientError, GroundClient
    from autopilot.mavlink.link import load_signing_key
    from autopilot.mission import wpl

    key = load_signing_key(str(args.signing_key)) if args.signing_key else None
    items = wpl.read(args.file) if args.mission_command == "upload" else None
    with GroundClient(args.url, signing_key=key) as client:
        try:
            system, component = client.wait_vehicle(args.timeout)
            if args.mission_command == "upload":
                client.upload(items)
                print(f"uploaded {len(items)} items from {args.file} to system {system} on {args.url}")
                if args.start:
                    from autopilot.modes import Mode

                    client.arm_when_ready(args.timeout)
                    client.set_mode(Mode.AUTO)
                    print("armed; AUTO: the mission is running")
            else:
                items = client.download()
                wpl.write(args.file, items)
                print(f"downloaded {len(items)} items from system {system} on {args.url} to {args.file}")
        except ClientError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    return 0


def _log(args) -> int:
    from autopilot.offline import logtools

    if args.log_command == "list":
        from autopilot.flightlog.recorder import log_folder

        print(logtools.list_logs(args.dir or log_folder(load_config(args.config, overrides=args.overrides))))
        return 0
    try:
        log = logtools.load(args.file)
    except logtools.CorruptLog as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.log_command == "summary":
        s = logtools.summary(log)
        print(logtools.format_summary(s))
        if args.json:
            write_json(args.json, s)
    elif args.log_command == "plot":
        for path in logtools.plot(log, args.out):
            print(f"plot: {path}")
    else:
        paths = logtools.export_csv(log, args.csv)
        print(f"{len(paths)} CSV files in {args.csv}: {', '.join(p.name for p in paths)}")
    return 0


def _replay(args) -> int:
    from autopilot.offline import logtools
    from autopilot.offline.replay import ReplayError, format_result, replay

    try:
        result = replay(args.file, args.config, args.overrides, args.plot)
    except (logtools.CorruptLog, ReplayError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_result(result))
    if args.json:
        write_json(args.json, result)
    return 0


def _soak(args) -> int:
    from autopilot.offline.soak import part_path, parts_done, run_soak, run_split

    if not (args.days > 0 and math.isfinite(args.days)) or not args.mean_gap_s > 0:
        print("error: --days and --mean-gap-s must be positive", file=sys.stderr)
        return 2
    if args.parts < 1 or args.jobs < 1:
        print("error: --parts and --jobs must be at least 1", file=sys.stderr)
        return 2
    if args.parts == 1:
        result = run_soak(load_config(args.config, overrides=args.overrides), args.days, args.seed, args.mean_gap_s)
    else:
        load_config(args.config, overrides=args.overrides)  # a bad config fails here, not in every worker
        done = {}
        if args.resume:
            if not args.json:
                print("error: --resume needs --json (the parts are read back from beside it)", file=sys.stderr)
                return 2
            try:
                done = parts_done(args.json, args.days, args.seed, args.parts, args.mean_gap_s,
                                  config_path=args.config, overrides=args.overrides)
            except (ValueError, OSError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            print(f"soak: resuming: {len(done)} of {args.parts} parts done", flush=True)

        def part(r):
            if args.json:  # each part as it ends: a long run that is stopped keeps what it did
                write_json(part_path(args.json, r["seed"]), r)
            print(f"soak: seed {r['seed']}: {r['simulated_days']:g} days, "
                  f"{sum(r['invariant_violation_counts'].values())} violations, {r['tick_us']:.0f} us a tick",
                  flush=True)

        result = run_split(args.config, args.overrides, args.days, args.seed, args.parts, args.jobs,
                           args.mean_gap_s, on_part=part, done=done)
    counts = result["invariant_violation_counts"]
    seeds = f"seed {args.seed}" if args.parts == 1 else f"seeds {args.seed}-{args.seed + args.parts - 1}"
    per_day_s = result["wall_s_per_simulated_day"]
    ran = "all resumed" if per_day_s is None else f"{per_day_s / 60:.1f} min a day"
    resumed = f", {len(result['parts_resumed'])} parts resumed" if result.get("parts_resumed") else ""
    print(f"soak: {result['simulated_days']:g} simulated days ({seeds}) in {result['wall_s']:.0f} s{resumed} "
          f"({result['tick_us']:.0f} us a tick, {ran}); "
          f"faults {result['faults_injected']}; violations {sum(counts.values())} {counts}")
    if args.json:
        write_json(args.json, result)
    return 1 if sum(counts.values()) else 0


def _show_config(args) -> int:
    sys.stdout.write(to_toml(load_config(args.config, overrides=args.overrides)))
    return 0


def _import_track(argv: list[str]) -> int:
    from autopilot.offline import ais_import

    return ais_import.main(argv)


def _add_service_arguments(parser, report_help: str) -> None:
    """What a long-running process (process.run_service) takes: how long, its report, its log
    level, and the configuration."""
    parser.add_argument("--duration", type=float, help="stop after this many seconds (default: run until signalled)")
    parser.add_argument("--report", type=Path, help=report_help)
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    _add_config_arguments(parser)


def build_parser() -> argparse.ArgumentParser:
    from autopilot.offline.experiments.scenarios import EXPERIMENTS

    parser = argparse.ArgumentParser(prog="autopilot", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    experiment = commands.add_parser("experiment", help="run one of the paper's experiments in-process")
    experiment.add_argument("name", choices=[*EXPERIMENTS, "k-sweep", "robustness"])
    experiment.add_argument("--controller", choices=CONTROLLER_CHOICES, help="overrides controller.type")
    experiment.add_argument("--duration", type=float, help="simulated seconds (default: the experiment's own)")
    experiment.add_argument("--track", type=Path, help="river track CSV (t_s,x_n_m,y_e_m) for `river`")
    experiment.add_argument("--json", type=Path, help="write the metrics as JSON here")
    experiment.add_argument("--plot", type=Path, help="write a PNG figure here")
    experiment.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_arguments(experiment)
    experiment.set_defaults(handler=_run_experiment)

    run = commands.add_parser("run", help="the onboard daemon: fixed-rate control loop, CAN thrusters, Zenoh sensors")
    run.add_argument("--guidance", choices=("hold", "station_keeping", "circle"),
                     help="overrides autopilot.guidance")
    _add_service_arguments(run, "write loop, bus and fault statistics as JSON here on exit")
    run.set_defaults(handler=_run_daemon)

    router = commands.add_parser("router", help="a Zenoh router for a fleet: vessels and a shore station are its "
                                 "clients (listen endpoints, TLS, users and access control from [router])")
    _add_service_arguments(router, "write its clients and refusals as JSON here on exit")
    router.set_defaults(handler=_run_router)

    fleet = commands.add_parser("fleet", help="several vessels over a router: run N (each a simulator and a daemon "
                                "with its own mission), show the live ones (status), or write an access control file (acl)")
    fleet.add_argument("action", nargs="?", choices=("run", "status", "acl"), default="run")
    fleet.add_argument("--vessels", type=int, default=2, help="run: how many vessels (default 2)")
    fleet.add_argument("--duration", type=float, help="run: seconds of missions (default 60)")
    fleet.add_argument("--out", type=Path, help="run: where fleet.json and the figure go (default out/fleet); "
                       "acl: the file to write (default: stdout)")
    fleet.add_argument("--gcs-port", type=int, default=14550, help="run: every daemon also sends to "
                       "udp 127.0.0.1:PORT, where a ground station sees the whole fleet (default 14550)")
    fleet.add_argument("--vessel", action="append", default=[], metavar="ID", help="acl: a vessel id (repeatable)")
    fleet.add_argument("--shore-user", default="shore", help="acl: the shore station's user name")
    fleet.add_argument("--once", action="store_true", help="status: print once and exit")
    fleet.add_argument("--period", type=float, default=1.0, help="status: seconds between refreshes")
    _add_config_arguments(fleet)
    fleet.set_defaults(handler=_fleet)

    demo = commands.add_parser("demo", help="hardware-in-the-loop on this machine: simulator and daemon as "
                               "separate processes run Experiment I's circle")
    demo.add_argument("--duration", type=float, default=120.0, help="seconds of circle (default 120)")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="where report.json and the plot go")
    demo.add_argument("--sensors", choices=("zenoh", "nmea", "nmea_udp", "ubx", "mavlink", "dronecan"),
                      default="zenoh",
                      help="the wire of the simulator's position and heading: Zenoh JSON (default), NMEA 0183 "
                           "on a pseudo-terminal, NMEA over UDP, u-blox UBX on a pseudo-terminal, MAVLink "
                           "ODOMETRY as from motion capture, or DroneCAN Fix2 and MagneticFieldStrength2 on the "
                           "thruster bus")
    _add_config_arguments(demo)
    demo.set_defaults(handler=_run_demo)

    mission = commands.add_parser("mission", help="upload or download a QGC WPL 110 plan over MAVLink, "
                                  "as a ground station does")
    mission_commands = mission.add_subparsers(dest="mission_command", required=True)
    for name, direction, default_url in (("upload", "--to", "udpin://127.0.0.1:14550"),
                                         ("download", "--from", "udpin://127.0.0.1:14550")):
        sub = mission_commands.add_parser(name, help=f"{name} a plan (.waypoints, QGC WPL 110)")
        sub.add_argument("file", type=Path, help="the plan file")
        sub.add_argument(direction, dest="url", default=default_url,
                         help=f"the link, as MAVSDK or MAVProxy write it (default {default_url}: where the "
                              "daemon sends by default)")
        sub.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the vehicle")
        sub.add_argument("--signing-key", type=Path, help="file with the MAVLink 2 signing key (64 hex digits)")
        if name == "upload":
            sub.add_argument("--start", action="store_true", help="then arm and switch to AUTO")
        sub.set_defaults(handler=_mission)

    flightlog = commands.add_parser("log", help="the flight logs (DataFlash .bin): list, summarise, plot, export")
    log_commands = flightlog.add_subparsers(dest="log_command", required=True)
    log_list = log_commands.add_parser("list", help="the logs in the state dir (storage.state_dir/logs)")
    log_list.add_argument("--dir", type=Path, help="another folder of logs (e.g. downloaded ones)")
    _add_config_arguments(log_list)
    log_summary = log_commands.add_parser("summary", help="duration, modes, faults, errors, tracking error")
    log_summary.add_argument("file", type=Path)
    log_summary.add_argument("--json", type=Path, help="write the summary as JSON here too")
    log_plot = log_commands.add_parser("plot", help="the demo's four panels from the log, and the innovations")
    log_plot.add_argument("file", type=Path)
    log_plot.add_argument("--out", type=Path, required=True, help="folder for tracking.png and innovations.png")
    log_export = log_commands.add_parser("export", help="one CSV per record type")
    log_export.add_argument("file", type=Path)
    log_export.add_argument("--csv", type=Path, required=True, help="folder for the CSV files")
    for sub in (log_list, log_summary, log_plot, log_export):
        sub.set_defaults(handler=_log)


    replay = commands.add_parser("replay", help="run a flight log back through a fresh daemon and compare its "
                                 "commands with the logged ones (--set: what a change would have commanded)")
    replay.add_argument("file", type=Path, help="the log (.bin)")
    replay.add_argument("--config", type=Path, help="replay with this vessel file instead of the log's configuration")
    replay.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="change one config key over the log's (repeatable), e.g. --set robust.k_v=0.5")
    replay.add_argument("--json", type=Path, help="write the comparison here (max_command_diff_rps, ticks_compared)")
    replay.add_argument("--plot", type=Path, metavar="DIR", help="write DIR/replay.png: both runs")
    replay.set_defaults(handler=_replay)

    soak = commands.add_parser("soak", help="the real daemon in-process for simulated days of missions, with "
                               "faults thrown at it; invariants checked every tick")
    soak.add_argument("--days", type=float, default=1.0, help="simulated days (default 1)")
    soak.add_argument("--seed", type=int, default=0, help="the fault schedule's seed (a violation names it)")
    soak.add_argument("--mean-gap-s", type=float, default=90.0, help="mean time between faults (default 90 s)")
    soak.add_argument("--parts", type=int, default=1,
                      help="split the days into this many runs, seeds SEED, SEED+1, ... (default 1)")
    soak.add_argument("--jobs", type=int, default=1, help="runs at a time, each a process of its own (default 1)")
    soak.add_argument("--resume", action="store_true",
                      help="with --parts: take the parts already written beside --json instead of running them")
    soak.add_argument("--json", type=Path, help="write the result here")
    _add_config_arguments(soak)
    soak.set_defaults(handler=_soak)

    config = commands.add_parser("config", help="print the effective configuration as TOML")
    _add_config_arguments(config)
    config.set_defaults(handler=_show_config)

    track = commands.add_parser("track", help="reference tracks")
    track_commands = track.add_subparsers(dest="track_command", required=True)
    track_import = track_commands.add_parser(
        "import", add_help=False, help="AIS CSV or NMEA -> Froude-scaled local track CSV (see `track import -h`)")
    track_import.add_argument("rest", nargs=argparse.REMAINDER)  # main() hands these to the importer
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["track", "import"]:
        return _import_track(argv[2:])  # the importer owns its options, -h included
    args = build_parser().parse_args(argv)
    if getattr(args, "duration", None) is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        print("error: --duration must be a positive number of seconds", file=sys.stderr)
        return 2
    try:
        return args.handler(args)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
