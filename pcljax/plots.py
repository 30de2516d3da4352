"""The paper's figures from run folders: coverage over training and chosen goals."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pcljax import io  # noqa: E402


def coverage_curves(run: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(steps [N], coverage [N, seeds]) of a run folder."""
    records = io.read_metrics(run)
    return (np.array([r["step"] for r in records]),
            np.array([r["coverage"] for r in records], dtype=float))


def run_label(run: Path) -> str:
    """The folder's name and its curriculum (strategy, adaptive quantiles)."""
    config = run / io.CONFIG_FILE
    if not config.exists():
        return run.name
    c = json.loads(config.read_text())
    label = c["curriculum"]
    if label == "pcl":
        adaptive = ", adaptive" if c["pcl"]["adaptive_quantiles"] else ""
        label += f" ({c['pcl']['strategy']}{adaptive})"
    return f"{run.name}: {label}"


def coverage_groups(run: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, steps, coverage [N, seeds]) for each hyperparameter variant of a run
    folder's batch (one group when nothing was varied)."""
    steps, coverage = coverage_curves(run)
    label = run_label(run)
    table = io.read_runs(run)
    if not table or not table[0]["vary"]:
        return [(label, steps, coverage)]
    seeds = sum(entry["vary"] == table[0]["vary"] for entry in table)
    groups = []
    for first in range(0, len(table), seeds):  # variant-major: `seeds` runs per variant
        setting = ", ".join(f"{name}={value:g}" for name, value in table[first]["vary"].items())
        groups.append((f"{label} {setting}", steps, coverage[:, first:first + seeds]))
    return groups


def plot_coverage(runs: list[Path], out: Path, per_seed: bool = True) -> list[Path]:
    """Coverage vs env steps: each run's (or variant's) mean with its min-max band over
    seeds, and each seed's own curve."""
    fig, ax = plt.subplots(figsize=(6.4, 4))
    groups = [group for run in runs for group in coverage_groups(run)]
    colors = itertools.cycle(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    for color, (label, steps, coverage) in zip(colors, groups, strict=False):
        ax.plot(steps, coverage.mean(axis=1), color=color, label=label)
        ax.fill_between(steps, coverage.min(axis=1), coverage.max(axis=1), color=color,
                        alpha=0.2)
        if per_seed:
            ax.plot(steps, coverage, color=color, alpha=0.35, linewidth=0.8)
    ax.set_xlabel("env steps")
    ax.set_ylabel("coverage")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, out / "coverage")


def chosen_goals(run: Path) -> np.ndarray:
    """Every goal chosen at an episode start over the run folder, all its runs (seeds
    and `vary` combinations) pooled: [N, G]."""
    goals = [g for r in io.read_metrics(run) for seed in r["chosen_goals"] for g in seed]
    return np.asarray(goals, dtype=float)


def plot_goals(run: Path, out: Path) -> list[Path]:
    """Histogram (1-D goals) or 2-D map (maze goals) of the chosen goals."""
    goals = chosen_goals(run)
    fig, ax = plt.subplots(figsize=(5, 4))
    if goals.size == 0:
        ax.text(0.5, 0.5, "no goals recorded", ha="center")
    elif goals.shape[1] == 1:
        ax.hist(goals[:, 0], bins=50, color="tab:blue")
        ax.set_xlabel("goal")
        ax.set_ylabel("episodes")
    else:
        h = ax.hist2d(goals[:, 0], goals[:, 1], bins=60, cmap="viridis", cmin=1)
        fig.colorbar(h[3], ax=ax, label="episodes")
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    ax.set_title(f"chosen goals: {run_label(run)}", fontsize=9)
    fig.tight_layout()
    return save(fig, out / "goals")


def save(fig, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=150)
    plt.close(fig)
    return paths
