"""`autopilot log list|summary|plot|export`: the flight log read on the ground.

The reader is strict where pymavlink's DFReader is lenient (it skips what it cannot parse): a
record that does not start where the previous one ended, or of a type no FMT declared, is a
`CorruptLog` naming the offset. A last record cut short (the daemon killed, the power lost) is
not: what precedes it is read, and `truncated_at` says where the log stops.
"""
from __future__ import annotations

import csv
import math
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autopilot.flightlog.dataflash import FMT_TYPE, HEAD, STRUCT_CODES

MODE_NAMES = {0: "MANUAL", 4: "HOLD", 5: "LOITER", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 15: "GUIDED"}
STEADY_AFTER_S = 30.0  # a mode's first seconds (joining the path) are not its tracking error


class CorruptLog(ValueError):
    def __init__(self, path, offset: int, why: str):
        super().__init__(f"{path}: corrupt log at offset {offset}: {why}")
        self.offset = offset


@dataclass
class Table:
    name: str
    columns: list[str]
    units: list[str]
    rows: list[tuple] = field(default_factory=list)

    def column(self, label: str) -> np.ndarray:
        i = self.columns.index(label)
        return np.array([row[i] for row in self.rows], dtype=float)


@dataclass
class Log:
    path: Path
    tables: dict[str, Table]
    truncated_at: int | None = None  # offset of a last record cut short
    sequence: list = field(default_factory=list)  # every record as (type name, values), in file order

    def get(self, name: str) -> Table:
        return self.tables.get(name) or Table(name, [], [])


def _text(value):
    return value.split(b"\0", 1)[0].decode("utf-8", "replace") if isinstance(value, bytes) else value


def read_log(path) -> Log:
    path = Path(path)
    data = path.read_bytes()
    formats = {FMT_TYPE: ("FMT", struct.Struct("<BB4s16s64s"), ["Type", "Length", "Name", "Format", "Columns"])}
    tables: dict[str, Table] = {}
    units_of: dict[int, tuple[str, str]] = {}
    unit_names: dict[str, str] = {}
    mults: dict[str, float] = {}
    sequence: list = []
    ofs, n = 0, len(data)
    while ofs < n:
        if n - ofs < 3:
            return _log(path, tables, formats, units_of, unit_names, mults, ofs, sequence)
        if data[ofs:ofs + 2] != HEAD:
            raise CorruptLog(path, ofs, f"no record header (0xA3 0x95) but {data[ofs:ofs + 2].hex()}")
        kind = data[ofs + 2]
        if kind not in formats:
            raise CorruptLog(path, ofs, f"record type {kind} that no FMT declared")
        name, s, columns = formats[kind]
        end = ofs + 3 + s.size
        if end > n:
            return _log(path, tables, formats, units_of, unit_names, mults, ofs, sequence)
        values = tuple(_text(v) for v in s.unpack_from(data, ofs + 3))
        if kind == FMT_TYPE:
            type_id, length, t_name, t_format, t_columns = values
            try:
                t_struct = struct.Struct("<" + "".join(STRUCT_CODES[c] for c in t_format))
            except KeyError as exc:
                raise CorruptLog(path, ofs, f"FMT of {t_name} has an unknown format character {exc}") from None
            if t_struct.size + 3 != length:
                raise CorruptLog(path, ofs, f"FMT of {t_name} says {length} bytes, its format {t_struct.size + 3}")
            formats[type_id] = (t_name, t_struct, t_columns.split(",") if t_columns else [])
        elif name == "UNIT":
            unit_names[chr(values[1] & 0xFF)] = values[2]
        elif name == "MULT":
            mults[chr(values[1] & 0xFF)] = values[2]
        elif name == "FMTU":
            units_of[values[1]] = (values[2], values[3])
        tables.setdefault(name, Table(name, columns, [])).rows.append(values)
        sequence.append((name, values))
        ofs = end
    return _log(path, tables, formats, units_of, unit_names, mults, None, sequence)


def _unit(unit: str, mult: float | None) -> str:
    return unit if not unit or mult in (None, 0.0, 1.0) else f"{mult:g} {unit}"


