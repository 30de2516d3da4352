"""Checks of the MJX point maze: layouts, sampling, the success rule, and the physics
against native MuJoCo and against gymnasium-robotics' own PointMaze.

The physics tolerances (float32 MJX vs float64 native MuJoCo, 300-step rollouts) are
asserted with headroom over the values measured, which are noted beside each assert;
`pytest -s` prints the values of a run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.stats

import envs
from envs.maze_layouts import (
    BIDIRECTIONAL,
    LAYOUTS,
    SQUARE_21X21,
    U_MAZE,
    parse_layout,
)
from envs.point_maze import BALL_RADIUS, VELOCITY_LIMIT, PointMaze, build_mjcf, cell_to_xy

T = 300  # steps of each physics rollout
BATCH = 8  # rollouts per compiled call
DT = 0.01
#: the deepest a ball can get into a wall in one step at the velocity clip (diagonal)
ONE_STEP_TRAVEL = VELOCITY_LIMIT * np.sqrt(2) * DT


# ------------------------------------------------------------------------- helpers
def rollout_fn(env: PointMaze):
    """jit(vmap) of a rollout of states: (final states, per-step obs and flags)."""

    def one(state, actions):
        def body(state, action):
            state = env.step(state, action)
            flags = {k: state.info[k] for k in ("success", "truncation")}
            return state, dict(obs=state.obs, reward=state.reward, done=state.done, **flags)

        return jax.lax.scan(body, state, actions)

    return jax.jit(jax.vmap(one))


def states_at(env: PointMaze, starts: np.ndarray):
    """Fresh states of env with the ball at rest at the given positions [N, 2]."""
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), len(starts)))
    data = states.pipeline_state.replace(qpos=jnp.asarray(starts, jnp.float32))
    return states.replace(pipeline_state=data)


def roll(env: PointMaze, rollout, starts: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Positions [N, steps, 2] of rollouts from rest at `starts`, run in batches of
    BATCH (padded) so that every call reuses one compiled rollout."""
    n = len(starts)
    pad = np.arange(BATCH) % n
    _, out = rollout(states_at(env, starts[pad]), jnp.asarray(actions[pad], jnp.float32))
    return np.asarray(out["obs"][:n, :, :2])


