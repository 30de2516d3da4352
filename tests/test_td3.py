"""TD3's pieces against hand computation (numpy), and TD3 through the trainer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.config_files import resolve
from pcljax.runs import run_keys, stack_hyperparameters
from pcljax.td3 import TD3
from pcljax.trainer import make_train

HP = {"learning_rate": jnp.float32(1e-3), "gamma": jnp.float32(0.9), "tau": jnp.float32(0.1),
      "action_noise": jnp.float32(0.1), "target_noise": jnp.float32(0.5),
      "target_noise_clip": jnp.float32(0.3)}


@pytest.fixture(scope="module")
def agent(agent_batch):
    td3 = TD3(obs_size=3, goal_size=2, action_size=2, hidden=(16, 16), policy_delay=2)
    state = td3.init(jax.random.key(0), HP)
    batch = agent_batch
    # targets that differ from the online networks, so the tests see which is used
    state = state._replace(
        target_critic_params=jax.tree.map(lambda p: p * 0.5, state.critic_params),
        target_actor_params=jax.tree.map(lambda p: p * 3.0, state.actor_params))
    return td3, state, batch


def numpy_mlp(params: dict, x: np.ndarray, layers: list[str]) -> np.ndarray:
    """Dense -> ReLU blocks then a linear head, from a flax params dict by hand."""
    for i, name in enumerate(layers):
        layer = params[name]
        x = x @ np.asarray(layer["kernel"]) + np.asarray(layer["bias"])
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def numpy_actor(params: dict, x: np.ndarray) -> np.ndarray:
    p = params["params"]
    hidden = numpy_mlp(p["MLP_0"], x, ["Dense_0", "Dense_1"])
    return np.tanh(np.maximum(hidden, 0.0) @ np.asarray(p["Dense_0"]["kernel"])
                   + np.asarray(p["Dense_0"]["bias"]))


def numpy_twin_q(params: dict, x: np.ndarray, action: np.ndarray) -> np.ndarray:
    """[2, B]: both Q networks of the vmapped ensemble, each by hand."""
    ensemble = params["params"]["VmapQNetwork_0"]
    xa = np.concatenate([x, action], axis=-1)
    out = []
    for i in range(2):
        one = jax.tree.map(lambda leaf, i=i: np.asarray(leaf)[i], ensemble)
        hidden = np.maximum(numpy_mlp(one["MLP_0"], xa, ["Dense_0", "Dense_1"]), 0.0)
        out.append((hidden @ one["Dense_0"]["kernel"] + one["Dense_0"]["bias"])[:, 0])
    return np.stack(out)


def test_networks_match_the_hand_computation(agent):
    td3, state, batch = agent
    x = np.asarray(batch["x"])
    np.testing.assert_allclose(np.asarray(td3.deterministic_action(state.actor_params, x)),
                               numpy_actor(state.actor_params, x), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(td3.critic.apply(state.critic_params, x, batch["action"])),
        numpy_twin_q(state.critic_params, x, np.asarray(batch["action"])),
        rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["sac", "td3"])
def test_value_is_the_smaller_of_the_twin_q(agent_batch, name):
    """`Agent.value` (what MEGA's cutoff reads) of both agents: min over the twin
    critics, each computed by hand."""
    from pcljax.agent import AGENTS

    cls = AGENTS.get(name)
    agent = cls(obs_size=3, goal_size=2, action_size=2, hidden=(16, 16))
    hp = {"init_temperature": jnp.float32(0.1), **HP}
    params = agent.init(jax.random.key(4), hp).critic_params
    x, action = np.asarray(agent_batch["x"]), np.asarray(agent_batch["action"])
    np.testing.assert_allclose(np.asarray(agent.value(params, x, action)),
                               numpy_twin_q(params, x, action).min(axis=0), rtol=1e-5,
                               atol=1e-6)


def test_critic_loss_smooths_the_target_policy_and_takes_the_smaller_q(agent):
    td3, state, batch = agent
    key = jax.random.key(5)
    loss, _ = td3.critic_loss(state.critic_params, state, batch, key, HP)
    next_x = np.asarray(batch["next_x"])
    eps = 0.5 * np.asarray(jax.random.normal(key, (32, 2)))
    assert np.mean(np.abs(eps) > 0.3) > 0.2  # the clip acts on this draw
    next_action = np.clip(numpy_actor(state.target_actor_params, next_x)
                          + np.clip(eps, -0.3, 0.3), -1, 1)
    next_q = numpy_twin_q(state.target_critic_params, next_x, next_action)
    y = np.asarray(batch["reward"]) + 0.9 * (1 - np.asarray(batch["terminal"])) * next_q.min(0)
    q = numpy_twin_q(state.critic_params, np.asarray(batch["x"]), np.asarray(batch["action"]))
    expected = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def test_actor_loss_is_minus_the_first_q_of_the_policy_action(agent):
    td3, state, batch = agent
    x = np.asarray(batch["x"])
    loss = td3.actor_loss(state.actor_params, state.critic_params, batch["x"])
    q = numpy_twin_q(state.critic_params, x, numpy_actor(state.actor_params, x))
    np.testing.assert_allclose(float(loss), -q[0].mean(), rtol=1e-5)


def test_actor_and_targets_move_only_every_policy_delay_updates(agent):
    td3, state, batch = agent
    update = jax.jit(td3.update)
    first, metrics = update(state, batch, jax.random.key(1), HP)

    def same(a, b):
        return all(bool(jnp.all(x == y)) for x, y in zip(jax.tree.leaves(a),
                                                          jax.tree.leaves(b), strict=True))

    assert not same(first.critic_params, state.critic_params)
    assert same(first.actor_params, state.actor_params)
    assert same(first.target_actor_params, state.target_actor_params)
    assert same(first.target_critic_params, state.target_critic_params)
    assert np.isfinite(float(metrics["actor_loss"]))
    second, _ = update(first, batch, jax.random.key(2), HP)
    assert not same(second.actor_params, first.actor_params)
    for online, target, before in (
            (second.actor_params, second.target_actor_params, first.target_actor_params),
            (second.critic_params, second.target_critic_params, first.target_critic_params)):
        want = jax.tree.map(lambda t, c: 0.9 * t + 0.1 * c, before, online)
        for got, expected in zip(jax.tree.leaves(target), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-5,
                                       atol=1e-7)
    third, _ = update(second, batch, jax.random.key(3), HP)
    assert same(third.actor_params, second.actor_params)
    assert int(third.updates) == 3


def test_behaviour_noise_has_the_action_noise_scale(agent):
    td3, state, _ = agent
    x = jnp.zeros((20000, 5))
    exploration = td3.init_exploration(jax.random.key(0), state.actor_params, 20000, HP)
    actions = np.asarray(td3.explore(state.actor_params, x, exploration, jax.random.key(4)))
    mean = np.asarray(td3.deterministic_action(state.actor_params, x[:1]))[0]
    assert np.all(np.abs(mean) < 0.6)  # far from the clip at +-1, at 4 noise stds
    np.testing.assert_allclose((actions - mean).std(axis=0), 0.1, rtol=0.03)
    np.testing.assert_allclose((actions - mean).mean(axis=0), 0.0, atol=0.003)


def test_td3_trains_in_the_loop_and_varies_its_noise(tiny_overrides):
    """--agent td3 runs the whole program; its traced behaviour noise varies per run."""
    tiny = [o.replace("sac.", "td3.") for o in tiny_overrides]
    config = resolve(overrides=[*tiny, "vary.td3.action_noise=[0.05, 0.3]"], agent="td3",
                     steps=400, seeds=1)
    trainer = make_train(config)
    state, metrics = jax.jit(trainer.train)(run_keys(config), stack_hyperparameters(config))
    np.testing.assert_allclose(np.asarray(state.runs.exploration)[:, 0], [0.05, 0.3])
    assert int(state.runs.agent.updates[0]) == 400 - 200 + 1
    for name in ("td3/critic_loss", "td3/actor_loss", "td3/q_mean"):
        assert np.all(np.isfinite(metrics[name])), name
    assert "td3/temperature" not in metrics and "sac/temperature" not in metrics


def test_only_the_agent_in_use_is_checked_and_searched():
    """An unused agent's section neither refuses a config nor enters a sweep's space."""
    from pcljax import sweep
    from pcljax.config_fields import ConfigError

    small = ["replay.capacity=200", "sac.batch_size=32", "pcl.mdn.batch_size=32"]
    resolve(overrides=small)  # td3.batch_size (256) exceeds the replay, but TD3 is unused
    with pytest.raises(ConfigError, match="td3.batch_size"):
        resolve(overrides=small, agent="td3")
    names = [p.name for p in sweep.search_space(resolve(agent="td3"))]
    assert names == ["td3.train_every", "td3.batch_size", "td3.hidden", "td3.learning_rate"]
