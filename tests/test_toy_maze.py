"""The toy maze against mrl's own code (tests/data/toy_maze_reference.npz, recorded by
tests/data/make_toy_maze_reference.py), and its task: starts, desired goals, episodes."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.toy_maze import LAYOUTS, REPULSION, ToyMaze, ToyMazeState, move, parse_layout

REFERENCE = np.load(Path(__file__).parent / "data" / "toy_maze_reference.npz")


def steps_of(name: str) -> tuple[np.ndarray, ...]:
    """mrl's recorded steps of a layout, flat: position, action, repulsions [3] (0 where
    none was drawn) and the next position."""
    positions = REFERENCE[f"{name}/positions"]
    repulsions = REFERENCE[f"{name}/repulsions"].reshape(-1, 3)
    return (positions[:, :-1].reshape(-1, 2), REFERENCE[f"{name}/actions"].reshape(-1, 2),
            np.nan_to_num(repulsions), positions[:, 1:].reshape(-1, 2),
            np.isfinite(repulsions[:, 0]))


def test_the_recording_holds_enough_steps_and_wall_contacts():
    *_, contact = steps_of("square_large")
    assert contact.size >= 1000 and contact.sum() >= 500
    assert np.all(np.abs(REFERENCE["square_large/actions"]) <= 0.95)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_the_layouts_have_mrls_walls(name):
    ends = ToyMaze(name).wall_segments()
    ours = np.concatenate([np.sort(ends[:, :, 0], axis=1), np.sort(ends[:, :, 1], axis=1)], 1)
    assert np.array_equal(ours[np.lexsort(ours.T[::-1])], REFERENCE[f"{name}/walls"])


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_moves_are_mrls_given_its_repulsions_in_float64(name):
    """Every recorded step, from mrl's position with its action and the repulsions it
    drew, lands where mrl's did (float64, mrl's precision)."""
    xy, action, repulsion, following, _ = steps_of(name)
    moved = moves_of(name, jnp.float64, xy, action, repulsion)
    np.testing.assert_allclose(moved, following, rtol=0, atol=1e-12)


def moves_of(name: str, dtype, xy, delta, repulsion) -> np.ndarray:
    """`move` of each row on layout `name`, computed in `dtype`."""
    with jax.enable_x64(dtype == jnp.float64):
        walls = tuple(jnp.asarray(w) for w in ToyMaze(name)._walls)
        moved = jax.jit(jax.vmap(lambda *a: move(walls, *a)))(
            *(jnp.asarray(a, dtype) for a in (xy, delta, repulsion)))
        return np.asarray(moved).astype(np.float64)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_moves_into_corners_are_mrls_except_where_they_meet_one_exactly(dtype):
    """Full diagonal moves into every corner from starts within float32's resolution of
    its lines (recorded from mrl): where a move does not meet the corner exactly it
    lands where mrl's did, in float64 and in float32 (whose rounding near a line once
    looked up the wrong cell's wall and left points on lines, through walls and out of
    the maze). Where it does meet it exactly, mrl's float64 point lands on a line and
    rounding may carry it through (a measure-zero event there, but up to about one
    corner push in 1e4 in float32, out of the maze at its top and right walls): ours
    holds. (A move through a corner point that meets no wall passes it by mrl's corner
    rule in both.)"""
    xy, delta = REFERENCE["square_large/corner_xy"], REFERENCE["square_large/corner_delta"]
    repulsion = np.nan_to_num(REFERENCE["square_large/corner_repulsions"])
    theirs, tie = REFERENCE["square_large/corner_next"], REFERENCE["square_large/corner_tie"]
    ours = moves_of("square_large", dtype, xy, delta, repulsion)
    atol = 1e-12 if dtype == jnp.float64 else 1e-5
    np.testing.assert_allclose(ours[~tie], theirs[~tie], rtol=0, atol=atol)
    leaves = np.any((theirs < -0.5) | (theirs > 9.5), axis=1)
    assert leaves[tie].sum() >= 10 and not leaves[~tie].any()  # mrl's tie leaks
    assert np.all((ours > -0.5) & (ours < 9.5))
    ours_cross = crossed_walls(ToyMaze(), xy[tie], ours[tie])
    theirs_cross = crossed_walls(ToyMaze(), xy[tie], theirs[tie])
    assert not (ours_cross & ~theirs_cross).any() and (theirs_cross & ~ours_cross).sum() >= 100
    np.testing.assert_allclose(ours[tie][ours_cross], theirs[tie][ours_cross], rtol=0, atol=atol)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_env_steps_match_mrl_within_the_repulsion(name):
    """`ToyMaze.step` in float32 with its own repulsions, from each recorded position
    with mrl's action (scaled to [-1, 1]): the same position where mrl met no wall, and
    within the repulsion's bound 0.01 on each axis where it did."""
    env = ToyMaze(name)
    xy, action, _, following, contact = steps_of(name)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), len(xy)))
    state = state.replace(pipeline_state=ToyMazeState(jnp.asarray(xy, jnp.float32),
                                                      state.pipeline_state.key))
    moved = np.asarray(jax.jit(jax.vmap(env.step))(state, jnp.asarray(action / 0.95)).obs)
    error = np.abs(moved - following).max(axis=1)
    assert error[~contact].max() < 1e-5
    assert error[contact].max() <= REPULSION + 1e-5