def _log(path, tables, formats, units_of, unit_names, mults, truncated_at, sequence) -> Log:
    for type_id, (name, _s, columns) in formats.items():
        if name in tables:
            ids, mult_ids = units_of.get(type_id, ("", ""))
            tables[name].units = [_unit(unit_names.get(ids[i], ""), mults.get(mult_ids[i:i + 1])) if i < len(ids)
                                  else "" for i in range(len(columns))]
    return Log(path, tables, truncated_at, sequence)


def load(path) -> Log:
    """read_log, saying on stderr where a cut-short log ends."""
    log = read_log(path)
    if log.truncated_at is not None:
        print(f"warning: {path}: the log ends in a record cut short at offset {log.truncated_at} "
              f"(a kill or power loss); read what precedes it", file=sys.stderr)
    return log


# -- summary ---------------------------------------------------------------------------------
def _mode_segments(log: Log, t_end: float) -> list[tuple[str, float, float]]:
    """(mode, start, end) in the log's clock (TimeUS in s)."""
    modes = log.get("MODE")
    starts = [(row[0] * 1e-6, MODE_NAMES.get(row[1], str(row[1]))) for row in modes.rows]
    return [(name, t0, starts[i + 1][0] if i + 1 < len(starts) else t_end) for i, (t0, name) in enumerate(starts)]


