"""Learning-curve figures of training runs read by :mod:`loco_warp.runs` (scripts/plot.py)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .runs import CURVES


def mean_band(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and population std of several ``(x, y)`` curves on the union of their x within the range they all
    cover (linear interpolation); one curve comes back as is, with std 0."""
    if len(series) == 1:
        x, y = series[0]
        return x, y, np.zeros_like(y)
    lo = max(float(x[0]) for x, _ in series)
    hi = min(float(x[-1]) for x, _ in series)
    grid = np.unique(np.concatenate([x[(x >= lo) & (x <= hi)] for x, _ in series]))
    if grid.size == 0:  # no common range: fall back to the longest curve
        x, y = max(series, key=lambda s: s[0].size)
        return x, y, np.zeros_like(y)
    ys = np.stack([np.interp(grid, x, y) for x, y in series])
    return grid, ys.mean(0), ys.std(0)


PLOT_AXES = ("env_steps", "wall_clock", "iterations")
"""The x axes :func:`plot_curves` draws: env-steps, wall-clock, and PPO iterations (env-steps / the run's
samples per iteration, so runs of different env counts line up by updates; a chained run counts with its first
segment's env count)."""


def curve_x(run: dict, tag: str, axis: str) -> np.ndarray:
    """The x values of ``run``'s curve ``tag`` on ``axis``: env-steps, wall-clock seconds, or PPO iterations
    (1, 2, ...: env-steps / the run's samples per iteration)."""
    if axis not in PLOT_AXES:
        raise ValueError(f"axis '{axis}' is not one of {', '.join(PLOT_AXES)}")
    steps, secs, _ = run["curves"][tag]
    if axis == "wall_clock":
        return secs
    return steps / run["per_iteration"] if axis == "iterations" else steps


def plot_curves(groups: dict[str, list[dict]], axis: str, path: str) -> None:
    """One PNG with a panel per :data:`CURVES` tag against ``axis`` (one of :data:`PLOT_AXES`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tmax = max((float(c[1][-1]) for rs in groups.values() for r in rs for c in r["curves"].values()), default=0.0)
    scale, unit = (3600.0, "h") if tmax > 7200 else (60.0, "min") if tmax > 120 else (1.0, "s")
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    for ax, (tag, title) in zip(axes.flat, CURVES.items(), strict=True):
        for i, (label, runs) in enumerate(groups.items()):
            series = [(curve_x(r, tag, axis), r["curves"][tag][2]) for r in runs if tag in r["curves"]]
            if not series:
                continue
            x, mean, std = mean_band(series)
            x = x / scale if axis == "wall_clock" else x
            color = f"C{i % 10}"
            n = len(series)
            ax.plot(x, mean, color=color, marker="." if x.size < 30 else None,
                    label=f"{label} ({n} runs)" if n > 1 else label)
            if n > 1:
                ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.25, linewidth=0)
        ax.set_title(title)
        ax.set_xlabel({"env_steps": "env-steps", "iterations": "PPO iterations"}.get(axis, f"wall-clock [{unit}]"))
        ax.grid(alpha=0.3)
        if not ax.get_lines():
            ax.text(0.5, 0.5, f"no '{tag}' logged", ha="center", va="center", transform=ax.transAxes)
    # One legend for the four panels, below them: per-panel legends of long run names squeeze the panels.
    handles = {}
    for ax in axes.flat:
        for line in ax.get_lines():
            handles.setdefault(line.get_label(), line)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="outside lower center", fontsize=8,
                   ncols=1 if max(map(len, handles)) > 60 else 2)
    fig.savefig(path, dpi=110)
    plt.close(fig)
