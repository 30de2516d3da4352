"""VDS: the disagreement and the sampling probabilities against numpy and a Monte Carlo
count, the ensemble's TD learning, and its goals in the goal space and free cells."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcljax import replay as rb
from pcljax import vds
from pcljax.config_files import resolve
from pcljax.curriculum import AgentView, make_curriculum
from pcljax.traced import hyperparameters


def test_disagreement_and_probabilities_match_numpy():
    values = np.random.default_rng(0).normal(size=(5, 7)).astype(np.float32)
    spread = vds.disagreement(jnp.asarray(values))
    np.testing.assert_allclose(np.asarray(spread), np.std(values, axis=0), rtol=1e-5)
    p = vds.sampling_probabilities(spread)
    np.testing.assert_allclose(np.asarray(p), np.std(values, 0) / np.std(values, 0).sum(),
                               rtol=1e-5)
    # members that all agree: uniform
    same = vds.sampling_probabilities(vds.disagreement(jnp.ones((3, 4))))
    np.testing.assert_allclose(np.asarray(same), np.full(4, 0.25))


def curriculum_of(env_name, *overrides):
    config = resolve(env=env_name, curriculum="vds", overrides=[
        "sac.hidden=[8]", *overrides])
    env = envs.make(config.env, **config.env_options)
    return env, make_curriculum(config, env), hyperparameters(config)


def test_choices_follow_the_probabilities():
    """A Monte Carlo count of `choose`'s draws against each candidate's share of the
    disagreement."""
    env, cur, hp = curriculum_of("dc_motor", "vds.num_candidates=4")
    spread = jnp.array([0.1, 0.0, 0.3, 0.6])
    prepared = {"goals": jnp.arange(4.0)[:, None], "disagreement": spread}
    n = 20000
    state = cur.init(jax.random.key(0), hp)._replace(learned=jnp.ones((), bool))

    def counted(state):
        goals, info = jax.jit(jax.vmap(lambda k: cur.choose(state, prepared, k, hp)[1:]))(
            jax.random.split(jax.random.key(0), n))
        return goals, info, np.bincount(np.asarray(goals[:, 0]).astype(int), minlength=4)

    # before the ensemble's first update: uniform
    _, _, counts = counted(state._replace(learned=jnp.zeros((), bool)))
    np.testing.assert_allclose(counts / n, 0.25, atol=4 * np.sqrt(0.25 / n))
    goals, info, counts = counted(state)
    expected = np.array([0.1, 0.0, 0.3, 0.6])
    assert counts[1] == 0
    np.testing.assert_allclose(counts / n, expected, atol=4 * np.sqrt(0.25 / n))
    np.testing.assert_allclose(np.asarray(info["chosen_probability"]),
                               4 * expected[np.asarray(goals[:, 0]).astype(int)], rtol=1e-5)


def test_ensemble_learns_its_td_targets():
    """Every stored step succeeds with reward 1 (no bootstrap): each member's Q goes to
    1. Every step fails with reward 0 at gamma 0: Q goes to 0. (A target that
    bootstrapped through the terminal, or forgot the reward, fails one of the two.)"""
    env, cur, hp = curriculum_of("dc_motor", "vds.learning_rate=0.01", "vds.batch_size=16",
                                 "vds.tau=1")  # targets follow at once: a bootstrap shows
    T, obs = 16, int(env.observation_size)
    rng = np.random.default_rng(1)
    replay = rb.init(T, 1, obs, env.action_size, env.goal_size)._replace(
        obs=jnp.asarray(rng.normal(size=(T, 1, obs)), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(T, 1, obs)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (T, 1, env.action_size)), jnp.float32),
        goal=jnp.asarray(rng.uniform(-1, 1, (T, 1, 1)), jnp.float32), size=jnp.int32(T))
    agent = AgentView(lambda obs, goals: jnp.zeros((*obs.shape[:-1], env.action_size)), None)
    x = jnp.concatenate([replay.obs[:, 0], replay.goal[:, 0]], axis=-1)

    def trained(replay, hp):
        def step(state, key):
            return cur.learn(state, key, replay, agent, hp)[0], None

        state = jax.lax.scan(step, cur.init(jax.random.key(0), hp),
                             jax.random.split(jax.random.key(1), 300))[0]
        return cur.values(state.params, x, replay.action[:, 0])

    success = replay._replace(reward=jnp.ones((T, 1)), terminal=jnp.ones((T, 1)))
    np.testing.assert_allclose(np.asarray(jax.jit(trained)(success, hp)), 1.0, atol=0.1)
    myopic = {**hp, "sac": {**hp["sac"], "gamma": jnp.float32(0.0)}}
    failure = replay._replace(reward=jnp.zeros((T, 1)), terminal=jnp.zeros((T, 1)))
    np.testing.assert_allclose(np.asarray(jax.jit(trained)(failure, myopic)), 0.0, atol=0.1)


@pytest.mark.parametrize("reward_type", ["hold", "per_step"])
def test_disagreement_counts_only_values_a_return_can_take(reward_type):
    """Members predicting outside [0, the return of an episode within tolerance from its
    first step] disagree only as far as their predictions clipped to it do."""
    env, cur, hp = curriculum_of("dc_motor", "vds.num_candidates=3",
                                 f"env_options.reward={reward_type}")
    top = float(env.arrival_value(hp["sac"]["gamma"]))
    predictions = jnp.array([[-5.0, 0.2 * top, 3 * top], [0.0, 0.6 * top, top + 1.0]])
    cur.values = lambda params, x, actions: predictions  # the members' predictions [N, M]
    agent = AgentView(lambda obs, goals: jnp.zeros((*obs.shape[:-1], env.action_size)), None)
    spread = cur.prepare(cur.init(jax.random.key(0), hp), jax.random.key(1),
                         jnp.zeros(int(env.observation_size)), agent, hp)["disagreement"]
    clipped = np.clip(np.asarray(predictions), 0.0, top)
    np.testing.assert_allclose(np.asarray(spread), np.std(clipped, axis=0), rtol=1e-5)
    assert float(spread[0]) == 0.0 and float(spread[2]) == 0.0


@pytest.mark.parametrize("env_name", ["dc_motor", "point_maze/u"])
def test_goals_in_the_goal_space_and_free_cells(env_name):
    env, cur, hp = curriculum_of(env_name, "vds.num_candidates=32")
    state = cur.init(jax.random.key(0), hp)
    s0 = jnp.zeros(int(env.observation_size))
    agent = AgentView(lambda obs, goals: jnp.zeros((*obs.shape[:-1], env.action_size)), None)
    goals = np.asarray(jax.jit(jax.vmap(lambda k: cur.propose(state, k, s0, agent, hp)[1]))(
        jax.random.split(jax.random.key(1), 64)))
    assert np.all(goals >= env.goal_low) and np.all(goals <= env.goal_high)
    assert len(np.unique(goals.round(5), axis=0)) > 32  # drawn, not one fixed goal
    if hasattr(env, "is_free"):
        assert bool(jnp.all(env.is_free(jnp.asarray(goals))))
