"""MEGA's 2-D point maze (Pitis et al., ICML 2020; spitis/mrl
`envs/sibrivalry/toy_maze/`: `PointMaze2D` on the maze `square_large`) in pure JAX.

A point moves on a grid of unit cells whose walls are line segments on the cells'
edges; the cell named (x, y) is the square of side 1 centred on (x, y). An action
a in [-1, 1]^2 moves the point by 0.95 a (mrl's action space [-0.95, 0.95]^2) unless a
wall is in the way. The rule is mrl's `Maze.move`: a move c -> c + d that crosses a
wall stops at the first wall it meets, backs off by a repulsion drawn uniformly from
[0, 0.01) along the wall's normal, and carries the rest of the move on along the wall
(the component parallel to it), which may meet a wall in turn; after three such stops
a move ends on the wall it meets. Lines are found as mrl finds them, to the same
floating-point rules: the cell of a point is `round(x), round(y)` (half to even), the
move crosses a grid line where that cell changes, and the cell before a crossing at
fraction r of the move is that of c + 0.999 r d (so, as in mrl, a diagonal move that
crosses two lines within 0.001 of a cell's corner may slip past it). Moves are shorter
than a cell, so a move crosses at most one line per axis; a loop of four sub-moves, each
a few array lookups, reproduces mrl's recursion without branches or data-dependent
lengths. Guards keep float32 on mrl's float64 path (float64 reproduces mrl's recorded
steps to 1e-15, float32 its full 45-degree moves into every corner from within
float32's resolution of the lines to 1e-5): the cell before a crossing is found from
the two axes' fractions (what c + 0.999 r d gives in exact arithmetic, but not in float32 within
~1e-4 of a line), and a stopped point stays on the near side of every line it has not
crossed, even where the repulsion is below float32's resolution. One departure: a move
that meets a walled corner exactly (the same fraction on both axes) stops there, where
mrl's point lands on the other line and may be rounded through the wall, out of the
maze at corners of its top and right walls; in float64 such a tie has probability 0,
in float32 it comes up to about once in 1e4 pushes into a corner. (Before these
guards, float32 let trained agents out of the maze: docs/results.md.)

The task (mrl's `PointMaze2D`): 50-step episodes; observation and achieved goal are
the position (x, y); success when the distance to the goal is below 0.15; the start is
uniform in the start cell (the origin) at least 0.05 from its walls, and the desired
goal is uniform in the desired cell (the far cell (9, 9) of `square_large`) at least
0.175 from its walls (mrl's `sample_goal(min_wall_dist=0.025 + 0.15)`; open sides need
no clearance), each drawn by
mrl's rejection rule: a point is kept if a move of the clearance towards its nearest
corner meets no wall. The base class ends an episode at success unless the option
`end_at_success` is off; mrl's MEGA runs (`--first_visit_succ`) count a training
episode a success at its first visit and run it on to its 50 steps.

Goals: the goal space is the free cells (each uniform inside its bounds; for a full
grid such as `square_large`, the whole box), what a curriculum proposes from; the
desired goals are the task's (`sample_desired_goal`), which `uniform` trains on and
the evaluation measures, on a fixed set of 9 points in each desired cell (offsets
-0.25, 0, 0.25 from its centre on each axis, all inside the desired distribution).

Layouts are data (`LAYOUTS`): a drawing in text, one line per horizontal edge line and
one per row of cells, top row first (the largest y). Corners are "+"; an edge is "-"
or "|" where it is a wall, " " where it is open; a cell is " " (free), "S" (a start
cell), "G" (a desired-goal cell) or "#" (not part of the maze, walled off). The maze
`square_large` is mrl's `segments_crazy` (a 10 x 10 grid whose cells form a spanning
tree), `umaze_2` mrl's `make_u_maze(2)` (7 cells around two that are not part of it);
tests/test_toy_maze.py checks both against mrl's own walls.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import GoalEnv

__all__ = ["LAYOUTS", "MazeWalls", "ToyMaze", "ToyMazeState", "move", "parse_layout"]

LAYOUTS: dict[str, tuple[str, ...]] = {
    "square_large": (
        "+-+-+-+-+-+-+-+-+-+-+",
        "| |             |  G|",
        "+ +-+ +-+-+-+-+-+ + +",
        "|   | |   |   |   | |",
        "+-+ + + +-+ +-+ +-+-+",
        "| |   |   |   | |   |",
        "+ +-+ + +-+-+ + + +-+",
        "|   | | | | | |   | |",
        "+-+ + + + + + + +-+ +",
        "| |   |   |   |   | |",
        "+ + +-+ +-+-+ + +-+ +",
        "|           | |     |",
        "+-+ +-+-+-+ + + +-+ +",
        "| | | | | | |   | | |",
        "+ + + + + +-+ +-+ +-+",
        "|     | |   |       |",
        "+ + +-+ + +-+-+ +-+-+",
        "| | |       |   |   |",
        "+ +-+ + +-+ + +-+ + +",
        "|S    |   |       | |",
        "+-+-+-+-+-+-+-+-+-+-+",
    ),
    "umaze_2": (
        "+-+-+-+",
        "|G    |",
        "+-+-+ +",
        " # #| |",
        "+-+-+ +",
        "|S    |",
        "+-+-+-+",
    ),
}

#: mrl's bound of the repulsion off a wall (`Maze.move`: rand() * 0.01)
REPULSION = 0.01
#: wall stops of one move after which it ends on the wall it meets (mrl: depth 3)
MAX_STOPS = 3
#: draws per start or goal sample, of which the first clear of the walls is kept
SAMPLE_TRIES = 64


class MazeWalls(NamedTuple):
    """A parsed layout. `vertical[i, y]`: a wall on the line x = i - 1/2 beside row y
    ([W + 1, H]); `horizontal[x, j]`: a wall on the line y = j - 1/2 below column x
    ([W, H + 1]); `free` [W, H]; the start and desired cells as (x, y) rows [n, 2]."""

    vertical: np.ndarray
    horizontal: np.ndarray
    free: np.ndarray
    starts: np.ndarray
    desired: np.ndarray


class ToyMazeState(NamedTuple):
    """The physics state: the position and the key of the walls' repulsions."""

    xy: jax.Array
    key: jax.Array


