"""SAC's pieces against hand computation (numpy / scipy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from pcljax.exploration import tanh_gaussian as policy_distribution
from pcljax.sac import SAC

HP = {"learning_rate": jnp.float32(1e-3), "gamma": jnp.float32(0.9), "tau": jnp.float32(0.1),
      "init_temperature": jnp.float32(0.5)}


@pytest.fixture(scope="module")
def agent(agent_batch):
    sac = SAC(obs_size=3, goal_size=2, action_size=2, hidden=(16, 16))
    state = sac.init(jax.random.key(0), HP)
    batch = agent_batch
    # make the target differ from the online critic so the test sees which is used
    state = state._replace(target_critic_params=jax.tree.map(
        lambda p: p * 0.5, state.critic_params))
    return sac, state, batch


def test_tanh_gaussian_log_prob_matches_scipy():
    mean = np.array([[0.3, -1.2]], np.float32)
    log_std = np.array([[-0.5, 0.2]], np.float32)
    dist = policy_distribution(jnp.asarray(mean), jnp.asarray(log_std))
    u = np.array([[0.7, -0.4]])
    a = np.tanh(u)
    expected = norm.logpdf(u, mean, np.exp(log_std)).sum() - np.log(1 - a**2).sum()
    np.testing.assert_allclose(float(dist.log_prob(jnp.asarray(a, jnp.float32))[0]), expected,
                               rtol=1e-4)


def test_critic_loss_matches_soft_bellman_target(agent):
    sac, state, batch = agent
    key = jax.random.key(5)
    loss, _ = sac.critic_loss(state.critic_params, state, batch, key, HP)
    next_a, next_logp = sac.sample_action(state.actor_params, batch["next_x"], key)
    next_q = np.asarray(sac.critic.apply(state.target_critic_params, batch["next_x"], next_a))
    q = np.asarray(sac.critic.apply(state.critic_params, batch["x"], batch["action"]))
    alpha = 0.5
    y = np.asarray(batch["reward"]) + 0.9 * (1 - np.asarray(batch["terminal"])) * (
        next_q.min(axis=0) - alpha * np.asarray(next_logp))
    expected = 0.5 * ((q[0] - y) ** 2).mean() + 0.5 * ((q[1] - y) ** 2).mean()
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def test_actor_and_temperature_losses(agent):
    sac, state, batch = agent
    key = jax.random.key(7)
    loss, logp = sac.actor_loss(state.actor_params, state.critic_params, state.log_alpha,
                                batch["x"], key)
    a, logp_ref = sac.sample_action(state.actor_params, batch["x"], key)
    q = np.asarray(sac.critic.apply(state.critic_params, batch["x"], a)).min(axis=0)
    np.testing.assert_allclose(float(loss), (0.5 * np.asarray(logp_ref) - q).mean(), rtol=1e-5)
    grad = jax.grad(sac.temperature_loss)(state.log_alpha, logp)
    np.testing.assert_allclose(float(grad), -(np.asarray(logp) + sac.target_entropy).mean(),
                               rtol=1e-5)
    assert sac.target_entropy == -2.0


def test_update_steps_every_part_and_polyak_averages(agent):
    sac, state, batch = agent
    new, metrics = jax.jit(sac.update)(state, batch, jax.random.key(1), HP)
    changed = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.critic_params,
                           state.critic_params)
    assert all(jax.tree.leaves(changed))
    assert bool(jnp.any(new.actor_params["params"]["Dense_0"]["kernel"]
                        != state.actor_params["params"]["Dense_0"]["kernel"]))
    assert float(new.log_alpha) != float(state.log_alpha)
    expected = jax.tree.map(lambda t, c: 0.9 * t + 0.1 * c, state.target_critic_params,
                            new.critic_params)
    for got, want in zip(jax.tree.leaves(new.target_critic_params), jax.tree.leaves(expected),
                         strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-7)
    assert int(new.updates) == 1 and np.isfinite(float(metrics["critic_loss"]))


def test_adam_step_size_is_the_learning_rate(agent):
    """The first Adam step moves each parameter by ~lr (bias-corrected m/sqrt(v) = sign)."""
    sac, state, batch = agent
    new, _ = sac.update(state, batch, jax.random.key(2), HP)
    before = np.asarray(state.critic_params["params"]["VmapQNetwork_0"]["Dense_0"]["kernel"])
    after = np.asarray(new.critic_params["params"]["VmapQNetwork_0"]["Dense_0"]["kernel"])
    step = np.abs(after - before)
    moved = step[step > 0]
    np.testing.assert_allclose(np.median(moved), 1e-3, rtol=0.05)


def test_fixed_temperature_stays():
    sac = SAC(3, 2, 2, hidden=(8,), learn_temperature=False)
    state = sac.init(jax.random.key(0), HP)
    batch = {"x": jnp.zeros((4, 5)), "action": jnp.zeros((4, 2)), "reward": jnp.zeros(4),
             "next_x": jnp.zeros((4, 5)), "terminal": jnp.zeros(4)}
    new, _ = sac.update(state, batch, jax.random.key(0), HP)
    assert float(new.log_alpha) == pytest.approx(np.log(0.5))
