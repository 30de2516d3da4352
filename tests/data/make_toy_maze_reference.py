"""Record mrl's own 2-D point maze as the reference of `envs.toy_maze`.

    git clone https://github.com/spitis/mrl /tmp/mrl
    python tests/data/make_toy_maze_reference.py --mrl /tmp/mrl

loads mrl's `envs/sibrivalry/toy_maze/mazes.py` from that clone (a work tree or a bare
git directory; its code is read at run time, never copied here) with a stand-in for
the one thing it takes from gym (`gym.utils.seeding.np_random`, a seeded
`numpy.random.RandomState`), and writes `toy_maze_reference.npz` beside this script:

- per layout (`square_large`, mrl's `mazes_dict["square_large"]`; `umaze_2`, its
  `make_u_maze(2)`): mrl's wall segments `<layout>/walls` [N, 4] (x0, x1, y0, y1);
- per layout, episodes of 50 uniform random actions in [-0.95, 0.95]^2 through
  `Maze.move` (what `PointMaze2D.step` calls): `<layout>/actions` [E, 50, 2],
  `<layout>/positions` [E, 51, 2] (the start first), `<layout>/goals` [E, 2] (mrl's
  `sample_goal(min_wall_dist=0.175)`, as `PointMaze2D.reset`), and the repulsions off
  the walls each step met, in order, `<layout>/repulsions` [E, 50, 3] (0.01 rand() each;
  NaN where fewer walls were met).
  Half of `square_large`'s episodes start from mrl's `sample_start` (the origin cell),
  half from a uniform point in a uniform cell, so that the walls of the whole maze are
  met; `umaze_2`'s all start from `sample_start`;
- `square_large/starts` and `square_large/desired` [1000, 2]: draws of `sample_start`
  and of `sample_goal(min_wall_dist=0.175)`, for the support of both distributions;
- `square_large/corner_*`: full diagonal moves (0.95 in float32 on each axis) at every
  grid corner of `square_large`, from starts `CORNER_OFFSETS` short of it on each axis
  (float32 values, so that float32 and float64 moves start alike), where float32
  rounding near a line matters: `corner_xy`, `corner_delta`, `corner_repulsions` (as
  above) and `corner_next` [N, 2]; `corner_tie` [N] marks the moves that meet the
  corner exactly (the same fraction of the move on both axes), where mrl's point lands
  on a line;
- `mrl_commit`, the commit of the clone.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np

MAZES = "envs/sibrivalry/toy_maze/mazes.py"
STEPS = 50
ACTION_RANGE = 0.95
#: mrl's desired-goal clearance of its square mazes (maze_env.py: 0.025 + dist_threshold)
GOAL_CLEARANCE = 0.175
MAX_REPULSIONS = 3
#: `Maze.move`'s repulsion off a wall: rand() times this
REPULSION = 0.01
#: how far short of a corner the corner moves start, on each axis (every pair)
CORNER_OFFSETS = (2.0**-21, 3 * 2.0**-20, 9 * 2.0**-21, 2.0**-18, 1e-3, 0.125)


def git(mrl: Path, *args: str) -> str:
    """A git command in the clone `mrl` (a work tree or a bare git directory)."""
    where = ["-C", str(mrl)] if (mrl / ".git").exists() else [f"--git-dir={mrl}"]
    return subprocess.run(["git", *where, *args], check=True, capture_output=True,
                          text=True).stdout


def load_mazes(mrl: Path) -> types.ModuleType:
    """mrl's mazes module, run from the clone's HEAD."""
    seeding = types.ModuleType("gym.utils.seeding")
    seeding.np_random = lambda seed=None: (np.random.RandomState(seed), seed)
    utils = types.ModuleType("gym.utils")
    utils.seeding = seeding
    gym = types.ModuleType("gym")
    gym.utils = utils
    sys.modules.update({"gym": gym, "gym.utils": utils, "gym.utils.seeding": seeding})
    module = types.ModuleType("mrl_toy_maze_mazes")
    exec(compile(git(mrl, "show", f"HEAD:{MAZES}"), MAZES, "exec"), module.__dict__)
    return module


class RecordedRandom:
    """mrl's maze random state, keeping every `rand()` it hands out (the repulsions)."""

    def __init__(self, random: np.random.RandomState):
        self.random, self.drawn = random, []

    def rand(self):
        value = self.random.rand()
        self.drawn.append(float(value))
        return value

    def __getattr__(self, name):
        return getattr(self.random, name)

    def move(self, maze, xy, delta, repulsions: np.ndarray) -> tuple[float, float]:
        """mrl's `maze.move` of `xy` by `delta`, the repulsions it drew written into
        `repulsions` [MAX_REPULSIONS] (left as they are past the walls it met)."""
        self.drawn = []
        following = maze.move(tuple(xy), tuple(delta))
        repulsions[:len(self.drawn)] = REPULSION * np.asarray(self.drawn)
        return following


@contextlib.contextmanager
def recording(maze) -> Iterator[RecordedRandom]:
    """mrl's maze with its random state recorded (`RecordedRandom`) meanwhile."""
    recorded = RecordedRandom(maze.np_random)
    maze.np_random = recorded
    try:
        yield recorded
    finally:
        maze.np_random = recorded.random