def native_rollout(model: mujoco.MjModel, starts: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The same rollouts with mujoco.mj_step (float64), the same velocity clip."""
    out = np.zeros(actions.shape[:2] + (2,))
    data = mujoco.MjData(model)
    for n, (start, seq) in enumerate(zip(starts, actions, strict=True)):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = start
        for t, action in enumerate(seq):
            data.ctrl[:] = action
            mujoco.mj_step(model, data)
            data.qvel[:] = np.clip(data.qvel, -VELOCITY_LIMIT, VELOCITY_LIMIT)
            out[n, t] = data.qpos
    return out


def scripted_actions() -> np.ndarray:
    """Full force into walls, along them, into concave and around convex corners."""
    segments = [((1, 0), 40), ((1, 1), 40), ((0, -1), 60), ((-1, -1), 50),
                ((-1, 1), 30), ((1, -1), 30), ((0.3, 1), 50)]
    return np.concatenate([np.tile(a, (h, 1)) for a, h in segments]).astype(np.float32)


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Half piecewise-constant full-force (held 10-40 steps), half clipped Gaussian."""
    actions = np.zeros((n, T, 2), np.float32)
    for k in range(n // 2):
        t = 0
        while t < T:
            hold = rng.integers(10, 40)
            actions[k, t:t + hold] = rng.choice([-1.0, 0.0, 1.0], size=2)
            t += hold
    actions[n // 2:] = np.clip(rng.normal(size=(n - n // 2, T, 2)) * 1.5, -1, 1)
    return actions


def wall_penetration(env: PointMaze, xy: jax.Array) -> jax.Array:
    """How deep the ball at xy [..., 2] is in the nearest wall box (< 0: apart)."""
    walls = jnp.asarray(env.cell_to_xy(env.cells.walls), jnp.float32)
    q = jnp.abs(xy[..., None, :] - walls) - 0.5 * env.maze_size_scaling
    signed = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(q.max(-1), 0.0)
    return (BALL_RADIUS - signed).max(-1)


@pytest.fixture(scope="module")
def u_maze():
    env = PointMaze("u")
    return env, rollout_fn(env)


@pytest.fixture(scope="module")
def medium_maze():
    env = PointMaze("medium")
    return env, rollout_fn(env)


def starts_of(env: PointMaze, n: int, seed: int) -> np.ndarray:
    keys = jax.random.split(jax.random.key(seed), n)
    return np.asarray(jax.vmap(env.sample_start)(keys))


# ------------------------------------------------------------------------- layouts
def test_square21_layout():
    cells = parse_layout(SQUARE_21X21)
    assert len(SQUARE_21X21) == 21 and all(len(row) == 21 for row in SQUARE_21X21)
    assert len(cells.goals) == 72
    assert cells.resets.tolist() == [[10, 10]]
    assert len(cells.free) == 19 * 19 and len(cells.walls) == 4 * 20
    ring = {(i, j) for i, j in cells.goals.tolist()}
    assert all(i in (1, 19) or j in (1, 19) for i, j in ring)
    env = PointMaze("square21")
    np.testing.assert_allclose(env.reset_centres, [[0.0, 0.0]])
    assert env.eval_goals().shape == (72, 2) and env.episode_length == 600
    assert len(env.eval_goals()) * env.eval_attempts == 288  # the paper's attempts


def test_bidirectional_layout():
    cells = parse_layout(BIDIRECTIONAL)
    assert (len(BIDIRECTIONAL), len(BIDIRECTIONAL[0])) == (13, 8)
    assert cells.goals.tolist() == [[1, 1], [11, 1]]
    assert cells.resets.tolist() == [[6, 1]]
    env = PointMaze("bidirectional")
    assert env.episode_length == 600
    np.testing.assert_allclose(env.eval_goals(), [[-2.5, 5.0], [-2.5, -5.0]])


def test_cell_to_xy_formula():
    # x = (j + 0.5) s - W s / 2, y = L s / 2 - (i + 0.5) s
    np.testing.assert_allclose(cell_to_xy(np.array([1, 1]), 5, 5), [-1.0, 1.0])
    np.testing.assert_allclose(cell_to_xy(np.array([3, 3]), 5, 5), [1.0, -1.0])
    np.testing.assert_allclose(cell_to_xy(np.array([0, 0]), 13, 8, 2.0), [-7.0, 12.0])
    env = PointMaze("bidirectional")
    centres = env.cell_to_xy(env.cells.free)
    noisy = centres + np.random.default_rng(0).uniform(-0.49, 0.49, centres.shape)
    np.testing.assert_allclose(env.cell_centre(jnp.asarray(noisy)), centres, atol=1e-6)


def test_walls_of_the_model_follow_the_layout():
    env = PointMaze("medium")
    model = env.mj_model
    boxes = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(boxes) == len(env.cells.walls)
    np.testing.assert_allclose(
        model.geom_pos[boxes, :2], env.cell_to_xy(env.cells.walls), atol=1e-6
    )
    np.testing.assert_allclose(model.geom_size[boxes], [[0.5, 0.5, 0.2]] * len(boxes))
    assert np.all(model.geom_margin == 0)
    ball = model.ngeom - 1
    # walls collide with the ball only: never with each other
    assert np.all(model.geom_contype[boxes] & model.geom_conaffinity[boxes] == 0)
    assert model.geom_contype[ball] & model.geom_conaffinity[boxes[0]]


def test_layouts_match_gymnasium_robotics():
    maps = pytest.importorskip("gymnasium_robotics.envs.maze.maps")
    pairs = {"u": "U_MAZE", "medium": "MEDIUM_MAZE", "large": "LARGE_MAZE",
             "medium_diverse_g": "MEDIUM_MAZE_DIVERSE_G", "large_diverse_g": "LARGE_MAZE_DIVERSE_G"}
    for ours, theirs in pairs.items():
        assert LAYOUTS[ours] == getattr(maps, theirs), ours


def test_parse_layout_fallbacks_and_errors():
    plain = parse_layout(U_MAZE)
    assert plain.goals.tolist() == plain.resets.tolist() == plain.free.tolist()
    only_goal = parse_layout([[1, 1, 1, 1], [1, "g", 0, 1], [1, 1, 1, 1]])
    assert only_goal.goals.tolist() == [[1, 1]] and only_goal.resets.tolist() == [[1, 2]]
    combined = parse_layout([[1, 1, 1, 1], [1, "c", "r", 1], [1, 1, 1, 1]])
    assert combined.goals.tolist() == [[1, 1]]
    assert combined.resets.tolist() == [[1, 1], [1, 2]]
    with pytest.raises(ValueError, match="same length"):
        parse_layout([[1, 1, 1], [1, 0], [1, 1, 1]])
    with pytest.raises(ValueError, match="cell"):
        parse_layout([[1, 1, 1], [1, 2, 1], [1, 1, 1]])
    with pytest.raises(ValueError, match="free cell"):
        parse_layout([[1, 1, 1]] * 3)


def test_constructor_validation_and_registry():
    for bad in [dict(maze="nope"), dict(position_noise=0.45), dict(position_noise=-0.1),
                dict(solver_iterations=0), dict(ls_iterations=0), dict(max_geom_pairs=0),
                dict(maze_size_scaling=0.1), dict(success_tolerance=0.0),
                dict(episode_length=0), dict(eval_attempts=0)]:
        with pytest.raises(ValueError):
            PointMaze(**bad)
    names = [f"point_maze/{name}" for name in LAYOUTS]
    assert set(names) <= set(envs.registered())
    env = envs.make("point_maze/medium_diverse_g", episode_length=123)
    assert env.episode_length == 123 and len(env.eval_goals()) == 3
    assert envs.make("point_maze/u").episode_length == 300
    custom = PointMaze([[1, 1, 1, 1], [1, "r", "g", 1], [1, 1, 1, 1]])
    assert custom.episode_length == 600 and custom.maze_name == "custom"
    assert "max_geom_pairs" not in build_mjcf(U_MAZE, max_geom_pairs=None)


# ------------------------------------------------------------------- reset, sampling
def test_reset_observation():
    env = PointMaze("u")
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), 512))
    obs = np.asarray(states.obs)
    assert obs.shape == (512, 5) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[:, 2:], np.tile([0.0, 0.0, 1.0], (512, 1)))
    offsets = obs[:, :2] - np.asarray(env.cell_centre(jnp.asarray(obs[:, :2])))
    assert np.abs(offsets).max() <= 0.25 + 1e-6
    assert np.abs(offsets).max() > 0.2  # the noise is used
    # every free cell is a start of the plain U maze, and goals keep off the start cell
    assert len({tuple(c) for c in np.round(obs[:, :2]).tolist()}) == 7
    goals = np.asarray(states.info["goal"])
    start_centres = np.asarray(env.cell_centre(jnp.asarray(obs[:, :2])))
    assert np.linalg.norm(goals - start_centres, axis=1).min() > 0.5
    np.testing.assert_array_equal(env.achieved_goal(states.obs), obs[:, :2])