def parse_layout(drawing: Sequence[str]) -> MazeWalls:
    """The walls and cells of a drawn layout (see the module docstring); ValueError for
    a malformed drawing, one without a start or desired cell, or an opening between a
    free cell and a cell outside the maze."""
    lines = [str(line) for line in drawing]
    if len(lines) < 3 or len(lines) % 2 == 0:
        raise ValueError("a toy maze drawing needs an odd number (>= 3) of lines")
    width = len(lines[0])
    if width < 3 or width % 2 == 0 or any(len(line) != width for line in lines):
        raise ValueError("every line of a toy maze drawing must have one odd length (>= 3)")
    W, H = width // 2, len(lines) // 2

    def char(x: int, y: int, dx: int, dy: int) -> str:
        """The character of cell (x, y) (dx = dy = 0) or of its edge towards (dx, dy)."""
        return lines[2 * (H - y) - 1 - dy][2 * x + 1 + dx]

    cells = np.array([[char(x, y, 0, 0) for y in range(H)] for x in range(W)])
    if not np.isin(cells, [" ", "S", "G", "#"]).all():
        raise ValueError("a toy maze cell is ' ' (free), 'S' (start), 'G' (desired goal) "
                         "or '#' (outside)")
    vertical = np.array([[char(i, y, -1, 0) == "|" for y in range(H)] for i in range(W)]
                        + [[char(W - 1, y, 1, 0) == "|" for y in range(H)]])
    horizontal = np.array([[char(x, j, 0, -1) == "-" for j in range(H)]
                           + [char(x, H - 1, 0, 1) == "-"] for x in range(W)])
    free = cells != "#"
    padded = np.pad(free, 1)  # outside the grid counts as outside the maze
    open_x = ~vertical & (padded[1:, 1:-1] != padded[:-1, 1:-1])
    open_y = ~horizontal & (padded[1:-1, 1:] != padded[1:-1, :-1])
    if open_x.any() or open_y.any():
        raise ValueError("a toy maze drawing must wall off its free cells from cells "
                         "outside the maze")

    def marked(code: str) -> np.ndarray:
        return np.argwhere(cells == code).astype(np.int32).reshape(-1, 2)

    starts, desired = marked("S"), marked("G")
    if not len(starts) or not len(desired):
        raise ValueError("a toy maze drawing needs a start cell 'S' and a desired cell 'G'")
    return MazeWalls(vertical, horizontal, free, starts, desired)


