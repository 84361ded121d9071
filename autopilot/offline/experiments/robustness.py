"""`autopilot experiment robustness`: the circle under one departure from the realistic preset at
a time, for every controller: how far each one bends before it breaks."""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from autopilot.config import load_config
from autopilot.offline.experiments.runner import run_closed_loop
from autopilot.offline.experiments.scenarios import EXPERIMENTS, REPO_CONFIGS

BASELINE = REPO_CONFIGS / "realistic.toml"
CONTROLLERS = ("adaptive", "robust", "pid")
SWEEPS = {
    "plant.motor_time_constant_s": (0.0, 0.05, 0.1, 0.2, 0.3),
    "loop.rate_hz": (10.0, 20.0, 50.0, 100.0),
    "sensors.position_noise_m": (0.0, 0.01, 0.02, 0.05),
    "plant.thrust_scale": (0.5, 0.7, 1.0, 1.5),
    "plant.reverse_ratio": (0.3, 0.5, 1.0),
}
LABELS = {"plant.motor_time_constant_s": "motor lag {:g} s", "loop.rate_hz": "loop {:g} Hz",
          "sensors.position_noise_m": "position noise {:g} m", "plant.thrust_scale": "thrust x{:g}",
          "plant.reverse_ratio": "reverse ratio {:g}"}


def _one(job):
    controller, key, value, duration_s, baseline, overrides = job
    experiment = EXPERIMENTS["circle"]
    cfg = load_config(baseline, overrides=[*overrides, f"controller.type={controller}", f"{key}={value}"])
    setup = experiment.build(duration_s, None)
    summary = run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary
    return {"controller": controller, "parameter": key, "value": value, **summary}


def run_sweep(duration_s: float = 200.0, baseline: Path | None = None, overrides=(), workers: int = 2) -> list[dict]:
    jobs = [(c, key, v, duration_s, str(baseline or BASELINE), tuple(overrides))
            for key, values in SWEEPS.items() for v in values for c in CONTROLLERS]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_one, jobs))


def table(runs: list[dict]) -> str:
    lines = [f"{'departure from realistic.toml':28s}" + "".join(f"{c:>12s}" for c in CONTROLLERS)]
    for key, values in SWEEPS.items():
        for v in values:
            cells = []
            for c in CONTROLLERS:
                run = next(r for r in runs if r["controller"] == c and r["parameter"] == key and r["value"] == v)
                cells.append("   diverged" if run["diverged"] else f"{run['rse_steady_mean_m']:10.3f} m")
            lines.append(f"{LABELS[key].format(v):28s}" + "".join(f"{cell:>12s}" for cell in cells))
    return "\n".join(lines)