@pytest.mark.parametrize("maze", ["bidirectional", "square21", "medium"])
def test_sample_goal_inside_goal_cells_and_away_from_start(maze):
    env = PointMaze(maze)
    goals = np.asarray(jax.jit(jax.vmap(env.sample_goal))(
        jax.random.split(jax.random.key(2), 8192)))
    cells = np.asarray(env.cell_centre(jnp.asarray(goals)))
    goal_centres = {tuple(c) for c in np.round(env.goal_centres, 4).tolist()}
    assert {tuple(c) for c in np.round(cells, 4).tolist()} == goal_centres
    assert np.abs(goals - cells).max() <= 0.5 + 1e-6
    if len(env.start_only_centres):
        dist = np.linalg.norm(goals[:, None] - env.start_only_centres[None], axis=-1)
        assert dist.min() > 0.5
    # a uniform mixture over the goal cells: each cell's share near 1 / n
    _, counts = np.unique(np.round(cells, 4), axis=0, return_counts=True)
    share = counts / counts.sum()
    assert np.abs(share - 1 / len(goal_centres)).max() < 4 * np.sqrt(share.max() / 8192)


def test_sample_goal_rejects_the_start_cell():
    env = PointMaze("u")
    start = jnp.asarray([1.1, -0.9])  # in cell (3, 3), centre (1, -1)
    goals = np.asarray(jax.vmap(lambda k: env.sample_goal(k, start))(
        jax.random.split(jax.random.key(3), 4096)))
    assert np.linalg.norm(goals - np.array([1.0, -1.0]), axis=1).min() > 0.5
    # outside the rejected disc the start's cell still holds goals
    assert np.any(np.all(np.abs(goals - np.array([1.0, -1.0])) <= 0.5, axis=1))


