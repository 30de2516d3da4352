"""The paper's figures from run folders: coverage over training and chosen goals.

Figures are drawn on `matplotlib.figure.Figure` objects (no pyplot state, any backend)
and saved as PNG and PDF; `draw_maze` also draws onto a caller's axes."""

from __future__ import annotations

import itertools
import json
from io import BytesIO
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from pcljax import io

#: the per-run evaluation curves of a run folder: metric -> (figure name, axis label)
CURVES = {"coverage": ("coverage", "coverage"),
          "heldout_success": ("heldout", "success on the held-out goals")}


def coverage_curves(run: str | Path, metric: str = "coverage") -> tuple[np.ndarray, np.ndarray]:
    """(steps [N], `metric` [N, seeds]) of a run folder: its coverage, or another per-run
    evaluation curve (`CURVES`) over the records that have it."""
    records = [r for r in io.read_metrics(run) if metric in r]
    return (np.array([r["step"] for r in records]),
            np.array([r[metric] for r in records], dtype=float))


def has_curve(runs: list[Path], metric: str) -> bool:
    """Whether every run folder of `runs` recorded `metric` (older folders have no
    held-out curve)."""
    return all(coverage_curves(run, metric)[0].size for run in runs)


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
    return label if run.name == label else f"{run.name}: {label}"


def coverage_groups(run: Path, metric: str = "coverage"
                    ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, steps, `metric` [N, seeds]) for each hyperparameter variant of a run
    folder's batch (one group when nothing was varied)."""
    steps, coverage = coverage_curves(run, metric)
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


def plot_coverage(runs: list[Path], out: Path, per_seed: bool = True,
                  metric: str = "coverage") -> list[Path]:
    """Coverage (or another curve of `CURVES`) vs env steps: each run's (or variant's)
    mean with its min-max band over seeds, and each seed's own curve; saved as
    `out`/<its figure name>.png/.pdf."""
    fig, ax, colors = coverage_axes()
    groups = [group for run in runs for group in coverage_groups(run, metric)]
    for color, (label, steps, coverage) in zip(colors, groups, strict=False):
        ax.plot(steps, coverage.mean(axis=1), color=color, label=label, marker=point(steps))
        ax.fill_between(steps, coverage.min(axis=1), coverage.max(axis=1), color=color,
                        alpha=0.2)
        if per_seed:
            ax.plot(steps, coverage, color=color, alpha=0.35, linewidth=0.8,
                    marker=point(steps))
    name, label = CURVES[metric]
    return save_coverage(fig, ax, label, out / name)


def curve_figures(runs: list[Path]) -> list[str]:
    """The curves of `CURVES` that every one of `runs` recorded (coverage always)."""
    return ["coverage", *[m for m in CURVES if m != "coverage" and has_curve(runs, m)]]


def point(steps: np.ndarray) -> str | None:
    """The marker of a curve: a dot where it has one evaluation (a line of one point
    draws nothing)."""
    return "o" if len(steps) == 1 else None


def coverage_axes():
    """(figure, axes, colour cycle) of a coverage-against-steps figure."""
    fig = Figure(figsize=(6.4, 4))
    colors = itertools.cycle(matplotlib.rcParams["axes.prop_cycle"].by_key()["color"])
    return fig, fig.subplots(), colors


def save_coverage(fig, ax, ylabel: str, stem: Path) -> list[Path]:
    """Label, bound and save a coverage figure as `stem`.png/.pdf."""
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, stem)


def plot_coverage_intervals(runs: list[Path], out: Path) -> list[Path]:
    """Sample-efficiency curves of run folders (each run's or variant's seeds), as
    `plot_interval_curves`."""
    return plot_interval_curves([group for run in runs for group in coverage_groups(run)],
                                out)