def summary(log: Log) -> dict:
    ticks = log.get("TICK")
    t = ticks.column("TimeUS") * 1e-6 if ticks.rows else np.array([])
    out = {"file": str(log.path), "truncated_at": log.truncated_at, "ticks": len(ticks.rows),
           "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0}
    if ticks.rows:
        out["lateness_ms_max"] = float(np.nanmax(ticks.column("Late"))) * 1e3
        out["tick_duration_ms_mean"] = float(np.nanmean(ticks.column("Dur"))) * 1e3
        out["beyond_capacity_ticks"] = int(ticks.column("BCap").sum())
        # After a long tick the loop skips the deadlines it missed and starts the next on time, so
        # lateness alone hides a stall; the gap between logged ticks shows it (ArduPilot's PM.MaxT).
        clock_s = ticks.column("T")
        if len(clock_s) > 1:
            gaps_s = np.diff(clock_s)
            i = int(np.nanargmax(gaps_s))
            out["tick_gap_ms_max"] = float(gaps_s[i]) * 1e3
            out["tick_gap_max_at_s"] = float(t[i + 1])
            out["long_tick_gaps"] = int(np.sum(gaps_s > 1.5 * np.nanmedian(gaps_s)))
    t_end = float(t[-1]) if len(t) else 0.0
    out["modes"] = [{"mode": m, "t_s": round(a, 3), "for_s": round(b - a, 3)} for m, a, b in _mode_segments(log, t_end)]
    out["arming"] = [{"t_s": row[0] * 1e-6, "armed": bool(row[1])} for row in log.get("ARM").rows]
    out["faults"] = [{"t_s": row[0] * 1e-6, "failsafe": row[1] == 1, "reason": row[2]} for row in log.get("FLT").rows]
    out["errors"] = [{"t_s": row[0] * 1e-6, "text": row[1]} for row in log.get("MSG").rows
                     if row[1][:1].isdigit() and int(row[1].split()[0]) <= 3]
    dsf = log.get("DSF")
    out["log_dropped"] = int(dsf.rows[-1][1]) if dsf.rows else None
    out["tracking"] = _tracking(log, t_end)
    return out


def _tracking(log: Log, t_end: float) -> list[dict]:
    """Position error of the estimate from the reference, per mode with one (the circle of
    CIRCLE or a mission's loiter, station keeping in HOLD/LOITER), after its first seconds."""
    est, ref = log.get("EST"), log.get("REF")
    if not est.rows or not ref.rows:
        return []
    est_at = {row[0]: row for row in est.rows}
    pairs = [(row[0] * 1e-6, math.hypot(est_at[row[0]][1] - row[1], est_at[row[0]][2] - row[2]))
             for row in ref.rows if row[0] in est_at]
    out = []
    for mode, a, b in _mode_segments(log, t_end):
        if b - a < 1.0:  # a mode passed through (HOLD at the arming, then AUTO)
            continue
        errors = [e for t, e in pairs if a + min(STEADY_AFTER_S, 0.25 * (b - a)) <= t <= b]
        if errors:
            out.append({"mode": mode, "from_s": round(a, 3), "samples": len(errors),
                        "error_mean_m": float(np.mean(errors)), "error_max_m": float(np.max(errors))})
    return out


def format_summary(s: dict) -> str:
    lines = [f"{s['file']}: {s['duration_s']:.1f} s, {s['ticks']} ticks"
             + (f", lateness max {s['lateness_ms_max']:.2f} ms, tick {s['tick_duration_ms_mean']:.3f} ms mean, "
                f"{s['beyond_capacity_ticks']} ticks beyond capacity" if s["ticks"] else "")
             + (f"; longest gap between ticks {s['tick_gap_ms_max']:.1f} ms at {s['tick_gap_max_at_s']:.1f} s, "
                f"{s['long_tick_gaps']} gaps over 1.5 periods" if "tick_gap_ms_max" in s else "")
             + (f"; log dropped {s['log_dropped']} records" if s["log_dropped"] is not None else "")]
    if s["truncated_at"] is not None:
        lines.append(f"  cut short at offset {s['truncated_at']}")
    lines.append("  modes: " + (", ".join(f"{m['mode']} at {m['t_s']:.1f} s ({m['for_s']:.1f} s)" for m in s["modes"])
                                or "none logged"))
    lines.append("  arming: " + (", ".join(f"{'armed' if a['armed'] else 'disarmed'} at {a['t_s']:.1f} s"
                                           for a in s["arming"]) or "none"))
    lines.append("  faults: " + ("; ".join(f"{f['reason']} at {f['t_s']:.1f} s" for f in s["faults"]) or "none"))
    lines.append("  errors: " + ("; ".join(f"{e['text']} at {e['t_s']:.1f} s" for e in s["errors"]) or "none"))
    for tr in s["tracking"]:
        lines.append(f"  {tr['mode']} from {tr['from_s']:.1f} s: position error from the reference mean "
                     f"{tr['error_mean_m']:.4f} m, max {tr['error_max_m']:.4f} m ({tr['samples']} ticks)")
    return "\n".join(lines)


def _config(log: Log) -> dict:
    """The configuration the log starts with (CFG records: key, repr of the value)."""
    return {key: literal_value(text) for key, text in cfg_values(log.get("CFG").rows)}


def literal_value(text: str):
    """A CFG value back from its repr: Python literals, and inf and nan as repr writes floats
    (ast.literal_eval refuses those names); any other text stays text."""
    import ast

    def value(node):
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name) and node.id in ("inf", "nan"):
            return float(node.id)
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            operand = value(node.operand)
            return -operand if isinstance(node.op, ast.USub) else +operand
        if isinstance(node, (ast.Tuple, ast.List)):
            items = [value(e) for e in node.elts]
            return tuple(items) if isinstance(node, ast.Tuple) else items
        if isinstance(node, ast.Dict):
            return {value(k): value(x) for k, x in zip(node.keys, node.values)}
        raise ValueError(type(node).__name__)

    try:
        return value(ast.parse(text, mode="eval").body)
    except (SyntaxError, ValueError, TypeError):
        return text


def cfg_values(rows) -> list[tuple[str, str]]:
    """(key, repr) from CFG rows (TimeUS, Key, Value), a long value's records of one key joined."""
    out: list[tuple[str, str]] = []
    for _us, key, text in rows:
        if out and out[-1][0] == key:
            out[-1] = (key, out[-1][1] + text)
        else:
            out.append((key, text))
    return out


