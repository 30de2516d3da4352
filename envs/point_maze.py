"""A force-actuated ball in a maze, simulated with MJX, as a goal-conditioned task.

The physics follow gymnasium-robotics' PointMaze (v3, its `point.xml` and `maze_v4.py`):
a sphere of radius 0.1 and density 1000 on two slide joints x and y (damping 1,
integrated implicitly by the Euler integrator), driven by two motors of gear 100 with
controls in [-1, 1], zero gravity, timestep 0.01 s, one physics step per env step, and
the joint velocity clipped to [-5, 5] after every step. gymnasium-robotics clips before
each step instead; both give the same trajectory of positions, ours also keeps the
observed velocity inside the clip range. Each wall cell is one box of half-size 0.5 s
and half-height 0.2 s (s = `maze_size_scaling`) centred on its cell; cell (i, j) has its
centre at x = (j + 0.5) s - W s / 2, y = L s / 2 - (i + 0.5) s (W columns, L rows). The
walls are centred on the ball's plane z = 0 rather than standing on it as in
gymnasium-robotics: the same contacts while the ball is outside a wall, but a ball whose
centre got into a wall would find the nearest wall face beside it, not below it.

The model is built for speed under MJX, and the same model runs on native MuJoCo:

- Only ball-wall contacts exist: walls have contype 0, the ball conaffinity 0, and there
  is no floor (its contact Jacobian is zero for slide joints, so it only costs time).
- Geom margin 0: MJX's sphere-box collision ignores the margin, so with a margin
  native MuJoCo and MJX would rest at different distances from a wall.
- The custom numeric `max_geom_pairs` lets MJX keep only the nearest wall boxes (by
  bounding sphere) as contact candidates each step instead of one constraint row per
  wall. Wall cells stay separate unit boxes: merged long walls have large bounding
  spheres that crowd the wall actually being touched out of the nearest few.
- Two Newton iterations and one line-search iteration. In float64 this matches native
  MuJoCo with 50 iterations to rounding (median 6e-14 m over 16 rollouts of 300 random
  full-force steps). One Newton iteration is not enough where the ball meets two wall
  boxes at once (a seam or a corner): it drifted up to 0.8 m from native MuJoCo over
  300 random full-force steps, and the second iteration costs only 10-15 % of the
  speed. What is left in float32 is rounding, amplified where the ball glances off a
  wall's convex corner; the tests bound it.

Observation [x, y, vx, vy, 1 - steps / episode_length] (`time_feature="remaining"`:
the raw steps left, episode_length - steps, as the authors' maze wrapper appends it);
the achieved goal is (x, y); success when the Euclidean distance to the goal is <=
`success_tolerance` (0.45, as in gymnasium-robotics' sparse reward). The base class adds
the reward (`reward="hold"`: `sparse_reward` on success, 1 by default and 100 in the
authors' sparse mode; "dense": the authors' -(1 - exp(-d)) + 5 [d <= 0.45]), termination
on success and truncation at `episode_length`.

The authors' wrapper (algosrl `util/envadaptors.py` `MazeEnvWrapper`) also perturbs every
goal, training and evaluation goals alike, with gymnasium-robotics' xy noise and redraws
it while it lies in a wall or within 0.5 s of the start position: `goal_noise` (their
0.25; 0 here by default) and `goal_clearance="start"` (default "start_cell": 0.5 s from
the start cell's centre, as below).

Starts: a reset cell drawn uniformly, its centre plus uniform noise of +-`position_noise`
s on x and y, at rest. For mazes without "g"/"r"/"c" cells (the plain U, medium and
large) every free cell is a reset and a goal cell, as in gymnasium-robotics, so the
start cell is drawn uniformly from all free cells at each reset. As there, start and
goal are kept apart: `reset` draws the start and then a goal away from its cell,
`reset_with_goal` (evaluation) a start cell away from the given goal.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.base import GoalEnv, State
from envs.maze_layouts import LAYOUTS, Cells, Layout, parse_layout

__all__ = [
    "BALL_RADIUS",
    "DEFAULT_EPISODE_LENGTH",
    "VELOCITY_LIMIT",
    "PointMaze",
    "build_mjcf",
    "cell_to_xy",
]

BALL_RADIUS = 0.1
#: velocity clip of gymnasium-robotics' PointEnv, m/s on each axis
VELOCITY_LIMIT = 5.0
#: wall half-height as a fraction of `maze_size_scaling` (gymnasium's maze_height / 2)
WALL_HALF_HEIGHT = 0.2
#: draws per `sample_goal` / `sample_start` call, of which the first one that keeps
#: start and goal apart is used
SAMPLE_TRIES = 16

#: episode lengths: gymnasium-robotics' `max_episode_steps` for its mazes, the paper's
#: 600 for its own two (and for custom layouts)
DEFAULT_EPISODE_LENGTH = {
    "u": 300,
    "u_diverse_g": 300,
    "medium": 600,
    "medium_diverse_g": 600,
    "large": 800,
    "large_diverse_g": 800,
    "bidirectional": 600,
    "square21": 600,
}
CUSTOM_EPISODE_LENGTH = 600


def cell_to_xy(cells: np.ndarray, rows: int, cols: int, scaling: float = 1.0) -> np.ndarray:
    """Centres (x, y) of cells given as (row, col) index pairs, shape [..., 2]."""
    cells = np.asarray(cells, np.float64)
    x = (cells[..., 1] + 0.5) * scaling - cols * scaling / 2
    y = rows * scaling / 2 - (cells[..., 0] + 0.5) * scaling
    return np.stack([x, y], axis=-1)


def build_mjcf(
    layout: Layout,
    maze_size_scaling: float = 1.0,
    solver_iterations: int = 2,
    ls_iterations: int = 1,
    max_geom_pairs: int | None = 4,
) -> str:
    """The MJCF of a ball in the given maze, one box per wall cell (see module doc)."""
    cells = parse_layout(layout)
    rows, cols = len(layout), len(layout[0])
    s = maze_size_scaling
    centres = cell_to_xy(cells.walls, rows, cols, s)
    walls = "\n".join(
        f'    <geom name="block_{i}_{j}" type="box" pos="{x:.6g} {y:.6g} 0"'
        f' size="{0.5 * s:.6g} {0.5 * s:.6g} {WALL_HALF_HEIGHT * s:.6g}"'
        ' contype="0" conaffinity="1" rgba="0.7 0.5 0.3 1"/>'
        for (i, j), (x, y) in zip(cells.walls, centres, strict=True)
    )
    custom = (
        ""
        if max_geom_pairs is None
        else f'  <custom><numeric name="max_geom_pairs" data="{max_geom_pairs}"/></custom>\n'
    )
    return f"""<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" iterations="{solver_iterations}"
          ls_iterations="{ls_iterations}"/>
{custom}  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0" condim="1"/>
  </default>
  <worldbody>
{walls}
    <body name="particle">
      <geom name="particle_geom" type="sphere" size="{BALL_RADIUS}" contype="1"
            conaffinity="0" rgba="0.3 0.6 0.3 1"/>
      <joint name="ball_x" type="slide" axis="1 0 0"/>
      <joint name="ball_y" type="slide" axis="0 1 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"""


