"""Episodes that run on after success, and the random actions that explore from a goal
reached (mrl's `--first_visit_succ` with `eexplore` / `go_eexplore`)."""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcljax.step import act


def walk(env, state, actions):
    """The states after each of `actions`."""
    states = []
    for a in actions:
        state = env.step(state, jnp.asarray(a, jnp.float32))
        states.append(state)
    return states


def start_at_goal(end_at_success: bool):
    """A U-maze episode whose goal is its start point, so standing still succeeds."""
    env = envs.make("toy_maze", layout="umaze_2", episode_length=6,
                    end_at_success=end_at_success)
    state = env.reset(jax.random.PRNGKey(3))
    return env, env.set_goal(state, env.achieved_goal(state.obs))


def test_an_episode_that_runs_on_counts_its_first_success_to_its_end():
    """Still for two steps (at the goal), then away along the open row (0.95 a step,
    the tolerance 0.15): each step's success says whether it is at the goal, the
    episode's outcome stays a success, and only the time limit ends it."""
    env, state = start_at_goal(end_at_success=False)
    states = walk(env, state, [[0, 0], [0, 0], [1, 0], [1, 0], [0, 0], [0, 0]])
    success = [float(s.info["success"]) for s in states]
    assert success == [1, 1, 0, 0, 0, 0]
    assert [float(env.episode_success(s.info)) for s in states] == [1] * 6
    assert [int(env.goal_steps(s.info)) for s in states] == [1, 2, 2, 2, 2, 2]
    assert [float(s.done) for s in states] == [0, 0, 0, 0, 0, 1]
    assert float(states[-1].info["truncation"]) == 1
    assert [float(s.reward) for s in states] == [1, 1, 0, 0, 0, 0]


def test_by_default_an_episode_ends_at_success():
    env, state = start_at_goal(end_at_success=True)
    [first] = walk(env, state, [[0, 0]])
    assert float(first.done) == 1 and float(first.info["truncation"]) == 0
    assert float(env.episode_success(first.info)) == 1 and int(env.goal_steps(first.info)) == 0
    assert "reached" not in first.info


class FakeAgent:
    """A policy that always acts 0.5 on every action dimension."""

    def explore(self, params, x, exploration, key):
        return jnp.full((x.shape[0], 2), 0.5)


class FakeRun(NamedTuple):
    env_state: Any
    agent: Any
    exploration: Any
    warmup_action: jax.Array


class FakeAgentState(NamedTuple):
    actor_params: Any


@pytest.mark.parametrize("base, per_goal_step, goal_steps, expected", [
    (0.0, 0.0, 0, 0.0),
    (0.3, 0.0, 0, 0.3),
    (0.1, 0.2, 2, 0.5),
    (0.1, 0.5, 3, 1.0),  # capped at 1
])
def test_random_actions_come_at_their_probability(base, per_goal_step, goal_steps, expected):
    """Over 20 000 envs, the share of uniform random actions (those that are not the
    policy's 0.5) is the configured probability within 4 binomial standard errors; they
    are uniform on [-1, 1] (mean 0, variance 1/3), and the warm-up's held action wins."""
    n = 20_000
    env = envs.make("toy_maze", layout="umaze_2", end_at_success=False)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    states = states.replace(info={**states.info,
                                  "goal_steps": jnp.full(n, goal_steps, jnp.int32)})
    run = FakeRun(states, FakeAgentState(None), None, jnp.full((n, 2), -0.25))
    hp = {"random_action_prob": jnp.float32(base), "go_explore_prob": jnp.float32(per_goal_step)}
    action, _ = act(env, FakeAgent(), 1, run, jax.random.PRNGKey(1), jnp.bool_(False), hp)
    action = np.asarray(action)
    random = action[:, 0] != 0.5
    assert np.all(random == (action[:, 1] != 0.5))  # one draw decides both dimensions
    share = random.mean()
    assert abs(share - expected) <= 4 * np.sqrt(max(expected * (1 - expected), 1e-12) / n)
    if expected > 0.2:
        drawn = action[random]
        assert abs(drawn.mean()) < 0.02 and abs(drawn.var() - 1 / 3) < 0.02
    # the warm-up's held actions, and the policy's where no coin fell, are those of a
    # program without random actions: the coins draw from a stream of their own
    warm, held = act(env, FakeAgent(), 1, run, jax.random.PRNGKey(1), jnp.bool_(True), hp)
    plain_warm, plain_held = act(env, FakeAgent(), 1, run, jax.random.PRNGKey(1),
                                 jnp.bool_(True), None)
    np.testing.assert_array_equal(warm, held)
    np.testing.assert_array_equal(warm, plain_warm)
    np.testing.assert_array_equal(held, plain_held)
    plain, _ = act(env, FakeAgent(), 1, run, jax.random.PRNGKey(1), jnp.bool_(False), None)
    np.testing.assert_array_equal(action[~random], np.asarray(plain)[~random])


def test_a_toy_maze_run_with_go_explore_trains_whole_episodes(tiny_overrides):
    """A short run with episodes that run on and both random-action probabilities
    (traced, one of them varied), the tolerance so wide that every step succeeds: every
    episode lasts its 40 steps (10 end per 400-step evaluation interval and run, where
    episodes ending at success would end after one step) and counts as a success."""
    from pcljax.config_files import resolve
    from pcljax.runs import run_keys, stack_hyperparameters
    from pcljax.trainer import make_train

    config = resolve(env="toy_maze", overrides=tiny_overrides + [
        "env_options.layout=\"umaze_2\"", "env_options.end_at_success=false",
        "env_options.success_tolerance=10",
        "sac.random_action_prob=0.1", "vary.sac.go_explore_prob=[0, 0.2]"], steps=800)
    trainer = make_train(config)
    _, metrics = jax.jit(trainer.train)(run_keys(config), stack_hyperparameters(config))
    metrics = jax.device_get(metrics)
    np.testing.assert_array_equal(metrics["episodes"], 10)
    np.testing.assert_array_equal(metrics["train_success_rate"], 1.0)


def test_sweep_trials_that_draw_random_actions_get_a_program_of_their_own():
    """The sweep batches trials by the compiled program they need: random actions (and
    the actor's average) are static choices made from traced values, so a trial with
    them does not share the program of one without."""
    from pcljax.config_files import resolve
    from pcljax.sweep import shape_key

    plain = resolve(overrides=["sac.random_action_prob=0"])
    assert shape_key(plain) == shape_key(resolve(overrides=["sac.learning_rate=0.0005"]))
    assert shape_key(plain) != shape_key(resolve(overrides=["sac.random_action_prob=0.1"]))
    assert shape_key(plain) != shape_key(resolve(overrides=["sac.actor_ema_rate=1"]))
