"""Desired goals beside the goal space (MEGA's desired vs behaviour goals), a property of
every env: `uniform` trains on the desired goals, `box` on the goal space's bounding
box, the evaluation measures the desired goals; by default the desired goals are the
goal space itself."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcljax.config_files import resolve
from pcljax.curriculum import AgentView, make_curriculum
from pcljax.traced import hyperparameters


def goals_of(config_overrides: list[str], env_name: str, count: int = 400) -> np.ndarray:
    """`count` goals of the configured curriculum, fresh, for an episode of the env
    (its agent a stand-in: zero actions, zero values)."""
    config = resolve(env=env_name, overrides=config_overrides)
    env = envs.make(config.env, **config.env_options)
    curriculum = make_curriculum(config, env)
    hp = hyperparameters(config)
    s0 = env.reset(jax.random.key(0)).obs
    agent = AgentView(lambda obs, goals: jnp.zeros((obs.shape[0], env.action_size)),
                      lambda obs, goals, actions: jnp.zeros(obs.shape[0]))

    @jax.jit
    def propose(key):
        init_key, key = jax.random.split(key)
        return curriculum.propose(curriculum.init(init_key, hp), key, s0, agent, hp)[1]

    return np.asarray(jax.vmap(propose)(jax.random.split(jax.random.key(1), count)))


@pytest.mark.parametrize("name", ["dc_motor", "point_maze/u"])
def test_an_env_without_desired_goals_desires_its_goal_space(name):
    env = envs.make(name)
    s0 = env.reset(jax.random.key(0)).obs
    keys = jax.random.split(jax.random.key(1), 64)
    for desired, space in ((env.sample_desired_goal, env.sample_goal),
                           (lambda k: env.sample_desired_goal_for(k, s0),
                            lambda k: env.sample_goal_for(k, s0))):
        np.testing.assert_array_equal(jax.jit(jax.vmap(desired))(keys),
                                      jax.jit(jax.vmap(space))(keys))


def test_uniform_trains_on_the_toy_mazes_desired_goals_and_box_on_its_whole_box():
    desired = goals_of([], "toy_maze")
    assert np.all(np.abs(desired - 9) <= 0.5)
    box = goals_of(["curriculum=box"], "toy_maze")
    assert np.all((box >= -0.5) & (box <= 9.5))
    assert box.min() < 0.5 and box.max() > 8.5 and np.mean(np.abs(box - 9).max(1) < 0.5) < 0.1


def test_box_draws_walls_too_on_the_mjx_maze():
    """On the U maze a quarter of the bounding box is wall: `box` goals land there."""
    env = envs.make("point_maze/u")
    box = goals_of(["curriculum=box"], "point_maze/u")
    assert np.all((box >= env.goal_low) & (box <= env.goal_high))
    assert 0.1 < 1 - np.mean(jax.vmap(env.is_free)(jnp.asarray(box))) < 0.4


def test_the_mjx_maze_takes_a_start_corner_and_a_far_goal_cell():
    """MEGA's setting on gymnasium-robotics' large maze: episodes start in the top-left
    cell, the desired goals (and evaluation goals) are the far bottom-right cell, the
    goal space stays every free cell."""
    env = envs.make("point_maze/large", start_cells=[[1, 1]], desired_cells=[[7, 10]])
    far = env.cell_to_xy(np.array([7, 10]))
    np.testing.assert_allclose(env.eval_goals(), [far])
    keys = jax.random.split(jax.random.key(2), 200)
    starts = np.asarray(jax.jit(jax.vmap(env.reset))(keys).obs[:, :2])
    np.testing.assert_allclose(starts, np.broadcast_to(env.cell_to_xy(np.array([1, 1])),
                                                       starts.shape), atol=0.25)
    desired = goals_of(["env_options.start_cells=[[1, 1]]",
                        "env_options.desired_cells=[[7, 10]]"], "point_maze/large")
    assert np.all(np.abs(desired - far) <= 0.5)
    space = np.asarray(jax.jit(jax.vmap(env.sample_goal))(keys))
    assert len({tuple(c) for c in np.round(space).tolist()}) > 10


@pytest.mark.parametrize("options, match", [
    (dict(desired_cells=[[0, 0]]), "desired_cells: cell (0, 0) is not a free cell"),
    (dict(start_cells=[[1, 5]]), "start_cells: cell (1, 5) is not a free cell"),
    (dict(desired_cells=[]), "desired_cells must be a non-empty list"),
])
def test_the_mjx_maze_refuses_cells_outside_its_free_cells(options, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        envs.make("point_maze/large", **options)


def test_mega_falls_back_on_the_desired_goals():
    """Before its first refit MEGA pursues the env's desired goals."""
    goals = goals_of(["curriculum=mega", "sac.gamma=0.98"], "toy_maze", count=8)
    assert np.all(np.abs(goals - 9) <= 0.5)
