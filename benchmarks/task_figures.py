"""The pictures of the tasks page (docs/tasks.md): every maze's layout with its start
and goal cells, and the DC motor's speed response to held voltages.

    python -m benchmarks.task_figures docs/figures/tasks

writes `mazes.png` and `dc-motor.png` into the folder. The mazes are drawn from their
layouts (`envs.maze_layouts`), the motor's response is stepped through the env itself
(`envs.make("dc_motor", start_at_rest=True)`) under both of its dynamics.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

import envs  # noqa: E402
from envs.maze_layouts import LAYOUTS, parse_layout  # noqa: E402

#: fractions of full voltage held from rest, and the env steps drawn
VOLTAGES = (1.0, 0.5, -0.25)
STEPS = 40


def draw_layout(ax, name: str) -> None:
    """One maze in cell units, row 0 at the top: walls, goal cells, start cells."""
    cells = parse_layout(LAYOUTS[name])
    rows, cols = len(LAYOUTS[name]), len(LAYOUTS[name][0])
    for kind, colour in ((cells.walls, "0.25"), (cells.goals, "tab:orange")):
        for i, j in kind:
            ax.add_patch(Rectangle((j, rows - 1 - i), 1, 1, color=colour, lw=0))
    starts = np.asarray(cells.resets)
    ax.plot(starts[:, 1] + 0.5, rows - 0.5 - starts[:, 0], "o", color="tab:blue",
            ms=max(1.5, 40 / max(rows, cols)))
    ax.set(xlim=(0, cols), ylim=(0, rows), aspect="equal", xticks=[], yticks=[])
    ax.set_title(f"{name}: {rows} x {cols}, {len(starts)} start, {len(cells.goals)} goal "
                 "cells", fontsize=8)


def plot_mazes(out: Path) -> Path:
    """All registered mazes in one figure."""
    names = list(LAYOUTS)
    fig, axes = plt.subplots(2, (len(names) + 1) // 2, figsize=(12, 7))
    for ax, name in zip(axes.flat, names, strict=False):
        draw_layout(ax, name)
    for ax in axes.flat[len(names):]:
        ax.axis("off")
    fig.legend(handles=[Patch(color="0.25", label="wall"),
                        Patch(color="tab:orange", label="goal cell"),
                        plt.Line2D([], [], marker="o", ls="", color="tab:blue",
                                   label="start cell")],
               loc="lower center", ncol=3, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1), h_pad=2)
    path = out / "mazes.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def speed_response(dynamics: str, action: float) -> np.ndarray:
    """The normalised speed over `STEPS` env steps of one held action, from rest."""
    env = envs.make("dc_motor", start_at_rest=True, dynamics=dynamics,
                    episode_length=STEPS + 1)
    state = env.reset_with_goal(jax.random.key(0), jnp.zeros(1))

    def step(state, _):
        state = env.step(state, jnp.full((1,), action))
        return state, env.achieved_goal(state.obs)[0]

    _, speeds = jax.lax.scan(step, state, None, length=STEPS)
    return np.concatenate([[0.0], np.asarray(speeds)])


def plot_motor(out: Path) -> Path:
    """The motor's speed under held voltages, both dynamics side by side."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    titles = {"exact": "exact (zero-order hold, the default)",
              "gym_dcmotor": "gym_dcmotor (the authors' RK45 step)"}
    for ax, (dynamics, title) in zip(axes, titles.items(), strict=True):
        for action in VOLTAGES:
            ax.plot(np.arange(STEPS + 1), speed_response(dynamics, action),
                    label=f"{action * 24:+.0f} V held")
        ax.set(title=title, xlabel="env step (0.5 s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("speed / full-voltage speed")
    axes[0].legend(loc="center right")
    fig.tight_layout()
    path = out / "dc-motor.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="folder for the PNGs")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for path in (plot_mazes(args.out), plot_motor(args.out)):
        print(path)


if __name__ == "__main__":
    main()