# -- plot ------------------------------------------------------------------------------------
def plot(log: Log, out_dir: Path, thruster_names=None) -> list[Path]:
    """The demo's four panels (trajectory, error, shaft speeds, thrusts) from the logged ticks,
    and the estimator's innovations and test ratios (innovations.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from autopilot.offline.experiments.plots import plot_run
    from autopilot.offline.experiments.runner import Recording

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    est, ref, thr = log.get("EST"), log.get("REF"), log.get("THR")
    if not est.rows or not ref.rows:
        raise ValueError(f"{log.path}: no estimate and reference records to plot (was the vessel armed?)")
    n = sum(1 for c in thr.columns if c.startswith("N"))
    f0 = thr.columns.index("F1")
    names = list(thruster_names or _config(log).get("thrusters.names") or [f"thruster {i}" for i in range(1, n + 1)])
    est_at = {row[0]: row for row in est.rows}
    thr_at = {row[0]: row for row in thr.rows}
    rec = Recording(period_s=0.0)
    t0 = ref.rows[0][0]
    for row in ref.rows:
        e, u = est_at.get(row[0]), thr_at.get(row[0])
        if e is None or u is None:
            continue
        rec.t_s.append((row[0] - t0) * 1e-6)
        rec.eta.append(list(e[1:4]))
        rec.eta_d.append(list(row[1:4]))
        rec.n_cmd_rps.append(list(u[f0 + n:f0 + 2 * n]))
        rec.n_rps.append(list(u[f0 + n:f0 + 2 * n]))
        rec.thrust_n.append(list(u[f0:f0 + n]))
        rec.error_m.append(max(math.hypot(e[1] - row[1], e[2] - row[2]), 1e-6))
    tracking = out_dir / "tracking.png"
    plot_run(rec, tracking, f"{log.path.name}: estimate against reference (from the flight log)", names)
    innovations = out_dir / "innovations.png"
    pos, hdg = log.get("SPOS"), log.get("SHDG")
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), constrained_layout=True, sharex=True)
    if pos.rows:
        t = (pos.column("TimeUS") - t0) * 1e-6
        axes[0].plot(t, pos.column("IX"), lw=0.8, label="north innovation (m)")
        axes[0].plot(t, pos.column("IY"), lw=0.8, label="east innovation (m)")
        rejected = pos.column("Used") == 0
        axes[0].plot(t[rejected], pos.column("IX")[rejected], "rx", ms=5, label="rejected by the gate")
    if hdg.rows:
        t = (hdg.column("TimeUS") - t0) * 1e-6
        axes[1].plot(t, hdg.column("IP"), "C2", lw=0.8, label="heading innovation (rad)")
        ax2 = axes[1].twinx()
        ax2.plot(t, hdg.column("TR"), "C7", lw=0.5, alpha=0.6, label="test ratio")
        ax2.set_ylabel("test ratio (1 = gate)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("position innovations (sample minus prediction)")
    axes[1].set_title("heading innovations")
    axes[1].set_xlabel("time (s)")
    fig.suptitle(f"{log.path.name}: estimator innovations")
    fig.savefig(innovations, dpi=110)
    plt.close(fig)
    return [tracking, innovations]


# -- export ----------------------------------------------------------------------------------
def export_csv(log: Log, out_dir: Path) -> list[Path]:
    """One CSV per record type (the header row: column labels, units in brackets)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, table in sorted(log.tables.items()):
        path = out_dir / f"{name}.csv"
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([f"{c} [{u}]" if u else c for c, u in zip(table.columns, table.units or [""] * len(table.columns))])
            w.writerows([repr(v) if isinstance(v, float) else v for v in row] for row in table.rows)
        written.append(path)
    return written


def list_logs(folder: Path) -> str:
    from datetime import datetime, timezone

    from autopilot.flightlog.store import LogStore

    files = LogStore(folder).files()
    if not files:
        return f"no logs in {folder}"
    lines = [f"{'id':>3}  {'file':<14} {'bytes':>10}  last written (UTC)"]
    for f in files:
        when = datetime.fromtimestamp(f.time_utc, timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
        lines.append(f"{f.id:>3}  {f.path.name:<14} {f.size_bytes:>10}  {when}")
    lines.append(f"{len(files)} logs, {sum(f.size_bytes for f in files)} bytes in {folder}")
    return "\n".join(lines)
