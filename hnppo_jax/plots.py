"""The study's figures, drawn one way for a study folder (:mod:`hnppo_jax.study`) and for the report pages
(``experiments.report``): learning curves with the tasks in sequence, and the mean R matrix.

Matplotlib is imported inside the functions, with the Agg backend, so importing this module costs nothing
and works without a display.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_curves(ax, curves: list[dict], *, per_seed: bool = False, scale: float = 1.0, fontsize: int = 7) -> None:
    """Each task's eval success against policy steps per seed, tasks in sequence: the mean over seeds with a
    band of +- SEM, and with ``per_seed`` each seed as a thin line; a vertical line at each task's end.
    ``curves``: a study's ``curves`` records (``task``, ``env_steps``, ``success`` [seeds][points]);
    ``scale`` divides the step axis (1e6 for millions)."""
    offset = 0.0
    for c in curves:
        steps = (offset + np.asarray(c["env_steps"], np.float64)) / scale
        y = np.asarray(c["success"], np.float64)  # [seeds, points]
        color = f"C{c['task'] % 10}"
        if per_seed:
            for s in range(y.shape[0]):
                ax.plot(steps, y[s], color=color, alpha=0.35, lw=1)
        mean, sem = y.mean(0), y.std(0) / np.sqrt(y.shape[0])
        ax.plot(steps, mean, color=color, lw=1.8, label=f"task {c['task']}")
        ax.fill_between(steps, mean - sem, mean + sem, color=color, alpha=0.2, lw=0)
        if len(steps):
            offset = steps[-1] * scale
            ax.axvline(steps[-1], color="k", lw=0.5, alpha=0.3)
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=fontsize - 1, ncol=6, loc="lower right")


def draw_r_matrix(ax, matrix, tasks, *, fontsize: int = 7):
    """The mean R matrix as a heatmap in [0, 1] with each cell's value written in it; returns the image."""
    m = np.asarray(matrix, np.float64)
    im = ax.imshow(m, vmin=0, vmax=1, cmap="viridis")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=fontsize - 1,
                    color="w" if m[i, j] < 0.5 else "k")
    ticks = [str(t) for t in tasks]
    ax.set_xticks(range(len(ticks)), ticks, fontsize=fontsize)
    ax.set_yticks(range(len(ticks)), ticks, fontsize=fontsize)
    ax.set_xlabel("evaluated task j", fontsize=fontsize)
    return im


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    """Write ``fig`` through a temporary file and a rename, so a killed run never leaves half an image."""
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def study_figures(out: Path, label: str, tasks, seeds, curves: list[dict], R) -> None:
    """A study folder's ``curves.png`` (every seed and their mean) and ``accuracy_matrix.png`` (mean R)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    draw_curves(ax, curves, per_seed=True)
    ax.set_xlabel("policy steps"); ax.set_ylabel("eval success rate")
    ax.set_title(f"{label}: learning curves (seeds {','.join(map(str, seeds))})")
    fig.tight_layout(); save_figure(fig, Path(out) / "curves.png"); plt.close(fig)

    fig, ax = plt.subplots(figsize=(4, 3.5))
    im = draw_r_matrix(ax, np.asarray(R).mean(0), tasks)
    ax.set_ylabel("after training task i")
    ax.set_title(f"{label}: mean R")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout(); save_figure(fig, Path(out) / "accuracy_matrix.png"); plt.close(fig)
