"""Thesis-style figures (Chin 2017, Figs. 4.2–4.7) as PNG files, shared by `lab experiment`,
the live run and `lab report`.

- overhead view: the desired path, the box centre's path and both robots' paths, start (circle)
  and end (square) marks, and triangles at one common instant to show the robots behind the box;
- crosstrack against time (negative: box centre right of the path);
- desired and measured plate force per robot, one panel each.

Uses matplotlib's non-interactive Agg backend; writes only the file it is given.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

ROBOT_COLOURS = ("tab:blue", "tab:orange")  # robot1, robot2


def _xy(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must be N×2 (x, y), got shape {arr.shape}")
    return arr


def _save(fig, png_path) -> Path:
    path = Path(png_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def overhead_figure(path_xy, box_xy, robot1_xy, robot2_xy, png_path, title: str = "Overhead view") -> Path:
    """Overhead paths (thesis Figs. 4.2 / 4.5). ``path_xy`` is the desired path sampled as N×2
    (or a list of such arrays, one per piece); the others are N×2 tracks in metres."""
    several = isinstance(path_xy, (list, tuple)) and len(path_xy) > 0 and np.ndim(path_xy[0]) == 2
    pieces = list(path_xy) if several else [path_xy]
    box, r1, r2 = _xy(box_xy, "box_xy"), _xy(robot1_xy, "robot1_xy"), _xy(robot2_xy, "robot2_xy")
    fig, ax = plt.subplots(figsize=(7, 6))
    for i, piece in enumerate(pieces):
        p = _xy(piece, "path_xy")
        ax.plot(p[:, 0], p[:, 1], "k--", lw=1.2, label="desired path" if i == 0 else None)
    for track, label, colour in ((box, "box centre", "tab:green"), (r1, "robot 1", ROBOT_COLOURS[0]),
                                 (r2, "robot 2", ROBOT_COLOURS[1])):
        if len(track) == 0:
            continue
        ax.plot(track[:, 0], track[:, 1], color=colour, lw=1.4, label=label)
        ax.plot(*track[0], "o", color=colour, ms=7)
        ax.plot(*track[-1], "s", color=colour, ms=7)
        mid = track[len(track) // 2]
        ax.plot(*mid, "^", color=colour, ms=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.text(0.01, 0.01, "○ start  □ end  △ same instant", transform=ax.transAxes, fontsize=8, alpha=0.7)
    return _save(fig, png_path)


def crosstrack_figure(t, crosstrack_m, png_path, title: str = "Crosstrack error", band_m: float | None = 0.3) -> Path:
    """Crosstrack against time (thesis Figs. 4.3 / 4.6); the settle band as a shaded strip."""
    t, e = np.asarray(t, dtype=float), np.asarray(crosstrack_m, dtype=float)
    fig, ax = plt.subplots(figsize=(7, 3.2))
    if band_m:
        ax.axhspan(-band_m, band_m, color="tab:green", alpha=0.12, label=f"±{band_m} m")
    ax.plot(t, e, color="tab:red", lw=1.2, label="crosstrack")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("crosstrack (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, png_path)


def force_figure(t, desired_n, measured_n, png_path, title: str = "Force plate responses") -> Path:
    """Desired and measured force, robot 1 on top, robot 2 below (thesis Figs. 4.4 / 4.7).
    ``desired_n`` and ``measured_n`` are N×2 on the time base ``t``."""
    t = np.asarray(t, dtype=float)
    fd, fm = np.asarray(desired_n, dtype=float), np.asarray(measured_n, dtype=float)
    for name, arr in (("desired_n", fd), ("measured_n", fm)):
        if arr.ndim != 2 or arr.shape != (t.size, 2):
            raise ValueError(f"{name} must be N×2 on the time base, got {arr.shape} for {t.size} times")
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, fm[:, i], color=ROBOT_COLOURS[i], lw=1.0, label="measured")
        ax.plot(t, fd[:, i], "k--", lw=1.2, label="desired")
        ax.set_ylabel(f"robot {i + 1} force (N)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title)
    return _save(fig, png_path)
