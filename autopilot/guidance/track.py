"""Time-stamped reference tracks and a smooth reference built from them.

Frame: local north-east, x north (m), y east (m), heading psi from north towards east (rad).
A Track is a list of (t, x, y) knots; TrackReference turns it into a C2 reference pose and
its time derivative for the controller loop. Only load_track_csv / save_track_csv touch files.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from autopilot.messages import Reference

TRACK_COLUMNS = ("t_s", "x_n_m", "y_e_m")
# Below this reference speed the heading of the velocity vector is numerical noise.
HEADING_HOLD_SPEED_MPS = 1e-3
_TWO_PI = 2.0 * math.pi


class TrackError(ValueError):
    """Bad track data; the message names the file and line when they are known."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = "" if path is None else (f"{path}:{line}: " if line is not None else f"{path}: ")
        super().__init__(where + message)


@dataclass(frozen=True, eq=False)
class Track:
    """Knots of a time-parametrised path; arrays are copied, validated and made read-only."""

    t_s: np.ndarray
    x_n_m: np.ndarray
    y_e_m: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        arrays = []
        for name in TRACK_COLUMNS:
            a = np.array(getattr(self, name), dtype=float).reshape(-1)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
            arrays.append(a)
        t, x, y = arrays
        if not (len(t) == len(x) == len(y)):
            raise TrackError(f"t_s, x_n_m, y_e_m lengths differ: {len(t)}, {len(x)}, {len(y)}")
        if len(t) < 2:
            raise TrackError(f"a track needs at least 2 samples, got {len(t)}")
        if not (np.isfinite(t).all() and np.isfinite(x).all() and np.isfinite(y).all()):
            raise TrackError("track contains NaN or infinite values")
        bad = np.flatnonzero(np.diff(t) <= 0.0)
        if bad.size:
            raise TrackError(f"time must be strictly increasing (sample {bad[0] + 1}: "
                             f"{t[bad[0] + 1]!r} after {t[bad[0]]!r})")

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def length_m(self) -> float:
        """Polyline length through the knots."""
        return float(np.hypot(np.diff(self.x_n_m), np.diff(self.y_e_m)).sum())


def froude_scale(track: Track, scale: float) -> Track:
    """Full scale -> model scale (scale C): lengths / C, times / sqrt(C), so speeds / sqrt(C)."""
    if not (scale > 0.0 and math.isfinite(scale)):
        raise TrackError(f"Froude scale must be a positive number, got {scale!r}")
    k_t = 1.0 / math.sqrt(scale)
    label = track.label if scale == 1.0 else f"{track.label} (Froude 1:{scale:g})".strip()
    return Track(track.t_s * k_t, track.x_n_m / scale, track.y_e_m / scale, label)


# ---------------------------------------------------------------------------------------------
# CSV files

def load_track_csv(path: str | Path) -> Track:
    """Read `t_s,x_n_m,y_e_m` (any column order, extra columns ignored); `#` lines are comments.

    A comment `# label: ...` sets the label, otherwise the file stem does.
    """
    path = Path(path)
    label = path.stem
    header: list[str] | None = None
    rows: list[tuple[float, float, float]] = []
    with path.open() as f:
        for line_no, raw in enumerate(f, start=1):
            text = raw.strip()
            if not text:
                continue
            if text.startswith("#"):
                comment = text[1:].strip()
                if comment.lower().startswith("label:"):
                    label = comment[len("label:"):].strip()
                continue
            # plain numeric CSV: no quoting to honour beyond stray quotes around header names
            fields = [s.strip().strip('"') for s in text.split(",")]
            if header is None:
                header = [s.lower() for s in fields]
                missing = [c for c in TRACK_COLUMNS if c not in header]
                if missing:
                    raise TrackError(f"header lacks column(s) {', '.join(missing)} "
                                     f"(need {','.join(TRACK_COLUMNS)})", path, line_no)
                idx = [header.index(c) for c in TRACK_COLUMNS]
                continue
            if len(fields) != len(header):
                raise TrackError(f"expected {len(header)} fields, got {len(fields)}", path, line_no)
            values = []
            for name, i in zip(TRACK_COLUMNS, idx):
                try:
                    v = float(fields[i])
                except ValueError:
                    raise TrackError(f"{name} is not a number: {fields[i]!r}", path, line_no) from None
                if not math.isfinite(v):
                    raise TrackError(f"{name} is not finite: {fields[i]!r}", path, line_no)
                values.append(v)
            if rows and values[0] <= rows[-1][0]:
                raise TrackError(f"time {values[0]!r} does not increase (previous "
                                 f"{rows[-1][0]!r})", path, line_no)
            rows.append((values[0], values[1], values[2]))
    if header is None:
        raise TrackError(f"no header line {','.join(TRACK_COLUMNS)}", path)
    if len(rows) < 2:
        raise TrackError(f"a track needs at least 2 samples, got {len(rows)}", path)
    a = np.array(rows)
    return Track(a[:, 0], a[:, 1], a[:, 2], label)