def plot_interval_curves(groups: list[tuple[str, np.ndarray, np.ndarray]],
                         out: Path) -> list[Path]:
    """Sample-efficiency curves: for each (label, steps, coverage [N, seeds]) the IQM
    coverage over its seeds against env steps, with its 95% stratified-bootstrap band
    (`pcljax.stats`; the `stats` extra). Saved as `out`/coverage-iqm.png/.pdf."""
    from pcljax import stats

    fig, ax, colors = coverage_axes()
    for color, (label, steps, coverage) in zip(colors, groups, strict=False):
        if coverage.shape[1] < 2:
            raise ValueError(f"{label}: intervals need at least 2 seeds")
        iqm, band = stats.iqm_curve(coverage)
        ax.plot(steps, iqm, color=color, label=f"{label} ({coverage.shape[1]} seeds)",
                marker=point(steps))
        ax.fill_between(steps, band[0], band[1], color=color, alpha=0.2)
    return save_coverage(fig, ax, "coverage: IQM over seeds, 95% CI", out / "coverage-iqm")


def chosen_goals(run: Path) -> np.ndarray:
    """The goals of every episode that ended over the run folder (each chosen at its
    episode's start), all its runs (seeds and `vary` combinations) pooled: [N, G]."""
    goals = [g for r in io.read_metrics(run) for seed in r["chosen_goals"] for g in seed]
    return np.asarray(goals, dtype=float)


def plot_goals(run: Path, stem: Path) -> list[Path]:
    """Histogram (1-D goals) or 2-D map (maze goals) of the chosen goals, saved as
    `stem`.png/.pdf (`pcljax train` uses RUN/goals)."""
    goals = chosen_goals(run)
    fig = Figure(figsize=(5, 4))
    ax = fig.subplots()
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
    return save(fig, stem)


def is_maze(env) -> bool:
    """Whether `draw_maze` can draw the env: a point maze (walls as cells) or a toy
    maze (walls as segments)."""
    return hasattr(env, "layout") or hasattr(env, "wall_segments")


def draw_maze(ax, env) -> None:
    """The walls of a maze, axes equal: a toy maze's segments (any env with
    `wall_segments`) as lines, a point maze's cells (any env with `layout`, `cell_to_xy`
    and `maze_size_scaling`) as grey squares."""
    if hasattr(env, "wall_segments"):
        for (x0, y0), (x1, y1) in env.wall_segments():
            ax.plot([x0, x1], [y0, y1], color="0.25", linewidth=2, solid_capstyle="round")
        ax.set_xlim(env.goal_low[0] - 0.1, env.goal_high[0] + 0.1)
        ax.set_ylim(env.goal_low[1] - 0.1, env.goal_high[1] + 0.1)
        ax.set_aspect("equal")
        return
    walls = np.argwhere(np.array([[cell == 1 for cell in row] for row in env.layout]))
    size = env.maze_size_scaling
    for x, y in env.cell_to_xy(walls):
        ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size,
                                   color="0.55", linewidth=0))
    half_w, half_h = env.cols * size / 2, env.rows * size / 2
    ax.set_xlim(-half_w, half_w)
    ax.set_ylim(-half_h, half_h)
    ax.set_aspect("equal")


def plot_trajectories(env, goals: np.ndarray, paths: np.ndarray, success: np.ndarray,
                      stem: Path, title: str = "") -> list[Path]:
    """Evaluation episodes: achieved goals over time. A maze draws the paths [T, N, 2]
    over its walls, each ending at a cross (success: green) with its goal as a circle
    of the success tolerance; 1-D goals draw the achieved goal against the step."""
    _, goal_index = np.unique(goals, axis=0, return_inverse=True)  # attempts share a colour
    palette = matplotlib.colormaps["tab20"](np.linspace(0, 1, goal_index.max() + 2)[:-1])
    colors = palette[goal_index.reshape(-1)]
    outcome = np.where(success > 0, "tab:green", "tab:red")
    if goals.shape[1] == 2 and is_maze(env):
        fig = Figure(figsize=(6, 6))
        ax = fig.subplots()
        draw_maze(ax, env)
        for n, goal in enumerate(goals):
            ax.plot(paths[:, n, 0], paths[:, n, 1], color=colors[n], linewidth=0.9)
            ax.plot(*paths[0, n], "o", color="k", markersize=2)
            ax.plot(*paths[-1, n], "x", color=outcome[n], markersize=5)
            ax.add_patch(Circle(goal, env.success_tolerance, fill=False, color=colors[n]))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    else:
        fig = Figure(figsize=(7, 4))
        ax = fig.subplots()
        for n, goal in enumerate(goals):
            ax.plot(paths[:, n, 0], color=colors[n], linewidth=0.9)
            ax.axhline(goal[0], color=colors[n], linestyle="--", linewidth=0.6)
            ax.plot(paths.shape[0] - 1, paths[-1, n, 0], "x", color=outcome[n])
        ax.set_xlabel("step")
        ax.set_ylabel("achieved goal")
    ax.set_title(title or f"evaluation episodes: {int(success.sum())} of {len(goals)} "
                 "succeeded", fontsize=9)
    fig.tight_layout()
    return save(fig, stem)