def episodes(maze, starts: list[tuple[float, float]], rng: np.random.Generator) -> dict:
    """Random-action episodes from `starts` through mrl's `Maze.move`."""
    actions = rng.uniform(-ACTION_RANGE, ACTION_RANGE, (len(starts), STEPS, 2))
    positions = np.zeros((len(starts), STEPS + 1, 2))
    repulsions = np.full((len(starts), STEPS, MAX_REPULSIONS), np.nan)
    goals = np.zeros((len(starts), 2))
    with recording(maze) as recorded:
        for e, start in enumerate(starts):
            goals[e] = maze.sample_goal(min_wall_dist=GOAL_CLEARANCE)
            positions[e, 0] = xy = start
            for t in range(STEPS):
                positions[e, t + 1] = xy = recorded.move(maze, xy, actions[e, t],
                                                         repulsions[e, t])
    return {"actions": actions, "positions": positions, "goals": goals,
            "repulsions": repulsions}


def moves(maze, xy: np.ndarray, delta: np.ndarray) -> dict:
    """Single moves through mrl's `Maze.move`, with the repulsions each drew."""
    following = np.zeros_like(xy)
    repulsions = np.full((len(xy), MAX_REPULSIONS), np.nan)
    with recording(maze) as recorded:
        for i in range(len(xy)):
            following[i] = recorded.move(maze, xy[i], delta[i], repulsions[i])
    return {"next": following, "repulsions": repulsions}


def corner_moves(width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts, moves, whether each meets its corner exactly) of full diagonal moves into
    every grid corner of a width x height maze, from `CORNER_OFFSETS` short of it."""
    step = float(np.float32(ACTION_RANGE))
    starts, deltas = [], []
    for cx in np.arange(width + 1) - 0.5:
        for cy in np.arange(height + 1) - 0.5:
            for sx in (-1.0, 1.0):
                for sy in (-1.0, 1.0):
                    for ox in CORNER_OFFSETS:
                        for oy in CORNER_OFFSETS:
                            starts.append((cx - sx * ox, cy - sy * oy))
                            deltas.append((sx * step, sy * step))
    xy = np.asarray(starts).astype(np.float32).astype(np.float64)
    delta = np.asarray(deltas)
    keep = np.all((xy > -0.5) & (xy < np.array([width, height]) - 0.5), axis=1)
    xy, delta = xy[keep], delta[keep]
    line = np.round(xy) + 0.5 * np.sign(delta)
    r = (line - xy) / delta
    crosses = np.round(xy + delta) != np.round(xy)
    return xy, delta, crosses.all(axis=1) & (r[:, 0] == r[:, 1])


def walls(maze) -> np.ndarray:
    """mrl's wall segments as rows (x0, x1, y0, y1), sorted."""
    return np.asarray(sorted(x + y for x, y in maze._walls), np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mrl", type=Path, required=True, help="a clone of spitis/mrl")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=40,
                        help="episodes of square_large (umaze_2: a quarter as many)")
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).with_name("toy_maze_reference.npz"))
    args = parser.parse_args()
    mazes = load_mazes(args.mrl)
    rng = np.random.default_rng(args.seed)
    data = {"mrl_commit": np.array(git(args.mrl, "rev-parse", "HEAD").strip())}
    large = mazes.mazes_dict["square_large"]["maze"]
    small = mazes.make_u_maze(2)
    for maze in (large, small):
        maze.seed(args.seed)
    cells = [segment["loc"] for segment in large._segments.values()]
    half = args.episodes // 2
    anywhere = [tuple(np.asarray(cells[rng.integers(len(cells))])
                      + rng.uniform(-0.45, 0.45, 2)) for _ in range(args.episodes - half)]
    layouts = {
        "square_large": (large, [large.sample_start() for _ in range(half)] + anywhere),
        "umaze_2": (small, [small.sample_start() for _ in range(args.episodes // 4)]),
    }
    for name, (maze, starts) in layouts.items():
        data[f"{name}/walls"] = walls(maze)
        for key, value in episodes(maze, starts, rng).items():
            data[f"{name}/{key}"] = value
    data["square_large/starts"] = np.asarray([large.sample_start() for _ in range(1000)])
    data["square_large/desired"] = np.asarray(
        [large.sample_goal(min_wall_dist=GOAL_CLEARANCE) for _ in range(1000)])
    xy, delta, tie = corner_moves(10, 10)
    corner = moves(large, xy, delta)
    data.update({"square_large/corner_xy": xy, "square_large/corner_delta": delta,
                 "square_large/corner_repulsions": corner["repulsions"],
                 "square_large/corner_next": corner["next"], "square_large/corner_tie": tie})
    np.savez_compressed(args.out, **data)
    steps = sum(data[f"{name}/actions"].shape[0] * STEPS for name in layouts)
    contacts = sum(int(np.isfinite(data[f"{name}/repulsions"][..., 0]).sum()) for name in layouts)
    print(f"wrote {args.out}: {steps} steps, {contacts} with a wall contact")


if __name__ == "__main__":
    main()