class _Crossing(NamedTuple):
    """Where a move crosses the grid line ahead of it along one axis."""

    #: the start's cell on this axis
    start: jax.Array
    #: whether the move crosses a grid line on this axis
    crosses: jax.Array
    #: the fraction of the move where it does (0 where it does not)
    r: jax.Array
    #: that line's coordinate
    line: jax.Array


def _crossing(c: jax.Array, d: jax.Array, axis: int) -> _Crossing:
    """The grid line the move c -> c + d crosses along `axis`, as mrl finds it (the
    point's cell is round(c) and the move crosses where it changes)."""
    start = jnp.round(c[axis])
    crosses = jnp.round(c[axis] + d[axis]) != start
    line = start + jnp.sign(d[axis]) * 0.5
    r = jnp.where(crosses, (line - c[axis]) / jnp.where(crosses, d[axis], 1.0), 0.0)
    return _Crossing(start, crosses, r, line)


def _blocked(walls: jax.Array, own: _Crossing, other: _Crossing, d: jax.Array,
             axis: int) -> jax.Array:
    """Whether the crossing `own` along `axis` meets a wall of `walls` (0: the vertical
    lines, [W + 1, H]; 1: the horizontal ones, [W, H + 1]): the wall on its line beside
    the point's cell on the other axis just before, mrl's round(c + 0.999 r d). That cell
    is the start's unless the other axis crossed its line within the first 0.999 r,
    which decides it exactly where float32 would round c + 0.999 r d onto a line near a
    corner and look up the wall of the wrong cell."""
    beside = other.start + jnp.where(other.crosses & (other.r < 0.999 * own.r),
                                     jnp.sign(d[1 - axis]), 0.0)
    index = own.start.astype(jnp.int32) + (d[axis] > 0).astype(jnp.int32)
    beside = beside.astype(jnp.int32)
    i, j = (index, beside) if axis == 0 else (beside, index)
    return own.crosses & walls[jnp.clip(i, 0, walls.shape[0] - 1),
                               jnp.clip(j, 0, walls.shape[1] - 1)]


def _hits(walls: tuple[jax.Array, jax.Array], c: jax.Array,
          d: jax.Array) -> tuple[_Crossing, _Crossing, jax.Array, jax.Array]:
    """The move c -> c + d's crossings along x and y, and whether each meets a wall."""
    x, y = _crossing(c, d, 0), _crossing(c, d, 1)
    return x, y, _blocked(walls[0], x, y, d, 0), _blocked(walls[1], y, x, d, 1)


