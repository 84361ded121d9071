"""A fleet over one router: how many vessels one 2-core machine carries, and how far one router goes.

Vessels: `autopilot fleet` (autopilot/offline/fleet.py) with N = 1, 2, 4, ... vessels, each a
simulator and a daemon with its own mission, all clients of one router with users and the fleet's
ACL, at loop.rate_hz 100 and again at 20. Per N: the worst vessel's tick lateness p99 and overrun
fraction (from the daemons' reports: over each daemon's whole run, so the start-up of the others,
N Python processes importing at once, counts against it), the router's CPU (its process time over its uptime) and the
vessel samples per second the router delivered to the shore station (every sensor, truth and
telemetry sample of every vessel). N doubles until a vessel misses p99 < 1 ms or overruns < 0.1 %;
the largest N that met both is what the machine carries at that rate.

Router alone: synthetic vessels (benchmarks/fleet_synthetic.py) publish what a simulator and a
daemon put through the router at their real rates (about 360 samples/s each) and subscribe to
their own sensors; the shore station subscribes to everything. N doubles until the router delivers
less than 99 % of what was sent to the shore or uses more than 90 % of a core.

The machine is shared: figures from one run are noisy; the tables keep every N.
"""
from __future__ import annotations

import json
import secrets
import subprocess
import sys
import time

import zenoh

from autopilot.fleet.acl import SHORE_USER, fleet_acl
from autopilot.offline.fleet import _free_port, _spawn, _stop, _wait_log, fleet_run
from benchmarks.common import ROOT, Context, Figure
from drivers.zenoh_session import Security, zenoh_config

P99_MS, OVERRUNS = 1.0, 0.001
SECONDS = {"full": 60.0, "quick": 20.0, "smoke": 5.0}  # long enough to dilute the start-up of the others
SYNTH_SECONDS = {"full": 20.0, "quick": 10.0, "smoke": 3.0}
RATES_HZ = {"full": (100, 20), "quick": (100, 20), "smoke": (100,)}
MAX_N = {"full": 8, "quick": 4, "smoke": 1}
SYNTH_MAX_N = {"full": 128, "quick": 32, "smoke": 2}
SYNTH_PROCESSES = 2  # publisher processes (one per core): the publishers, not the router, limit first otherwise


def _vessels(ctx: Context, rate_hz: int) -> tuple[list[dict], int]:
    rows, carried, n = [], 0, 1
    while n <= MAX_N[ctx.mode]:
        out = ctx.work_dir / f"fleet_{rate_hz}hz_{n}"
        payload = fleet_run(n, SECONDS[ctx.mode], out, overrides=[f"loop.rate_hz={rate_hz}"], gcs_port=_free_port())
        worst_p99 = max(v["lateness_p99_ms"] for v in payload["vessels"])
        worst_over = max(v["overrun_fraction"] for v in payload["vessels"])
        ok = worst_p99 < P99_MS and worst_over < OVERRUNS
        rows.append({"vessels": n, "rate_hz": rate_hz, "worst_lateness_p99_ms": worst_p99,
                     "worst_overrun_fraction": worst_over, "router_cpu_fraction": payload["router_cpu_fraction"],
                     "router_messages_per_s": payload["router_messages_per_s"],
                     "daemon_cpu_fraction_mean": sum(v["cpu_fraction_of_one_core"] or 0 for v in payload["vessels"]) / n,
                     "met_targets": ok})
        ctx.log(f"  {rate_hz} Hz, {n} vessels: worst p99 {worst_p99:.3f} ms, worst overruns {worst_over:.4%}, router "
                f"{payload['router_cpu_fraction']:.1%} of a core, {payload['router_messages_per_s']:.0f} samples/s")
        if not ok:
            break
        carried, n = n, n * 2
    return rows, carried


def _router_alone(ctx: Context) -> tuple[list[dict], int]:
    rows, carried, n = [], 0, 2
    while n <= SYNTH_MAX_N[ctx.mode]:
        row = _synthetic_run(ctx, n)
        rows.append(row)
        ctx.log(f"  router alone, {n} synthetic vessels: {row['sent_per_s']:.0f} samples/s sent, "
                f"{row['delivered_fraction']:.2%} delivered to the shore, router {row['router_cpu_fraction']:.1%} of a core")
        if not row["met_targets"]:
            break
        carried, n = n, n * 2
    return rows, carried


