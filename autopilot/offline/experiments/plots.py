"""Figures in the style of the paper's: trajectory, position error, shaft speeds and thrusts."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)


def plot_run(recording, path: Path, title: str, thruster_names) -> None:
    data = recording.arrays()
    t = data["t_s"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    ax = axes[0, 0]
    ax.plot(data["eta_d"][:, 1], data["eta_d"][:, 0], "k--", lw=1.0, label="reference")
    ax.plot(data["eta"][:, 1], data["eta"][:, 0], "C0", lw=1.2, label="vessel")
    # A set-point is a single point: mark where the reference ends so it is always visible.
    ax.plot(data["eta_d"][-1, 1], data["eta_d"][-1, 0], "k+", ms=14, mew=2)
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title("trajectory")
    ax = axes[0, 1]
    ax.plot(t, data["error_m"], "C3", lw=1.0)
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error RSE (m)")
    ax.set_title("position error")
    ax.grid(True, which="both", alpha=0.3)
    for ax, key, label in ((axes[1, 0], "n_rps", "shaft speed (rev/s)"), (axes[1, 1], "thrust_n", "thrust (N)")):
        for i, name in enumerate(thruster_names):
            ax.plot(t, data[key][:, i], lw=0.8, label=name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[1, 0].set_title("shaft speeds")
    axes[1, 1].set_title("thrusts")
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_k_sweep(runs: list[dict], path: Path, title: str) -> None:
    ks = [run["k"] for run in runs]
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(ks, [run["rse_steady_mean_m"] for run in runs], "o-", label="steady mean")
    ax.plot(ks, [run["rse_steady_max_m"] for run in runs], "s--", label="steady max")
    ax.set_xscale("log")
    ax.set_xlabel("controller gain k")
    ax.set_ylabel("position error RSE (m)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