def test_reset_with_goal_starts_away_from_the_goal():
    env = PointMaze("u")
    goals = np.repeat(env.eval_goals(), 64, axis=0)
    keys = jax.random.split(jax.random.key(4), len(goals))
    states = jax.jit(jax.vmap(env.reset_with_goal))(keys, jnp.asarray(goals))
    start_cells = np.asarray(env.cell_centre(states.obs[:, :2]))
    assert np.linalg.norm(start_cells - goals, axis=1).min() > 0.5
    assert len(np.unique(start_cells, axis=0)) == 7  # still every other free cell
    np.testing.assert_array_equal(states.info["goal"], goals)
    np.testing.assert_array_equal(states.obs[:, 2:], np.tile([0.0, 0.0, 1.0], (len(goals), 1)))


# ----------------------------------------------------------------- success rule
def test_success_tolerance_is_euclidean_and_inclusive():
    env = PointMaze("u")
    origin = jnp.zeros(2)
    assert env.goal_reached(origin, jnp.asarray([0.45, 0.0]))
    assert env.goal_reached(origin, jnp.asarray([0.3, 0.3]))  # 0.424
    assert not env.goal_reached(origin, jnp.asarray([0.32, 0.32]))  # 0.453, max-norm 0.32
    assert not env.goal_reached(origin, jnp.asarray([0.46, 0.0]))


