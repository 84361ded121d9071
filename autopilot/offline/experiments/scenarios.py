"""The paper's experiments (Section 5) as data: guidance, start pose, duration and environment.

Each experiment's environment is applied as presets: over the config file, under `--set`, so
`autopilot experiment dp --set current.velocity_mps=[0,0]` runs station keeping in still water.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from autopilot.guidance.legs import Arc, Hold

REPO_CONFIGS = Path(__file__).resolve().parents[3] / "configs"
DEFAULT_RIVER_TRACK = REPO_CONFIGS / "river_synthetic_c70.csv"


@dataclass(frozen=True)
class Setup:
    guidance: object
    eta0: tuple[float, float, float]
    duration_s: float


@dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    build: Callable[[float | None, Path | None], Setup]
    presets: dict = field(default_factory=dict)


def _circle(duration_s, _track):
    # Experiment I: a = 10 m, b = 0.2 m/s, eta(0) = [10, 0, 1.57], V(0) = 0.
    return Setup(Arc.circle(radius_m=10.0, speed_mps=0.2), (10.0, 0.0, 1.57), duration_s or 400.0)


def _station_keeping(duration_s, _track):
    # Experiment II: hold [0, 0, 1.57] in a current of [0.1, 0.1] m/s, starting on the spot.
    return Setup(Hold((0.0, 0.0, 1.57)), (0.0, 0.0, 1.57), duration_s or 400.0)


def _station_keeping_heading_free(duration_s, _track):
    # Experiment II's station, but the bow may turn into the current (weathervaning).
    return Setup(Hold((0.0, 0.0, 1.57), heading_free=True), (0.0, 0.0, 1.57), duration_s or 400.0)


def _river(duration_s, track_path):
    from autopilot.guidance.track import TrackReference, load_track_csv

    track = load_track_csv(track_path or DEFAULT_RIVER_TRACK)
    reference = TrackReference(track)
    eta_d, _ = reference.sample(float(track.t_s[0]))
    full = float(track.t_s[-1] - track.t_s[0])
    return Setup(reference, tuple(float(x) for x in eta_d), duration_s or full)


EXPERIMENTS: dict[str, Experiment] = {
    "circle": Experiment("circle", "Experiment I: circular trajectory tracking", _circle),
    "dp": Experiment("dp", "Experiment II: dynamic positioning in a current", _station_keeping,
                     {"current.velocity_mps": [0.1, 0.1]}),
    "dp-weathervane": Experiment("dp-weathervane", "Experiment II with the heading free (weathervaning)",
                                 _station_keeping_heading_free, {"current.velocity_mps": [0.1, 0.1]}),
    "river": Experiment("river", "Experiment III: a Froude-scaled river voyage with a stream force", _river,
                        {"disturbance.force_n": [0.1, -0.1, 0.0]}),
}

K_SWEEP_VALUES = (100.0, 250.0, 500.0, 1000.0)