def _fixed(v: float, decimals: int) -> str:
    text = f"{v:.{decimals}f}"
    return text[1:] if text[0] == "-" and not text.strip("-0.") else text  # no "-0.00000"


def save_track_csv(track: Track, path: str | Path, comments: Iterable[str] = ()) -> None:
    """Write comments (each prefixed `# `), a `# label:` line, the header and the samples.

    Times get 4 decimals and positions 5 (10 um): exact enough for a model basin while keeping
    files small and byte-for-byte reproducible.
    """
    lines = [f"# {c}".rstrip() for text in comments for c in str(text).splitlines() or [""]]
    lines.append(f"# label: {track.label}")
    lines.append(",".join(TRACK_COLUMNS))
    lines.extend(f"{_fixed(t, 4)},{_fixed(x, 5)},{_fixed(y, 5)}"
                 for t, x, y in zip(track.t_s.tolist(), track.x_n_m.tolist(), track.y_e_m.tolist()))
    Path(path).write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------------------------------------
# Smooth reference

def _knot_derivatives(t: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knot velocities and accelerations (N, 2) for a piecewise Hermite through p (N, 2).

    Interior knots take the slope and curvature of the parabola through three neighbours
    (second-order accurate on uneven spacing); the ends take the end chord and no acceleration.
    Two guards keep the curve from running backwards, which on real AIS data (a ship stopped
    at a berth or lock) would flip the reference heading by pi: a knot between chords that
    turn by more than 90 deg (or where one is stationary) gets zero velocity and acceleration,
    and the velocity is capped at 3x the slower neighbouring chord speed (the 2-D analogue of
    the Fritsch-Carlson monotonicity bound).
    """
    h = np.diff(t)[:, None]
    d = np.diff(p, axis=0) / h                      # chord velocities per segment
    m = np.empty_like(p)
    acc = np.zeros_like(p)
    m[0], m[-1] = d[0], d[-1]
    if len(d) > 1:
        h0, h1, d0, d1 = h[:-1], h[1:], d[:-1], d[1:]
        mi = (h1 * d0 + h0 * d1) / (h0 + h1)
        ai = 2.0 * (d1 - d0) / (h0 + h1)
        cap = 3.0 * np.minimum(np.hypot(*d0.T), np.hypot(*d1.T))
        norm = np.hypot(*mi.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            shrink = np.where(norm > cap, cap / norm, 1.0)[:, None]
        mi *= shrink
        ai *= shrink
        turning = (d0 * d1).sum(axis=1) <= 0.0
        mi[turning] = 0.0
        ai[turning] = 0.0
        m[1:-1], acc[1:-1] = mi, ai
    return m, acc


def _quintic_coefficients(t, p, m, acc) -> np.ndarray:
    """Per segment (N-1, 6, 2): p(s) = sum c_k s^k, s = t - t_i, matching p, m, acc at both ends."""
    h = np.diff(t)[:, None]
    p0, p1, v0, v1, a0, a1 = p[:-1], p[1:], m[:-1], m[1:], acc[:-1], acc[1:]
    # residuals of the end conditions not met by the Taylor part, in u = s/h units
    P = p1 - p0 - v0 * h - 0.5 * a0 * h**2
    V = (v1 - v0) * h - a0 * h**2
    A = (a1 - a0) * h**2
    c3 = 10.0 * P - 4.0 * V + 0.5 * A
    c4 = -15.0 * P + 7.0 * V - A
    c5 = 6.0 * P - 3.0 * V + 0.5 * A
    return np.stack([p0, v0, 0.5 * a0, c3 / h**3, c4 / h**4, c5 / h**5], axis=1)


@dataclass
class TrackReference:
    """C2 reference pose eta_d = [x, y, psi] and its rate, interpolated along a Track by time.

    Position is a piecewise-quintic Hermite, so velocity and acceleration (hence the heading
    rate) are continuous; heading is the direction of the reference velocity, unwrapped (never
    jumps by 2*pi), held at its last value while the reference speed is below
    HEADING_HOLD_SPEED_MPS.  Before the first knot it holds the first point, after the last
    knot the last point, both with zero velocity.
    """

    track: Track
    _t: list = field(init=False, repr=False)
    _seg: list = field(init=False, repr=False)
    _hold: list = field(init=False, repr=False)
    _k: int = field(init=False, repr=False, default=0)

    def __post_init__(self) -> None:
        tr = self.track
        t = tr.t_s
        p = np.column_stack([tr.x_n_m, tr.y_e_m])
        m, acc = _knot_derivatives(t, p)
        c = _quintic_coefficients(t, p, m, acc)           # (N-1, 6, 2)
        h = np.diff(t)

        # Unwrapped heading on a quarter-segment grid: the branch for sample() and the value
        # to hold when the reference is (nearly) at rest.
        q = 4
        s = (h[:, None] * (np.arange(q) / q))[:, :, None]               # (N-1, q, 1)
        v = sum(k * c[:, None, k] * s ** (k - 1) for k in range(1, 6)).reshape(-1, 2)
        v = np.vstack([v, m[-1:]])                                       # plus the end knot
        moving = np.hypot(v[:, 0], v[:, 1]) >= HEADING_HOLD_SPEED_MPS
        psi = np.zeros(len(v))
        if moving.any():
            psi[moving] = np.unwrap(np.arctan2(v[moving, 1], v[moving, 0]))
            # forward-fill the last moving heading; before any motion use the first one
            idx = np.where(moving, np.arange(len(v)), -1)
            idx = np.maximum.accumulate(idx)
            idx[idx < 0] = np.flatnonzero(moving)[0]
            psi = psi[idx]
        mid = psi[:-1].reshape(-1, q)[:, q // 2]

        self._t = t.tolist()
        self._seg = [tuple(row) for row in np.column_stack(
            [t[:-1], c[:, :, 0], c[:, :, 1], mid, h / q]).tolist()]
        self._hold = psi.tolist()
        self._before = (float(p[0, 0]), float(p[0, 1]), self._hold[0])
        end_eta, _ = self._eval(len(self._seg) - 1, float(t[-1]))
        self._after = (float(p[-1, 0]), float(p[-1, 1]), end_eta[2])

    @property
    def t_start_s(self) -> float:
        return self._t[0]

    @property
    def t_end_s(self) -> float:
        return self._t[-1]

    def _eval(self, k: int, t: float):
        t0, x0, x1, x2, x3, x4, x5, y0, y1, y2, y3, y4, y5, psi_ref, dq = self._seg[k]
        s = t - t0
        x = x0 + s * (x1 + s * (x2 + s * (x3 + s * (x4 + s * x5))))
        y = y0 + s * (y1 + s * (y2 + s * (y3 + s * (y4 + s * y5))))
        xd = x1 + s * (2.0 * x2 + s * (3.0 * x3 + s * (4.0 * x4 + s * 5.0 * x5)))
        yd = y1 + s * (2.0 * y2 + s * (3.0 * y3 + s * (4.0 * y4 + s * 5.0 * y5)))
        v2 = xd * xd + yd * yd
        if v2 < HEADING_HOLD_SPEED_MPS * HEADING_HOLD_SPEED_MPS:
            j = int(s / dq)
            psi = self._hold[4 * k + (j if j < 4 else 3)]
            r = 0.0
        else:
            psi = math.atan2(yd, xd)
            psi += _TWO_PI * round((psi_ref - psi) / _TWO_PI)
            xdd = 2.0 * x2 + s * (6.0 * x3 + s * (12.0 * x4 + s * 20.0 * x5))
            ydd = 2.0 * y2 + s * (6.0 * y3 + s * (12.0 * y4 + s * 20.0 * y5))
            r = (xd * ydd - yd * xdd) / v2
        return (x, y, psi), (xd, yd, r)

    def reference(self, t_s: float) -> Reference:
        """Experiment III: the track followed along its schedule."""
        eta_d, eta_d_dot = self.sample(t_s)
        return Reference(t_s=t_s, eta_d=eta_d, eta_d_dot=eta_d_dot)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference pose [x_n_m, y_e_m, psi_rad] and its rate [m/s, m/s, rad/s] at time t_s."""
        ts = self._t
        if t_s < ts[0]:
            return np.array(self._before), np.zeros(3)
        if t_s > ts[-1]:
            return np.array(self._after), np.zeros(3)
        k = self._k
        # The loop calls with increasing time, so the cached segment or the next usually fits.
        if not ts[k] < t_s <= ts[k + 1]:
            k += 1
            if not (k + 1 < len(ts) and ts[k] < t_s <= ts[k + 1]):
                if t_s != t_s:
                    raise ValueError("t_s is NaN")
                k = bisect_right(ts, t_s) - 1
                if k > 0 and ts[k] == t_s:
                    k -= 1
            self._k = k
        eta, eta_dot = self._eval(k, t_s)
        return np.array(eta), np.array(eta_dot)