def test_starts_and_desired_goals_cover_what_mrls_do():
    """Our starts and desired goals span the region mrl's 1000 draws span (each axis'
    extremes within 0.02), and stay in it."""
    env = ToyMaze()
    keys = jax.random.split(jax.random.key(1), 1000)
    starts = np.asarray(jax.jit(jax.vmap(env.reset))(keys).obs)
    desired = np.asarray(jax.jit(jax.vmap(env.sample_desired_goal))(keys))
    for ours, theirs in ((starts, REFERENCE["square_large/starts"]),
                         (desired, REFERENCE["square_large/desired"])):
        np.testing.assert_allclose(ours.min(0), theirs.min(0), atol=0.02)
        np.testing.assert_allclose(ours.max(0), theirs.max(0), atol=0.02)


def crossed_walls(env: ToyMaze, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Steps [N] whose cell change no open edge (or pair of edges, diagonally) allows."""
    vertical, horizontal = env.cells.vertical, env.cells.horizontal
    (x0, y0), (x1, y1) = np.round(before).astype(int).T, np.round(after).astype(int).T

    def open_x(x_from, x_to, y):  # the edge between columns x_from and x_to of row y
        return (x_from == x_to) | ~vertical[np.maximum(x_from, x_to), y]

    def open_y(x, y_from, y_to):
        return (y_from == y_to) | ~horizontal[x, np.maximum(y_from, y_to)]

    far = (np.abs(x1 - x0) > 1) | (np.abs(y1 - y0) > 1)
    x1c, y1c = np.clip(x1, 0, vertical.shape[0] - 2), np.clip(y1, 0, vertical.shape[1] - 1)
    via_x = open_x(x0, x1c, y0) & open_y(x1c, y0, y1c)
    via_y = open_y(x0, y0, y1c) & open_x(x0, x1c, y1c)
    return far | ~(via_x | via_y)


def corner_distance(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Distance [N] of each step's segment from the nearest corner of its start cell."""
    corners = np.round(before)[:, None, :] + np.array([[-0.5, -0.5], [-0.5, 0.5],
                                                       [0.5, -0.5], [0.5, 0.5]])
    d = (after - before)[:, None, :]
    t = np.clip(np.sum((corners - before[:, None]) * d, -1) / np.sum(d * d, -1), 0, 1)
    return np.linalg.norm(before[:, None] + t[..., None] * d - corners, axis=-1).min(1)


def test_no_full_force_step_crosses_a_wall():
    """256 envs x 400 steps of actions at the corners of [-1, 1]^2 and uniform ones, in
    float32: no step passes a wall (a point rounded onto a wall line would), except, as
    mrl's own rule lets it, diagonally within 0.001 of a cell's corner (mrl finds the
    cell before a crossing at 0.999 of the way to it, so of two crossings that close
    it may look up the second in the cell beyond the first)."""
    env = ToyMaze()
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(2), 256))

    def body(state, key):
        sign_key, uniform_key, pick_key = jax.random.split(key, 3)
        corner = jnp.sign(jax.random.normal(sign_key, (256, 2)))
        uniform = jax.random.uniform(uniform_key, (256, 2), minval=-1, maxval=1)
        action = jnp.where(jax.random.bernoulli(pick_key, 0.5, (256, 1)), corner, uniform)
        following = jax.vmap(env.step)(state, action)
        # keep going past the time limit: a run of the physics, not of episodes
        return following.replace(info={**following.info, "steps": state.info["steps"]}), (
            state.obs, following.obs)

    _, (before, after) = jax.jit(lambda s: jax.lax.scan(
        body, s, jax.random.split(jax.random.key(3), 400)))(state)
    before, after = np.asarray(before).reshape(-1, 2), np.asarray(after).reshape(-1, 2)
    assert np.all((after > -0.5) & (after < 9.5))
    crossed = crossed_walls(env, before, after)
    assert np.all(corner_distance(before[crossed], after[crossed]) < 1e-3)