def test_success_terminates_and_time_limit_truncates(u_maze):
    env, rollout = u_maze
    starts = np.tile(env.reset_centres[0], (BATCH, 1))
    states = states_at(env, starts)
    # goal 0.3 m off: reached at the first step; goal in another cell: never reached
    offsets = np.where(np.arange(BATCH)[:, None] < BATCH // 2, [0.3, 0.0], [2.0, -2.0])
    states = jax.vmap(env.set_goal)(states, jnp.asarray(starts + offsets, jnp.float32))
    _, out = rollout(states, jnp.zeros((BATCH, T, 2)))
    out = jax.tree.map(np.asarray, out)
    near, far = slice(0, BATCH // 2), slice(BATCH // 2, None)
    np.testing.assert_array_equal(out["reward"][near, 0], 1.0)
    np.testing.assert_array_equal(out["done"][near, 0], 1.0)
    np.testing.assert_array_equal(out["truncation"][near, 0], 0.0)
    np.testing.assert_array_equal(out["reward"][far], 0.0)
    np.testing.assert_array_equal(out["done"][far, :-1], 0.0)
    np.testing.assert_array_equal(out["truncation"][far, -1], 1.0)
    np.testing.assert_array_equal(out["done"][far, -1], 1.0)
    np.testing.assert_allclose(out["obs"][0, :, 4], 1 - np.arange(1, T + 1) / T, atol=1e-6)


# --------------------------------------------------------------------- physics
def test_mjx_matches_native_mujoco(u_maze, medium_maze):
    """Same MJCF, same actions: MJX (float32, the env's 2 solver iterations) vs
    mujoco.mj_step (float64) with its solver run to convergence. (Native MuJoCo 4.1.0
    itself, cut to 2 iterations, strays up to 1.3 m from its converged result, which
    4.0.1 at 2 iterations and our MJX both match.)"""
    rng = np.random.default_rng(0)
    for env, rollout in (u_maze, medium_maze):
        starts = np.concatenate([[env.reset_centres[0]], starts_of(env, 7, 5)])
        actions = np.concatenate([scripted_actions()[None], random_actions(rng, 7)])
        mjx_xy = roll(env, rollout, starts, actions)
        converged = mujoco.MjModel.from_xml_string(env.xml)
        converged.opt.iterations, converged.opt.ls_iterations = 100, 50
        native_xy = native_rollout(converged, starts, actions)
        err = np.abs(mjx_xy - native_xy).max(axis=(1, 2))
        print(env.maze_name, "native: max |dx| per rollout", np.round(err, 6))
        # measured: scripted 3e-6 m (U), 1.1e-4 m (medium); random: median ~5e-5 m,
        # worst 5.1e-4 m here and up to 1.2e-2 m for other seeds (float32 rounding
        # amplified where the ball glances off a convex wall corner)
        assert err[0] < 1e-3, f"{env.maze_name}: scripted error {err[0]:.2e} m"
        assert np.median(err) < 1e-3, f"{env.maze_name}: errors {np.round(err, 5)}"
        assert err.max() < 3e-2, f"{env.maze_name}: errors {np.round(err, 5)}"


def test_full_force_never_passes_a_wall(u_maze):
    env, rollout = u_maze
    centre = env.reset_centres[0]  # cell (1, 1): walls left, up and down
    directions = np.array(
        [[-1, 0], [0, 1], [0, -1], [-1, 1], [-1, -1], [1, 1], [1, -1], [1, 0]], np.float32
    )
    actions = jnp.asarray(np.repeat(directions[:, None], T, axis=1))
    states, first = rollout(states_at(env, np.tile(centre, (BATCH, 1))), actions)
    _, second = rollout(states, actions)
    xy = jnp.concatenate([first["obs"], second["obs"]], axis=1)[..., :2]  # 600 steps
    depth = np.asarray(wall_penetration(env, xy))
    print("full force: deepest", depth.max(), "resting", depth[:, -1].max())
    assert depth.max() < ONE_STEP_TRAVEL, f"deepest {depth.max():.4f} m"
    # resting under full force against a wall: the soft contact's sub-millimetre give
    assert depth[:, -1].max() < 2e-3, f"resting {depth[:, -1].max():.4f} m"


def test_random_full_force_stress_no_ball_inside_a_wall(medium_maze):
    env, _ = medium_maze
    n, hold = 64, 10

    @jax.jit
    def stress(key):
        key_reset, key_act = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(key_reset, n))
        levels = jnp.asarray([-1.0, 0.0, 1.0])
        actions = jax.random.choice(key_act, levels, (T // hold, n, 2)).repeat(hold, axis=0)

        def body(states, action):
            states = jax.vmap(env.step)(states, action)
            return states, wall_penetration(env, states.obs[:, :2])

        return jax.lax.scan(body, states, actions)[1]

    depth = np.asarray(stress(jax.random.key(6)))  # [T, n]
    print("stress: deepest", depth.max(), "final", depth[-1].max())
    # measured: deepest 0.050 m (one step at 5 m/s), back under 1 cm within 6 steps
    assert depth.max() < ONE_STEP_TRAVEL, f"deepest {depth.max():.4f} m"
    run = np.zeros(n)
    longest = 0
    for row in depth > 0.01:
        run = np.where(row, run + 1, 0)
        longest = max(longest, int(run.max()))
    assert longest <= 10, f"a ball stayed > 1 cm deep for {longest} steps"
    assert depth[-1].max() < 0.05


# ---------------------------------------------------------- gymnasium-robotics
def gymnasium_positions(gym_env, start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    gym_env.reset(seed=0)
    gym_env.point_env.set_state(np.asarray(start, np.float64), np.zeros(2))
    return np.array([gym_env.step(a)[0]["achieved_goal"] for a in actions])


@pytest.fixture(scope="module")
def gymnasium_u_maze():
    gym = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    return gym.make("PointMaze_UMaze-v3", continuing_task=True).unwrapped


def test_matches_gymnasium_robotics_without_margin(u_maze, gymnasium_u_maze):
    """Their PointMaze with the one deliberate difference undone (geom margin 0)."""
    env, rollout = u_maze
    gym_env = gymnasium_u_maze
    margin = gym_env.point_env.model.geom_margin.copy()
    gym_env.point_env.model.geom_margin[:] = 0.0
    try:
        rng = np.random.default_rng(1)
        starts = np.concatenate([[[-1.0, 1.0]], starts_of(env, 7, 7)])
        actions = np.concatenate([scripted_actions()[None], random_actions(rng, 7)])
        ours = roll(env, rollout, starts, actions)
        theirs = np.stack([
            gymnasium_positions(gym_env, s, a) for s, a in zip(starts, actions, strict=True)
        ])
    finally:
        gym_env.point_env.model.geom_margin[:] = margin
    err = np.abs(ours - theirs).max(axis=(1, 2))
    print("gymnasium-robotics, margin 0: max |dx| per rollout", np.round(err, 6))
    assert err[0] < 1e-4, f"scripted: {err[0]:.2e} m"
    assert np.median(err) < 1e-3 and err.max() < 3e-2, f"errors {np.round(err, 5)}"


def test_matches_gymnasium_robotics_as_shipped(u_maze, gymnasium_u_maze):
    """As shipped (geom margin 0.002) their ball rests ~4 mm further off a wall than
    ours; the two paths then part at the first convex corner (step ~204 here)."""
    env, rollout = u_maze
    start = np.array([[-1.0, 1.0]])
    actions = scripted_actions()[None]
    ours = roll(env, rollout, start, actions)[0]
    theirs = gymnasium_positions(gymnasium_u_maze, start[0], actions[0])
    err = np.abs(ours - theirs).max(axis=1)
    print("gymnasium-robotics as shipped: first 200 steps", err[:200].max(), "all", err.max())
    assert err[:200].max() < 5e-3, f"first 200 steps: {err[:200].max():.2e} m (measured 4.0e-3)"


@pytest.mark.slow  # over a minute on 2 cores: kept out of CI (pytest -m slow)
def test_maze_trains_end_to_end_and_draws_trajectories(tmp_path):
    """The full PCL loop on the 21x21 maze, two seeds, tiny networks, through the run
    folder: metrics, checkpoint, evaluation of the checkpoint and its paths drawn over
    the walls."""
    from pcljax import plots
    from pcljax.config_files import resolve
    from pcljax.runner import evaluate_checkpoint, run

    config = resolve(env="point_maze/square21", curriculum="pcl", steps=600, seeds=2,
                     overrides=["eval_every=300", "sac.hidden=[16]", "pcl.mdn.hidden=[16]",
                                "sac.warmup_steps=200", "sac.batch_size=32",
                                "pcl.mdn.batch_size=32", "pcl.num_samples=64",
                                "pcl.warmup_episodes=0", "replay.capacity=2000",
                                "env_options.episode_length=100"])
    records = run(config, tmp_path / "run", progress=False)
    assert [len(r["coverage"]) for r in records] == [2, 2]
    assert all(np.isfinite(r[name]).all() for r in records
               for name in ("pcl/mdn_loss", "sac/critic_loss"))
    goals = np.array([[-8.0, 8.0], [8.0, -8.0]])
    report = evaluate_checkpoint(tmp_path / "run", goals, attempts=3, record=True)
    assert report["step"] == 600 and report["success"].shape == (2, 2, 3)
    paths = report["paths"]  # [K, T + 1, N * attempts, 2]
    assert paths.shape == (2, 101, 6, 2)
    # every path starts at the centre cell and stays inside the maze's free interior
    assert np.abs(paths[:, 0]).max() <= 0.25 + 1e-6
    assert np.abs(paths).max() < 9.5
    written = plots.plot_trajectories(envs.make("point_maze/square21"),
                                      np.repeat(goals, 3, axis=0), paths[0],
                                      report["success"][0].reshape(-1), tmp_path / "paths")
    assert all(path.stat().st_size > 0 for path in written)


# ---------------------------------------------- the authors' maze wrapper's options
@pytest.fixture(scope="module")
def authors_maze():
    return envs.make("point_maze/bidirectional", reward="dense", time_feature="remaining",
                     goal_noise=0.25, goal_clearance="start")


def test_authors_rewards_and_time_feature(authors_maze):
    """Dense -(1 - exp(-d)) + 5 [d <= 0.45] (algosrl envadaptors.py:189-200), sparse 100
    on success, and the raw steps left appended (envadaptors.py:298-300)."""
    env = authors_maze
    goal = jnp.array([1.0, 2.0])
    for d in (0.3, 0.44, 0.46, 2.0):
        obs = jnp.array([1.0 + d, 2.0, 0.0, 0.0, 5.0])
        expected = -(1 - np.exp(-d)) + 5 * (d <= 0.45)
        np.testing.assert_allclose(float(env.dense_reward(obs, obs, goal)), expected, rtol=1e-5)
    # compiled: an MJX step dispatched op by op takes most of a minute
    state = jax.jit(env.reset)(jax.random.key(0))
    assert float(state.obs[4]) == env.episode_length
    state = jax.jit(env.step)(state, jnp.zeros(2))
    assert float(state.obs[4]) == env.episode_length - 1
    sparse = envs.make("point_maze/u", sparse_reward=100.0)
    state = jax.jit(sparse.reset)(jax.random.key(0))
    at_goal = state.replace(pipeline_state=state.pipeline_state.replace(
        qpos=state.info["goal"]))
    stepped = jax.jit(sparse.step)(at_goal, jnp.zeros(2))
    assert float(stepped.reward) == 100.0 and float(stepped.done) == 1.0


def test_goal_noise_matches_gymnasium_robotics_and_avoids_walls_and_start(authors_maze):
    """Training goals: a goal cell's uniform point plus gymnasium-robotics' xy noise
    (uniform +-0.25 s per axis, `add_xy_position_noise`), redrawn in a wall or within
    0.5 s of the start position. Evaluation goals: the cell centre plus the same noise."""
    env = authors_maze
    starts = jax.vmap(env.sample_start)(jax.random.split(jax.random.key(1), 2000))
    goals = jax.jit(jax.vmap(env.sample_goal))(jax.random.split(jax.random.key(2), 2000),
                                               starts)
    assert bool(jnp.all(env.is_free(goals)))
    assert float(jnp.min(jnp.linalg.norm(goals - starts, axis=-1))) > 0.5
    centre = env.goal_centres[0]
    states = jax.jit(jax.vmap(env.reset_with_goal, in_axes=(0, None)))(
        jax.random.split(jax.random.key(3), 4000), jnp.asarray(centre))
    offsets = np.asarray(states.info["goal"]) - centre
    assert np.abs(offsets).max() <= 0.25 + 1e-6
    gymnasium = pytest.importorskip("gymnasium")
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gymnasium.register_envs(gymnasium_robotics)
    gym_env = gymnasium.make("PointMaze_UMaze-v3").unwrapped
    gym_env.reset(seed=0)
    theirs = np.array([gym_env.add_xy_position_noise(np.zeros(2)) for _ in range(4000)])
    for axis in range(2):
        assert scipy.stats.ks_2samp(offsets[:, axis], theirs[:, axis]).pvalue > 1e-3
    # the policy sees the perturbed goal, which success is measured against
    assert not np.allclose(offsets, 0)


@pytest.mark.parametrize("options, message", [
    ({"reward": "shaped"}, "unknown reward"),
    ({"time_feature": "clock"}, "time_feature"),
    ({"goal_noise": 0.7}, "goal_noise"),
    ({"goal_clearance": "far"}, "goal_clearance"),
])
def test_bad_wrapper_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        envs.make("point_maze/u", **options)