class PointMaze(GoalEnv):
    REWARDS = (*GoalEnv.REWARDS, "dense")

    """Goal-conditioned MJX point maze (see the module docstring).

    `maze` is a registered layout name (`envs.maze_layouts.LAYOUTS`) or a layout itself;
    `episode_length` defaults to `DEFAULT_EPISODE_LENGTH[maze]` (600 for a custom layout).
    `pipeline_state` is the `mjx.Data` of the episode. The goal space bounds
    (`goal_low`, `goal_high`) are the bounding box of the free cells.
    `start_cells` (row, col pairs; default: the layout's reset cells) are where episodes
    start; `desired_cells` (default: the layout's goal cells) hold the task's desired
    goals and evaluation goals, apart from the goal cells a curriculum proposes from
    (MEGA's setting: one start corner, one far goal cell, every free cell a goal cell).
    """

    def __init__(
        self,
        maze: str | Layout = "u",
        episode_length: int | None = None,
        success_tolerance: float = 0.45,
        eval_attempts: int = 4,
        position_noise: float = 0.25,
        maze_size_scaling: float = 1.0,
        solver_iterations: int = 2,
        ls_iterations: int = 1,
        max_geom_pairs: int | None = 4,
        reward: str = "hold",
        sparse_reward: float = 1.0,
        end_at_success: bool = True,
        time_feature: str = "fraction",
        goal_noise: float = 0.0,
        goal_clearance: str = "start_cell",
        start_cells: list[list[int]] | None = None,
        desired_cells: list[list[int]] | None = None,
    ):
        if time_feature not in ("fraction", "remaining"):
            raise ValueError(f"time_feature must be fraction or remaining, got {time_feature!r}")
        if goal_clearance not in ("start_cell", "start"):
            raise ValueError(f"goal_clearance must be start_cell or start, got "
                             f"{goal_clearance!r}")
        if not 0 <= goal_noise <= 0.5:
            raise ValueError(f"goal_noise must be in [0, 0.5] (of a cell), got {goal_noise}")
        self.time_feature = time_feature
        self.goal_noise = float(goal_noise)
        self.goal_clearance = goal_clearance
        if isinstance(maze, str):
            if maze not in LAYOUTS:
                raise ValueError(f"unknown maze {maze!r}; choose one of {', '.join(LAYOUTS)}")
            self.maze_name = maze
            layout = [list(row) for row in LAYOUTS[maze]]
            default_length = DEFAULT_EPISODE_LENGTH[maze]
        else:
            self.maze_name = "custom"
            layout = [list(row) for row in maze]
            default_length = CUSTOM_EPISODE_LENGTH
        if not maze_size_scaling > 2 * BALL_RADIUS:
            raise ValueError(
                f"maze_size_scaling must exceed the ball diameter {2 * BALL_RADIUS}, "
                f"got {maze_size_scaling}"
            )
        max_noise = 0.5 - BALL_RADIUS / maze_size_scaling
        if not 0 <= position_noise <= max_noise:
            raise ValueError(
                f"position_noise must be in [0, {max_noise:.3g}] so that a start never "
                f"touches a wall, got {position_noise}"
            )
        if solver_iterations < 1 or ls_iterations < 1:
            raise ValueError(
                f"solver_iterations and ls_iterations must be >= 1, got "
                f"{solver_iterations} and {ls_iterations}"
            )
        if max_geom_pairs is not None and max_geom_pairs < 1:
            raise ValueError(f"max_geom_pairs must be >= 1 or None, got {max_geom_pairs}")
        if episode_length is None:
            episode_length = default_length
        cells = parse_layout(layout)
        free_set = {tuple(c) for c in cells.free.tolist()}
        chosen = {}
        for name, given in dict(start_cells=start_cells, desired_cells=desired_cells).items():
            if given is None:
                continue
            chosen[name] = np.asarray(given, np.int32).reshape(-1, 2)
            if not len(chosen[name]) or np.asarray(given).size != chosen[name].size:
                raise ValueError(f"{name} must be a non-empty list of (row, col) cells")
            outside = [tuple(c) for c in chosen[name].tolist() if tuple(c) not in free_set]
            if outside:
                raise ValueError(f"{name}: cell {outside[0]} is not a free cell of maze "
                                 f"{self.maze_name}")
        cells = cells._replace(resets=chosen.get("start_cells", cells.resets))
        self.layout: Layout = layout
        self.cells: Cells = cells
        self.rows, self.cols = len(layout), len(layout[0])
        self.maze_size_scaling = float(maze_size_scaling)
        self.position_noise = float(position_noise)
        s = self.maze_size_scaling
        free_xy = self.cell_to_xy(cells.free)
        super().__init__(
            goal_low=free_xy.min(axis=0) - 0.5 * s,
            goal_high=free_xy.max(axis=0) + 0.5 * s,
            success_tolerance=success_tolerance,
            episode_length=episode_length,
            eval_attempts=eval_attempts,
            reward=reward,
            sparse_reward=sparse_reward,
            end_at_success=end_at_success,
        )
        free = np.zeros((self.rows, self.cols), bool)
        free[tuple(cells.free.T)] = True
        self._free = jnp.asarray(free)
        self.goal_centres = self.cell_to_xy(cells.goals).astype(np.float32)
        self.desired_centres = self.cell_to_xy(
            chosen.get("desired_cells", cells.goals)).astype(np.float32)
        self.reset_centres = self.cell_to_xy(cells.resets).astype(np.float32)
        goal_set = {tuple(c) for c in cells.goals.tolist()}
        start_only = [tuple(c) for c in cells.resets.tolist() if tuple(c) not in goal_set]
        #: fixed start cells that a goal must keep away from when no start is given
        self.start_only_centres = self.cell_to_xy(np.asarray(start_only).reshape(-1, 2))

        self.xml = build_mjcf(layout, s, solver_iterations, ls_iterations, max_geom_pairs)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._data0 = mjx.make_data(self.mjx_model)

    # ----------------------------------------------------------------- geometry
    def cell_to_xy(self, cells: np.ndarray) -> np.ndarray:
        """Centres (x, y) of (row, col) cells of this maze."""
        return cell_to_xy(cells, self.rows, self.cols, self.maze_size_scaling)

    def cell_centre(self, xy: jax.Array) -> jax.Array:
        """Centres of the cells containing points (x, y), shape [..., 2]."""
        s = self.maze_size_scaling
        half = jnp.asarray([self.cols * s / 2, -self.rows * s / 2], jnp.float32)
        sign = jnp.asarray([1.0, -1.0], jnp.float32)
        # cell index along each axis, counted from the map's left / top edge
        index = jnp.floor(sign * (xy + half) / s)
        return sign * (index + 0.5) * s - half

    # ------------------------------------------------------------------- spaces
    @property
    def observation_size(self) -> int:
        return 5

    @property
    def action_size(self) -> int:
        return 2

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        return obs[..., :2]

    def eval_goals(self) -> np.ndarray:
        """The desired cells' centres, no noise, shape [num_desired_cells, 2]."""
        return self.desired_centres.copy()

    def goal_distance(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """The Euclidean distance (gymnasium-robotics' rule)."""
        return jnp.linalg.norm(achieved - goal, axis=-1)

    def goal_reached(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """Euclidean distance <= tolerance (gymnasium-robotics' rule)."""
        return self.goal_distance(achieved, goal) <= self.success_tolerance

    def dense_reward(self, obs: jax.Array, next_obs: jax.Array, goal: jax.Array) -> jax.Array:
        """The authors' dense reward: -(1 - exp(-d)) + 5 [d <= tolerance], d = |xy - g|."""
        d = jnp.linalg.norm(self.achieved_goal(next_obs) - goal, axis=-1)
        return -(1.0 - jnp.exp(-d)) + 5.0 * (d <= self.success_tolerance)

    def is_free(self, xy: jax.Array) -> jax.Array:
        """Whether points (x, y) [..., 2] lie in a free cell of the map."""
        s = self.maze_size_scaling
        col = jnp.floor(xy[..., 0] / s + self.cols / 2).astype(jnp.int32)
        row = jnp.floor(self.rows / 2 - xy[..., 1] / s).astype(jnp.int32)
        inside = (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)
        return inside & self._free[jnp.clip(row, 0, self.rows - 1), jnp.clip(col, 0, self.cols - 1)]

    def perturb_goal(self, rng: jax.Array, goals: jax.Array, start: jax.Array) -> jax.Array:
        """gymnasium-robotics' xy noise on goals [SAMPLE_TRIES, 2] (the same goal or
        several draws): the first noisy goal in a free cell and clear of `start` (see
        `_first_apart`), redrawn as the authors' wrapper does; unchanged without noise."""
        if self.goal_noise == 0:
            return goals[0]
        scale = self.goal_noise * self.maze_size_scaling
        noisy = goals + jax.random.uniform(rng, goals.shape, jnp.float32, -scale, scale)
        return noisy[self._first_apart(noisy, jnp.reshape(start, (-1, 2)), self.is_free(noisy))]

    # ------------------------------------------------------------------- sampling
    def _first_apart(self, points: jax.Array, others: jax.Array,
                     allowed: jax.Array | None = None) -> jax.Array:
        """Index of the first of `points` [K, 2] farther than 0.5 s from all of `others`
        [M, 2] (and `allowed`, if given); 0 when none is."""
        ok = jnp.ones(points.shape[0], bool) if allowed is None else allowed
        if others.shape[0] > 0:
            dist = jnp.linalg.norm(points[:, None, :] - others[None, :, :], axis=-1).min(axis=1)
            ok = ok & (dist > 0.5 * self.maze_size_scaling)
        return jnp.argmax(ok)

    def sample_start(self, rng: jax.Array, goal: jax.Array | None = None) -> jax.Array:
        """A start: a uniform reset cell's centre plus the position noise.

        Given a goal, reset cells whose centre lies within 0.5 s of it are redrawn, as
        gymnasium-robotics does (`SAMPLE_TRIES` draws, the first far enough is kept; if
        none is, which has probability below 1e-12 for the registered mazes, the first).
        """
        rng_cell, rng_noise = jax.random.split(rng)
        cells = jax.random.randint(rng_cell, (SAMPLE_TRIES,), 0, len(self.reset_centres))
        centres = jnp.asarray(self.reset_centres)[cells]
        pick = 0 if goal is None else self._first_apart(centres, jnp.reshape(goal, (1, 2)))
        scale = self.position_noise * self.maze_size_scaling
        return centres[pick] + jax.random.uniform(rng_noise, (2,), jnp.float32, -scale, scale)

    def sample_goal(self, rng: jax.Array, start: jax.Array | None = None) -> jax.Array:
        """The uniform baseline: a uniform goal cell, a uniform point in it (+-0.5 s),
        plus the `goal_noise`.

        Points within 0.5 s of the start's cell centre (of `start`, else of every fixed
        start cell that is no goal cell; with `goal_clearance="start"`, of the start
        position `start` itself) are redrawn, as gymnasium-robotics keeps start and goal
        apart, and so are noisy points in a wall: `SAMPLE_TRIES` draws, the first valid
        is kept (if none is, which has probability below 1e-12 for the registered mazes
        without noise, the first).
        """
        return self._sample_in_cells(rng, self.goal_centres, start)

    def sample_desired_goal(self, rng: jax.Array, start: jax.Array | None = None) -> jax.Array:
        """A desired goal: as `sample_goal`, in the desired cells."""
        return self._sample_in_cells(rng, self.desired_centres, start)

    def _sample_in_cells(self, rng: jax.Array, centres: np.ndarray,
                         start: jax.Array | None) -> jax.Array:
        """`sample_goal`'s draw in the cells of `centres` [n, 2]."""
        s = self.maze_size_scaling
        rng_cell, rng_offset, rng_noise = jax.random.split(rng, 3)
        cells = jax.random.randint(rng_cell, (SAMPLE_TRIES,), 0, len(centres))
        offsets = jax.random.uniform(rng_offset, (SAMPLE_TRIES, 2), jnp.float32, -0.5 * s, 0.5 * s)
        goals = jnp.asarray(centres)[cells] + offsets
        if start is None:
            avoid = jnp.asarray(self.start_only_centres, jnp.float32)
        elif self.goal_clearance == "start":
            avoid = jnp.reshape(jnp.asarray(start, jnp.float32), (1, 2))
        else:
            avoid = self.cell_centre(jnp.reshape(jnp.asarray(start, jnp.float32), (1, 2)))
        if self.goal_noise == 0:
            return goals[self._first_apart(goals, avoid)]
        return self.perturb_goal(rng_noise, goals, avoid)

    def sample_goal_for(self, rng: jax.Array, obs0: jax.Array) -> jax.Array:
        """A baseline goal for an episode starting at `obs0`: kept clear of its start
        position under `goal_clearance="start"` (the authors'), else as `sample_goal`."""
        return self.sample_goal(rng, start=self._clear_of(obs0))

    def sample_desired_goal_for(self, rng: jax.Array, obs0: jax.Array) -> jax.Array:
        """A desired goal for an episode starting at `obs0`, as `sample_goal_for`."""
        return self.sample_desired_goal(rng, start=self._clear_of(obs0))

    def _clear_of(self, obs0: jax.Array) -> jax.Array | None:
        """The start a goal must keep clear of: `obs0`'s position under
        `goal_clearance="start"`, else none given (`sample_goal`'s rule)."""
        return self.achieved_goal(obs0) if self.goal_clearance == "start" else None

    # -------------------------------------------------------------------- physics
    def _observe(self, data: mjx.Data, steps: jax.Array) -> jax.Array:
        left = self.episode_length - steps.astype(jnp.float32)
        remaining = left if self.time_feature == "remaining" else left / self.episode_length
        return jnp.concatenate([data.qpos, data.qvel, remaining[None]]).astype(jnp.float32)

    def _start_state(self, start: jax.Array) -> tuple[mjx.Data, jax.Array]:
        data = self._data0.replace(qpos=start.astype(self._data0.qpos.dtype))
        return data, self._observe(data, jnp.zeros((), jnp.int32))

    def _reset_physics(self, rng: jax.Array) -> tuple[mjx.Data, jax.Array]:
        return self._start_state(self.sample_start(rng))

    def _physics_step(
        self, data: mjx.Data, action: jax.Array, steps: jax.Array
    ) -> tuple[mjx.Data, jax.Array]:
        ctrl = jnp.clip(action, -1.0, 1.0).astype(data.ctrl.dtype)
        data = mjx.step(self.mjx_model, data.replace(ctrl=ctrl))
        data = data.replace(qvel=jnp.clip(data.qvel, -VELOCITY_LIMIT, VELOCITY_LIMIT))
        return data, self._observe(data, steps)

    def reset(self, rng: jax.Array) -> State:
        """Initial state with a desired goal kept away from this episode's start cell."""
        rng_start, rng_goal = jax.random.split(rng)
        start = self.sample_start(rng_start)
        goal = self.sample_desired_goal(rng_goal, start=start)
        return self._episode_start(*self._start_state(start), goal)

    def reset_with_goal(self, rng: jax.Array, goal: jax.Array) -> State:
        """Initial state pursuing `goal` (with `goal_noise`, a noisy copy of it kept out
        of walls and clear of the start, as the authors' evaluator's goals), from a start
        cell kept away from it."""
        rng_start, rng_noise = jax.random.split(rng)
        start = self.sample_start(rng_start, goal)
        goal = self.perturb_goal(rng_noise, jnp.broadcast_to(goal, (SAMPLE_TRIES, 2)), start)
        return self._episode_start(*self._start_state(start), goal)
