"""Field maps in the style of the paper's Figure 8: sensors with their communication range,
UAV tracks coloured per UAV, start triangles and end crosses. Used by eval, plan, fly and replay."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402

from sim.channel import max_link_horizontal_m  # noqa: E402
from sim.scenario import Scenario  # noqa: E402

UAV_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def uav_colour(k: int) -> str:
    return UAV_COLOURS[k % len(UAV_COLOURS)]


def draw_field(ax: Axes, scenario: Scenario) -> None:
    """The field square, the sensors and their communication range (dashed circles)."""
    size = scenario.field_size_m
    radius = max_link_horizontal_m(scenario.radio)
    ax.add_patch(plt.Rectangle((0, 0), size, size, fill=False, edgecolor="black", linewidth=1.0))
    for n, (x, y) in enumerate(scenario.sensor_xy_m):
        ax.add_patch(plt.Circle((x, y), radius, fill=False, linestyle="--", edgecolor="grey", linewidth=0.6, alpha=0.6))
        ax.plot(x, y, "o", color="black", markersize=5)
        ax.annotate(str(n), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlim(-5, size + 5)
    ax.set_ylim(-5, size + 5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")


def draw_tracks(ax: Axes, tracks_xy_m: Sequence[np.ndarray], labels: Sequence[str] | None = None) -> None:
    """One polyline per UAV ([T, 2] each), a triangle at its start and a cross at its end."""
    drawn = False
    for k, track in enumerate(tracks_xy_m):
        track = np.asarray(track)
        if len(track) == 0:
            continue
        colour = uav_colour(k)
        label = labels[k] if labels else f"UAV {k}"
        ax.plot(track[:, 0], track[:, 1], "-", color=colour, linewidth=1.4, label=label)
        ax.plot(track[0, 0], track[0, 1], "^", color=colour, markersize=9)
        ax.plot(track[-1, 0], track[-1, 1], "x", color=colour, markersize=9, markeredgewidth=2)
        drawn = True
    if drawn:
        ax.legend(loc="upper right", fontsize=8)


def save_trajectory_plot(scenario: Scenario, tracks_xy_m: Sequence[np.ndarray], path: str | Path, title: str) -> Path:
    """A one-panel Figure-8-style map written to `path` (PNG); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 7))
    draw_field(ax, scenario)
    draw_tracks(ax, tracks_xy_m)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