def test_an_episode_is_mrls_task():
    """Start in the origin cell, a desired goal in cell (9, 9); success below 0.15 ends
    the episode; otherwise it is truncated after 50 steps."""
    env = envs.make("toy_maze")
    assert (env.episode_length, env.success_tolerance, env.observation_size) == (50, 0.15, 2)
    state = jax.jit(env.reset)(jax.random.key(4))
    # the origin cell is walled on its left and bottom only
    assert np.all((np.asarray(state.obs) >= -0.45) & (np.asarray(state.obs) <= 0.5))
    assert np.all(np.abs(np.asarray(state.info["goal"]) - 9) <= 0.5)
    step = jax.jit(env.step)
    reached = step(env.set_goal(state, state.obs + jnp.asarray([0.1, 0.0])), jnp.zeros(2))
    assert float(reached.info["success"]) == 1.0 and float(reached.done) == 1.0
    for _ in range(50):
        state = step(state, jnp.zeros(2))
    assert float(state.info["truncation"]) == 1.0 and float(state.info["success"]) == 0.0


def test_goal_space_desired_goals_and_evaluation_goals():
    """The goal space is the whole grid; desired goals and the 9 evaluation goals of
    `square_large` lie in its far cell, clear of its walls."""
    env = ToyMaze()
    np.testing.assert_array_equal(env.goal_low, [-0.5, -0.5])
    np.testing.assert_array_equal(env.goal_high, [9.5, 9.5])
    keys = jax.random.split(jax.random.key(5), 2000)
    goals = np.asarray(jax.jit(jax.vmap(env.sample_goal))(keys))
    assert goals.min() < 0 and goals.max() > 9 and np.all((goals >= -0.5) & (goals <= 9.5))
    assert env.eval_goals().shape == (9, 2)
    assert np.all(np.abs(env.eval_goals() - 9) <= 0.25)


def test_umaze_samples_only_its_cells():
    """`umaze_2`'s goal space leaves out the two cells that are not part of it."""
    env = ToyMaze("umaze_2", desired_cells=[[2, 1]])
    goals = np.asarray(jax.jit(jax.vmap(env.sample_goal))(jax.random.split(jax.random.key(6), 500)))
    cells = {tuple(c) for c in np.round(goals).astype(int).tolist()}
    assert (0, 1) not in cells and (1, 1) not in cells and len(cells) == 7
    assert np.all(np.round(env.eval_goals()) == [2, 1])