def evaluation_closest(run: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(steps [T], closest holds [T, runs, episodes]) of the evaluations of a run folder
    that recorded their episodes (folders from before the records: empty arrays)."""
    records = [r for r in io.read_metrics(run) if "evaluation" in r]
    closest = np.array([r["evaluation"]["closest"] for r in records], dtype=float)
    return np.array([r["step"] for r in records]), closest


def plot_closest_holds(closest: np.ndarray, steps: np.ndarray, goals: np.ndarray,
                       tolerance: float, stem: Path, title: str) -> list[Path]:
    """Each goal's closest hold over tolerance against `steps`, one panel per run, from
    `closest` [runs, T, goals] (the best of a goal's attempts): below the dashed line at
    1 the goal succeeded. Saved as `stem`.png/.pdf."""
    runs = closest.shape[0]
    fig = Figure(figsize=(3.2 * runs + 1.2, 3.4))
    axes = np.atleast_1d(fig.subplots(1, runs, sharey=True, squeeze=False)[0])
    colors = matplotlib.colormaps["coolwarm"](np.linspace(0, 1, len(goals)))
    for run, ax in enumerate(axes):
        for goal, color in zip(range(len(goals)), colors, strict=True):
            ax.plot(steps, closest[run, :, goal] / tolerance, color=color, linewidth=0.9,
                    label=f"{np.ravel(goals[goal])[0]:.2g}" if len(goals) <= 12 else None)
        ax.axhline(1.0, color="black", linestyle="--", linewidth=0.8)
        ax.set_yscale("log")
        ax.set_title(f"run {run}", fontsize=9)
        ax.set_xlabel("env steps" if steps.dtype.kind == "i" and steps.max() > 1000
                      else "update")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("closest hold / tolerance")
    if len(goals) <= 12:
        axes[-1].legend(fontsize=6, title="goal", title_fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save(fig, stem)


def plot_task(env, stem: Path, samples: int = 500, title: str = "") -> list[Path]:
    """A maze task: its walls, `samples` starts (`env.reset`) and desired goals
    (`sample_desired_goal`) as dots, and the evaluation goals as crosses, saved as
    `stem`.png/.pdf (docs/figures/toy_maze.png)."""
    import jax

    keys = jax.random.split(jax.random.key(0), samples)
    starts = np.asarray(jax.jit(jax.vmap(env.reset))(keys).obs)[:, :2]
    desired = np.asarray(jax.jit(jax.vmap(env.sample_desired_goal))(keys))
    fig = Figure(figsize=(5.5, 5.5))
    ax = fig.subplots()
    draw_maze(ax, env)
    ax.plot(*starts.T, ".", color="tab:green", markersize=2, label="starts")
    ax.plot(*desired.T, ".", color="tab:red", markersize=2, label="desired goals")
    ax.plot(*env.eval_goals().T, "x", color="k", markersize=4, label="evaluation goals")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=3)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save(fig, stem)


def figure_paths(stem: Path) -> list[Path]:
    """The PNG and PDF a figure named `stem` is saved as."""
    return [stem.with_suffix(".png"), stem.with_suffix(".pdf")]


def save(fig, stem: Path) -> list[Path]:
    """Write `fig` as `stem`.png and `stem`.pdf, each whole or not at all (a full disk
    leaves the previous file); return their paths."""
    paths = figure_paths(Path(stem))
    for path in paths:
        image = BytesIO()
        fig.savefig(image, format=path.suffix[1:], dpi=150)
        io.write_atomic(path, image.getvalue())
    return paths