def plot_heatmap(runs: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    rows = [(key, v) for key, values in SWEEPS.items() for v in values]
    grid = np.full((len(rows), len(CONTROLLERS)), np.nan)
    for i, (key, v) in enumerate(rows):
        for j, c in enumerate(CONTROLLERS):
            run = next(r for r in runs if r["controller"] == c and r["parameter"] == key and r["value"] == v)
            if not run["diverged"]:
                grid[i, j] = max(run["rse_steady_mean_m"], 1e-4)
    fig, ax = plt.subplots(figsize=(6.5, 0.36 * len(rows) + 1.6), constrained_layout=True)
    image = ax.imshow(grid, cmap="viridis_r", norm=LogNorm(vmin=1e-3, vmax=10.0), aspect="auto")
    for i in range(len(rows)):
        for j in range(len(CONTROLLERS)):
            text = "diverged" if np.isnan(grid[i, j]) else f"{grid[i, j]:.3f}"
            ax.text(j, i, text, ha="center", va="center", fontsize=7,
                    color="black" if np.isnan(grid[i, j]) or grid[i, j] < 0.1 else "white")
    ax.set_xticks(range(len(CONTROLLERS)), CONTROLLERS)
    ax.set_yticks(range(len(rows)), [LABELS[k].format(v) for k, v in rows], fontsize=8)
    fig.colorbar(image, ax=ax, label="circle: steady mean position error (m)")
    ax.set_title(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# Two departures at once, for the default (robust) controller: how far beyond capacity it still
# keeps to its path. Each grid is (row key, row values, column key, column values).
GRID_CONTROLLER = "robust"
GRIDS = (
    ("plant.thrust_scale", (0.5, 0.7, 1.0), "plant.reverse_ratio", (0.3, 0.5, 1.0)),
    ("plant.thrust_scale", (0.5, 0.7, 1.0), "plant.mass_scale", (1.0, 1.5, 2.0)),
)
GRID_LABELS = {"plant.thrust_scale": "thrust x", "plant.reverse_ratio": "reverse ratio ",
               "plant.mass_scale": "mass x"}


def _one_pair(job):
    (row_key, row_value, col_key, col_value), duration_s, baseline, overrides = job
    cfg = load_config(baseline, overrides=[*overrides, f"controller.type={GRID_CONTROLLER}",
                                           f"{row_key}={row_value}", f"{col_key}={col_value}"])
    setup = EXPERIMENTS["circle"].build(duration_s, None)
    summary = run_closed_loop(cfg, setup.guidance, setup.eta0, setup.duration_s).summary
    return {"controller": GRID_CONTROLLER, "row": row_key, "row_value": row_value, "column": col_key,
            "column_value": col_value, **summary}


def run_grids(duration_s: float = 200.0, baseline: Path | None = None, overrides=(), workers: int = 2) -> list[dict]:
    jobs = [((rk, rv, ck, cv), duration_s, str(baseline or BASELINE), tuple(overrides))
            for rk, rvs, ck, cvs in GRIDS for rv in rvs for cv in cvs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_one_pair, jobs))


def _cell(runs, rk, rv, ck, cv):
    return next(r for r in runs if r["row"] == rk and r["row_value"] == rv and r["column"] == ck
                and r["column_value"] == cv)


def grid_table(runs: list[dict]) -> str:
    """Per grid: path_error_mean_m (beyond-capacity share of ticks) per cell."""
    lines = []
    for rk, rvs, ck, cvs in GRIDS:
        lines.append(f"{GRID_CONTROLLER}: path_error_mean_m (beyond capacity) by {rk} x {ck}")
        lines.append(f"{'':14s}" + "".join(f"{GRID_LABELS[ck] + format(cv, 'g'):>22s}" for cv in cvs))
        for rv in rvs:
            cells = []
            for cv in cvs:
                r = _cell(runs, rk, rv, ck, cv)
                cells.append("diverged" if r["diverged"] else
                             f"{r['path_error_mean_m']:.3f} m ({100 * r['beyond_capacity_fraction']:.0f}%)")
            lines.append(f"{GRID_LABELS[rk] + format(rv, 'g'):14s}" + "".join(f"{c:>22s}" for c in cells))
        lines.append("")
    return "\n".join(lines)


def plot_grids(runs: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(1, len(GRIDS), figsize=(4.2 * len(GRIDS), 3.4), constrained_layout=True)
    norm = LogNorm(vmin=1e-3, vmax=10.0)
    for ax, (rk, rvs, ck, cvs) in zip(np.atleast_1d(axes), GRIDS):
        grid = np.full((len(rvs), len(cvs)), np.nan)
        for i, rv in enumerate(rvs):
            for j, cv in enumerate(cvs):
                r = _cell(runs, rk, rv, ck, cv)
                if not r["diverged"]:
                    grid[i, j] = max(r["path_error_mean_m"], 1e-4)
        image = ax.imshow(grid, cmap="viridis_r", norm=norm, aspect="auto")
        for i in range(len(rvs)):
            for j in range(len(cvs)):
                text = "diverged" if np.isnan(grid[i, j]) else f"{grid[i, j]:.3f}"
                ax.text(j, i, text, ha="center", va="center", fontsize=8,
                        color="black" if np.isnan(grid[i, j]) or grid[i, j] < 0.1 else "white")
        ax.set_xticks(range(len(cvs)), [f"{cv:g}" for cv in cvs])
        ax.set_yticks(range(len(rvs)), [f"{rv:g}" for rv in rvs])
        ax.set_xlabel(ck)
        ax.set_ylabel(rk)
    fig.colorbar(image, ax=axes, label=f"{GRID_CONTROLLER}: path_error_mean_m (m)")
    fig.suptitle(title, fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