@pytest.mark.parametrize("options, match", [
    (dict(layout="spiral"), "unknown toy maze layout 'spiral'"),
    (dict(desired_cells=[[10, 9]]), "desired cell (10, 9) is not a free cell"),
    (dict(layout="umaze_2", desired_cells=[[0, 1]]), "desired cell (0, 1) is not a free cell"),
    (dict(desired_cells=[]), "non-empty list of (x, y) cells"),
    (dict(goal_clearance=0.5), "goal_clearance must be in [0, 0.5)"),
    (dict(action_scale=1.5), "action_scale must be in (0, 1)"),
    (dict(layout=["+-+-+", "|S G|", "+-+ +"]), "wall off its free cells"),
    (dict(layout=["+-+", "| |", "+-+"]), "a start cell 'S' and a desired cell 'G'"),
])
def test_refusals(options, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        envs.make("toy_maze", **options)


def test_a_drawn_layout_is_parsed_with_y_up():
    walls = parse_layout(["+-+-+", "|G  |", "+ +-+", "|S| |", "+-+-+"])
    assert walls.starts.tolist() == [[0, 0]] and walls.desired.tolist() == [[0, 1]]
    assert walls.vertical[1].tolist() == [True, False]  # the line x = 1/2: wall in row 0
    assert walls.horizontal[:, 1].tolist() == [False, True]  # y = 1/2: open above (0, 0)


def test_the_task_figure_draws_walls_starts_and_desired_goals(tmp_path):
    from pcljax import plots

    env = ToyMaze("umaze_2")
    assert plots.is_maze(env)
    written = plots.plot_task(env, tmp_path / "task", samples=20)
    assert [p.suffix for p in written] == [".png", ".pdf"]
    assert all(p.stat().st_size > 0 for p in written)


def test_path_distances_follow_the_open_edges(tmp_path):
    """The frontier measure's cell distances, counted by hand on the U-maze's drawing
    (its goal cell 6 moves round the two walled-off cells); every cell of square_large,
    a spanning tree, is reachable; a frontier read from a metrics record uses them."""
    from benchmarks.toy_frontier import frontier, path_distances

    umaze = path_distances("umaze_2")
    assert umaze[0, 0] == 0 and umaze[2, 0] == 2 and umaze[2, 2] == 4 and umaze[0, 2] == 6
    assert umaze[0, 1] == -1  # not part of the maze
    large = path_distances("square_large")
    assert (large >= 0).all()
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 10000, "chosen_goals": [[[0.1, 0.2], [0.0, 2.1]], [[9.0, 9.2]]]}\n')
    [(step, per_run)] = frontier(str(tmp_path), umaze)
    assert step == 10000 and per_run[0] == pytest.approx(np.percentile([0, 6], 90))


def test_the_reached_frontier_counts_the_goals_of_successful_episodes(tmp_path, capsys,
                                                                     monkeypatch):
    """`--reached`: only the goals whose episode succeeded (`chosen_success`); nan where
    the outcomes do not match the chosen goals one to one; a run that records no
    outcomes is refused with exit 2, the error its last line."""
    from benchmarks import toy_frontier

    umaze = toy_frontier.path_distances("umaze_2")
    scored = tmp_path / "scored"
    scored.mkdir()
    (scored / "metrics.jsonl").write_text(
        '{"step": 10000, "chosen_goals": [[[0.1, 0.2], [0.0, 2.1], [2.0, 0.1]], [[2, 2]]],'
        ' "chosen_success": [[0, 1, 1], []]}\n')
    [(_, per_run)] = toy_frontier.frontier(str(scored), umaze, reached=True)
    assert per_run[0] == pytest.approx(np.percentile([6, 2], 90))  # cells 0,2 and 2,0
    assert np.isnan(per_run[1])  # no outcome for its one goal
    [(_, chosen)] = toy_frontier.frontier(str(scored), umaze)
    assert chosen == [pytest.approx(np.percentile([0, 6, 2], 90)), 4.0]
    monkeypatch.setattr("sys.argv", ["toy_frontier", str(scored), "--reached", "--layout",
                                     "umaze_2"])
    toy_frontier.main()
    assert capsys.readouterr().out.splitlines()[-1].split() == ["10000", "6", "nan"]
    unscored = tmp_path / "unscored"
    unscored.mkdir()
    (unscored / "metrics.jsonl").write_text('{"step": 10000, "chosen_goals": [[[0, 0]]]}\n')
    monkeypatch.setattr("sys.argv", ["toy_frontier", str(scored), str(unscored), "--reached"])
    with pytest.raises(SystemExit) as stop:
        toy_frontier.main()
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"toy_frontier: error: {unscored} records no episode outcomes (chosen_success): "
        "written before pcljax recorded them")