def _sub_move(walls: tuple[jax.Array, jax.Array], c: jax.Array, d: jax.Array,
              repulsion: jax.Array, last: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One level of mrl's recursion: (where the point gets to, the move left over);
    at the `last` level a wall stops the point on itself, with nothing left."""
    x, y, hit_x, hit_y = _hits(walls, c, d)
    # mrl sorts the hits by (r, direction name): at a tie "down" < "left" < "right" < "up"
    first_x = hit_x & (~hit_y | (x.r < y.r) | ((x.r == y.r) & (d[1] > 0)))
    r = jnp.where(first_x, x.r, y.r)
    normal = jnp.where(first_x, jnp.array([1.0, 0.0], c.dtype), jnp.array([0.0, 1.0], c.dtype))
    repelled = c + (r * d - normal * jnp.sign(d) * repulsion)
    # Each axis the point has not crossed a line on by r stays on the near side of
    # it: the wall's axis even where the repulsion is below float32's ulp, and the other
    # where c + r d rounds onto its line (from a line, round() may put the point in the
    # cell beyond and the rest of the move carry it through a wall). Where the move
    # meets a corner exactly (r the same on both axes) mrl's float64 point lands on the
    # other line and may pass; that has probability 0 there but not in float32, so here
    # the corner holds.
    line = jnp.stack([x.line, y.line])
    crossed = jnp.stack([x.crosses & (x.r < r), y.crosses & (y.r < r)])
    near = jnp.where(d > 0, jnp.minimum(repelled, jnp.nextafter(line, line - 1)),
                     jnp.maximum(repelled, jnp.nextafter(line, line + 1)))
    keep_near = (normal > 0) | (~crossed & (d != 0))
    stopped = jnp.where(last, c + r * d, jnp.where(keep_near, near, repelled))
    left = jnp.where(last, 0.0, (1 - normal) * (1 - r) * d)
    hit = hit_x | hit_y
    return jnp.where(hit, stopped, c + d), jnp.where(hit, left, jnp.zeros_like(d))


def move(walls: tuple[jax.Array, jax.Array], xy: jax.Array, delta: jax.Array,
         repulsion: jax.Array) -> jax.Array:
    """mrl's `Maze.move` of point `xy` [2] by `delta` [2] (each component shorter than
    a cell) among `walls` (vertical, horizontal), with the repulsions of its first
    `MAX_STOPS` wall stops `repulsion` [3] (mrl draws them as it meets walls). The
    levels run as a loop (compiled once: unrolled, each level cost a second's compile)."""
    def level(carry, inputs):
        return _sub_move(walls, *carry, *inputs), None

    last = jnp.arange(MAX_STOPS + 1) == MAX_STOPS
    repulsions = jnp.concatenate([repulsion, jnp.zeros((1,), repulsion.dtype)])
    return jax.lax.scan(level, (xy, delta), (repulsions, last))[0][0]


class ToyMaze(GoalEnv):
    """MEGA's point maze (see the module docstring).

    `layout`: a name of `LAYOUTS` or a drawing; `desired_cells`: the desired-goal cells
    as (x, y) pairs (default: the drawing's "G" cells); `action_scale`: the move of a
    full action; `start_clearance`, `goal_clearance`: the distance from walls of
    starts and desired goals."""

    def __init__(
        self,
        layout: str | Sequence[str] = "square_large",
        episode_length: int = 50,
        success_tolerance: float = 0.15,
        action_scale: float = 0.95,
        desired_cells: Sequence[Sequence[int]] | None = None,
        start_clearance: float = 0.05,
        goal_clearance: float = 0.175,
        eval_attempts: int = 4,
        reward: str = "hold",
        sparse_reward: float = 1.0,
        end_at_success: bool = True,
    ):
        if isinstance(layout, str):
            if layout not in LAYOUTS:
                raise ValueError(f"unknown toy maze layout {layout!r}; choose one of "
                                 f"{', '.join(LAYOUTS)}")
            self.layout_name, drawing = layout, LAYOUTS[layout]
        else:
            self.layout_name, drawing = "custom", tuple(layout)
        if not 0 < action_scale < 1:
            raise ValueError(f"action_scale must be in (0, 1) (a move shorter than a cell), "
                             f"got {action_scale}")
        for name, value in dict(start_clearance=start_clearance,
                                goal_clearance=goal_clearance).items():
            if not 0 <= value < 0.5:
                raise ValueError(f"{name} must be in [0, 0.5) (of a cell), got {value}")
        walls = parse_layout(drawing)
        if desired_cells is not None:
            cells = np.asarray(desired_cells, np.int32).reshape(-1, 2)
            if not len(cells) or np.asarray(desired_cells).size != cells.size:
                raise ValueError("desired_cells must be a non-empty list of (x, y) cells")
            W, H = walls.free.shape
            for x, y in cells.tolist():
                if not (0 <= x < W and 0 <= y < H and walls.free[x, y]):
                    raise ValueError(f"desired cell ({x}, {y}) is not a free cell of the "
                                     f"toy maze {self.layout_name}")
            walls = walls._replace(desired=cells)
        free = np.argwhere(walls.free)
        super().__init__(
            goal_low=free.min(axis=0) - 0.5,
            goal_high=free.max(axis=0) + 0.5,
            success_tolerance=success_tolerance,
            episode_length=episode_length,
            eval_attempts=eval_attempts,
            reward=reward,
            sparse_reward=sparse_reward,
            end_at_success=end_at_success,
        )
        self.drawing = drawing
        self.cells = walls
        self.action_scale = float(action_scale)
        self.start_clearance = float(start_clearance)
        self.goal_clearance = float(goal_clearance)
        self._walls = (jnp.asarray(walls.vertical), jnp.asarray(walls.horizontal))
        self._free_cells = jnp.asarray(free, jnp.float32)
        self._starts = jnp.asarray(walls.starts, jnp.float32)
        self._desired = jnp.asarray(walls.desired, jnp.float32)

    # ------------------------------------------------------------------- spaces
    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 2

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        return obs[..., :2]

    def goal_reached(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """Euclidean distance below the tolerance (mrl's -(d >= 0.15) reward is 0)."""
        return jnp.linalg.norm(achieved - goal, axis=-1) < self.success_tolerance

    def eval_goals(self) -> np.ndarray:
        """9 points per desired cell: its centre offset by -0.25, 0, 0.25 on each axis."""
        offsets = np.stack(np.meshgrid([-0.25, 0.0, 0.25], [-0.25, 0.0, 0.25]), -1)
        points = self.cells.desired[:, None, :] + offsets.reshape(1, -1, 2)
        return points.reshape(-1, 2).astype(np.float32)

    def wall_segments(self) -> np.ndarray:
        """The walls as line segments [N, 2 (ends), 2 (x, y)] (for drawing)."""
        vertical = [[(i - 0.5, y - 0.5), (i - 0.5, y + 0.5)]
                    for i, y in np.argwhere(self.cells.vertical)]
        horizontal = [[(x - 0.5, j - 0.5), (x + 0.5, j - 0.5)]
                      for x, j in np.argwhere(self.cells.horizontal)]
        return np.asarray(vertical + horizontal, np.float64)

    # ------------------------------------------------------------------- sampling
    def _clear_point(self, rng: jax.Array, cells: jax.Array, clearance: float) -> jax.Array:
        """A uniform point of a uniform cell of `cells` [n, 2] whose move by `clearance`
        towards its nearest corner of the cell meets no wall (mrl's rejection rule;
        `SAMPLE_TRIES` draws, the first clear one kept, else the first)."""
        cell_key, shift_key = jax.random.split(rng)
        index = jax.random.randint(cell_key, (SAMPLE_TRIES,), 0, cells.shape[0])
        shift = jax.random.uniform(shift_key, (SAMPLE_TRIES, 2), jnp.float32, -0.5, 0.5)
        points = cells[index] + shift
        check = clearance * jnp.sign(shift)

        def blocked(point, d):
            _, _, hit_x, hit_y = _hits(self._walls, point, d)
            return hit_x | hit_y

        return points[jnp.argmax(~jax.vmap(blocked)(points, check))]

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """The goal space: a uniform free cell, a uniform point in it."""
        cell_key, shift_key = jax.random.split(rng)
        cell = self._free_cells[jax.random.randint(cell_key, (), 0, self._free_cells.shape[0])]
        return cell + jax.random.uniform(shift_key, (2,), jnp.float32, -0.5, 0.5)

    def sample_desired_goal(self, rng: jax.Array) -> jax.Array:
        """The task's desired goals: uniform in the desired cells, clear of their walls."""
        return self._clear_point(rng, self._desired, self.goal_clearance)

    # -------------------------------------------------------------------- physics
    def _reset_physics(self, rng: jax.Array) -> tuple[ToyMazeState, jax.Array]:
        start_key, key = jax.random.split(rng)
        xy = self._clear_point(start_key, self._starts, self.start_clearance)
        return ToyMazeState(xy, key), xy

    def _physics_step(self, state: ToyMazeState, action: jax.Array,
                      steps: jax.Array) -> tuple[ToyMazeState, jax.Array]:
        key, repulsion_key = jax.random.split(state.key)
        repulsion = jax.random.uniform(repulsion_key, (MAX_STOPS,), jnp.float32, 0.0, REPULSION)
        delta = jnp.clip(action, -1.0, 1.0) * self.action_scale
        xy = move(self._walls, state.xy, delta.astype(state.xy.dtype), repulsion)
        return ToyMazeState(xy, key), xy