def _synthetic_run(ctx: Context, n: int) -> dict:
    work = ctx.work_dir / f"fleet_router_alone_{n}"
    work.mkdir(parents=True, exist_ok=True)
    ids = [f"s{i}" for i in range(n)]
    users = [f"synth{p}" for p in range(SYNTH_PROCESSES)]
    owner = {vid: users[i % SYNTH_PROCESSES] for i, vid in enumerate(ids)}
    passwords = {u: secrets.token_hex(8) for u in (*users, SHORE_USER)}
    (work / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    (work / "acl.json5").write_text(json.dumps(fleet_acl(ids, owner=owner)))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    log = work / "router.log"
    router = _spawn("autopilot.cli", ["router", "--report", str(work / "router.json")],
                    [f'router.listen=["{endpoint}"]', f"router.users_file={work / 'users.txt'}",
                     f"router.acl_file={work / 'acl.json5'}"], log)
    shore = publishers = None
    try:
        _wait_log(log, "listening on", router, 60.0)
        shore = zenoh.open(zenoh_config(connect=[endpoint], mode="client",
                                        security=Security(user=SHORE_USER, password=passwords[SHORE_USER])))
        got = [0]
        sub = shore.declare_subscriber("vessel/**", lambda s: got.__setitem__(0, got[0] + 1))
        duration_s = SYNTH_SECONDS[ctx.mode]
        publishers = [subprocess.Popen([sys.executable, "-m", "benchmarks.fleet_synthetic", endpoint, user,
                                        passwords[user], str(duration_s), *[v for v in ids if owner[v] == user]],
                                       cwd=ROOT, stdout=subprocess.PIPE, text=True) for user in users]
        results = [json.loads(p.communicate(timeout=duration_s + 120)[0].strip().splitlines()[-1]) for p in publishers]
        time.sleep(0.5)
        sub.undeclare()
    finally:
        if shore is not None:
            shore.close()
        _stop(router)
    report = json.loads((work / "router.json").read_text())
    sent = sum(r["sent"] for r in results)
    wall_s = max(r["wall_s"] for r in results)
    cpu_fraction = report["cpu_s"] / report["uptime_s"]
    delivered = got[0] / sent if sent else 0.0
    return {"vessels": n, "sent_per_s": sent / wall_s, "delivered_fraction": delivered,
            "own_sensor_fraction": sum(r["received_own"] for r in results) / max(1, sum(3 * r["vessels"] * wall_s * 100
                                                                                      for r in results)),
            "router_cpu_fraction": cpu_fraction, "met_targets": delivered >= 0.99 and cpu_fraction <= 0.9}


def run(ctx: Context) -> list[Figure]:
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    figures, all_rows = [], []
    for rate_hz in RATES_HZ[ctx.mode]:
        rows, carried = _vessels(ctx, rate_hz)
        all_rows += rows
        last_ok = next((r for r in reversed(rows) if r["met_targets"]), None)
        per_vessel = (last_ok["router_cpu_fraction"] / last_ok["vessels"]) if last_ok else None
        figures += [Figure(f"fleet_{rate_hz}hz_vessels_carried", carried, "vessels",
                           f"most vessels (simulator + daemon each, {rate_hz} Hz loop) one machine ran with every "
                           f"vessel at p99 lateness < {P99_MS:g} ms and overruns < {OVERRUNS:.1%}; run {started}",
                           "" if rows and not rows[-1]["met_targets"] or carried < MAX_N[ctx.mode]
                           else f"still met at the largest N tried ({MAX_N[ctx.mode]})"),
                    Figure(f"fleet_{rate_hz}hz_router_cpu_per_vessel", per_vessel, "core",
                           "router CPU (fraction of one core over its uptime) per vessel, at the largest N carried")]
    ctx.table("fleet_vessels", all_rows)
    rows, carried = _router_alone(ctx)
    ctx.table("fleet_router_alone", rows)
    last = next((r for r in reversed(rows) if r["met_targets"]), None)
    figures += [Figure("fleet_router_alone_vessels", carried, "vessels",
                       "synthetic vessels at real rates one router delivered >= 99 % of to the shore within 90 % of a core"),
                Figure("fleet_router_alone_samples_per_s", last["sent_per_s"] if last else None, "1/s",
                       "samples per second sent through the router at that N"),
                Figure("fleet_router_cpu_per_synthetic_vessel", last["router_cpu_fraction"] / last["vessels"] if last else None,
                       "core", "router CPU per synthetic vessel at that N")]
    return figures


def format_tables(tables: dict) -> list[str]:
    lines = ["", "fleet: vessels (simulator + daemon each) through one router"]
    for r in tables.get("fleet_vessels", []):
        lines.append(f"  {r['rate_hz']:>3} Hz {r['vessels']:>3} vessels: worst p99 {r['worst_lateness_p99_ms']:.3f} ms, "
                     f"worst overruns {r['worst_overrun_fraction']:.4%}, router {r['router_cpu_fraction']:.1%} of a core, "
                     f"{r['router_messages_per_s']:.0f} samples/s, {'ok' if r['met_targets'] else 'MISSED'}")
    lines.append("fleet: the router alone, synthetic vessels")
    for r in tables.get("fleet_router_alone", []):
        lines.append(f"  {r['vessels']:>4} vessels: {r['sent_per_s']:.0f} samples/s, {r['delivered_fraction']:.2%} "
                     f"delivered, router {r['router_cpu_fraction']:.1%} of a core, {'ok' if r['met_targets'] else 'MISSED'}")
    return lines
