"""gSDE against stable-baselines3's formulas: a numpy computation of them (always), and
SB3's own SAC actor with `use_sde=True` when SB3 is installed (the `baselines` extra)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from pcljax.config_fields import ConfigError
from pcljax.config_files import resolve
from pcljax.exploration import GaussianPolicy, GSDEPolicy
from pcljax.sac import SAC

IN, HIDDEN, A, BATCH = 5, (16, 12), 2, 64


@pytest.fixture(scope="module")
def gsde():
    policy = GSDEPolicy(HIDDEN, A, log_std_init=-3.0, clip_mean=2.0)
    params = policy.network.init(jax.random.key(0), jnp.zeros((1, IN)))
    # a log_std that differs per entry, and a mean bias that makes the clip of the
    # first action's mean at 2 act on most inputs
    rng = np.random.default_rng(0)
    params["params"]["log_std"] = jnp.asarray(rng.uniform(-2.5, -0.5, (HIDDEN[-1], A)),
                                              jnp.float32)
    params["params"]["Dense_0"]["bias"] = jnp.asarray([2.5, 0.0], jnp.float32)
    x = jnp.asarray(rng.normal(size=(BATCH, IN)), jnp.float32)
    noise = policy.draw_noise(jax.random.key(3))
    return policy, params, x, noise


def numpy_gsde(params, x, noise, at=None):
    """SB3's gSDE (full_std, no expln, learn_features, squashed, Hardtanh(-2, 2) mean):
    actions, log-probabilities (of the actions `at` if given: SB3 takes atanh of the
    float32 action, which near +-1 amplifies its rounding), the deterministic action and
    the exploration matrix, in float64."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)["params"]
    z = np.asarray(x, np.float64)
    for layer in ("Dense_0", "Dense_1"):
        z = np.maximum(z @ p["MLP_0"][layer]["kernel"] + p["MLP_0"][layer]["bias"], 0)
    mean = np.clip(z @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"], -2, 2)
    std = np.exp(p["log_std"])
    W = std * np.asarray(noise, np.float64)
    action = np.tanh(mean + z @ W)
    at = action if at is None else np.asarray(at, np.float64)
    scale = np.sqrt(z**2 @ std**2 + 1e-6)
    limit = 1 - np.finfo(np.float32).eps
    pre = np.arctanh(np.clip(at, -limit, limit))
    log_prob = (norm.logpdf(pre, mean, scale) - np.log(1 - np.tanh(pre) ** 2 + 1e-6)).sum(-1)
    return action, log_prob, np.tanh(mean), W


def test_gsde_matches_numpy_sb3_formulas(gsde):
    policy, params, x, noise = gsde
    ours_action, ours_log_prob = policy.sample(params, x, noise)
    action, log_prob, mode, W = numpy_gsde(params, x, noise, at=ours_action)
    np.testing.assert_allclose(np.asarray(ours_action), action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ours_log_prob), log_prob, rtol=1e-4, atol=1e-4)
    # the entropy estimate SAC logs and learns the temperature from: -mean log pi
    np.testing.assert_allclose(-float(jnp.mean(ours_log_prob)), -log_prob.mean(), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(policy.mode(params, x)), mode, rtol=1e-6, atol=1e-6)
    assert np.any(np.abs(mode) > np.tanh(2) - 1e-6)  # the clip of the mean is exercised
    # acting with one frozen matrix per env gives the same actions as the batch sample
    per_env = jnp.broadcast_to(jnp.asarray(W, jnp.float32), (BATCH, *W.shape))
    np.testing.assert_allclose(np.asarray(policy.explore(params, x, per_env, None)), action,
                               rtol=1e-5, atol=1e-6)


def test_gsde_redraw_and_update_noise(gsde):
    policy, params, x, _ = gsde
    first = policy.init_exploration(jax.random.key(1), params, 3)
    assert first.shape == (3, HIDDEN[-1], A)
    assert not np.allclose(first[0], first[1])  # each env its own matrix
    # W ~ N(0, exp(log_std)^2): the standardised entries are standard normal
    many = policy.init_exploration(jax.random.key(2), params, 2000)
    standard = np.asarray(many / jnp.exp(params["params"]["log_std"]))
    assert abs(standard.mean()) < 0.01 and abs(standard.std() - 1) < 0.01
    fresh = policy.redraw(first, params, jax.random.key(4))
    assert fresh.shape == first.shape and not np.allclose(np.asarray(fresh), np.asarray(first))
    # one SAC update's next-state and current-state samples share one matrix (SB3 draws
    # one per gradient step); the Gaussian policy's are independent
    critic_noise, actor_noise = policy.update_noise(jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(critic_noise), np.asarray(actor_noise))
    gaussian = GaussianPolicy(HIDDEN, A)
    critic_key, actor_key = gaussian.update_noise(jax.random.key(5))
    assert not np.array_equal(jax.random.key_data(critic_key), jax.random.key_data(actor_key))


def test_gsde_log_std_learns_through_the_sac_update():
    """log_std gets gradients (through the variance and the sampled actions) and the
    update runs end to end with the gSDE actor."""
    sac = SAC(obs_size=3, goal_size=2, action_size=A, hidden=(16, 16), exploration="gsde")
    hp = {"learning_rate": jnp.float32(1e-3), "gamma": jnp.float32(0.98),
          "tau": jnp.float32(0.005), "init_temperature": jnp.float32(1.0)}
    state = sac.init(jax.random.key(0), hp)
    rng = np.random.default_rng(1)
    batch = {"x": jnp.asarray(rng.normal(size=(32, 5)), jnp.float32),
             "action": jnp.asarray(rng.uniform(-1, 1, (32, A)), jnp.float32),
             "reward": jnp.asarray(rng.integers(0, 2, 32), jnp.float32),
             "next_x": jnp.asarray(rng.normal(size=(32, 5)), jnp.float32),
             "terminal": jnp.zeros(32, jnp.float32)}
    new, metrics = jax.jit(sac.update)(state, batch, jax.random.key(2), hp)
    before = state.actor_params["params"]["log_std"]
    assert float(jnp.max(jnp.abs(new.actor_params["params"]["log_std"] - before))) > 0
    np.testing.assert_allclose(np.asarray(before), -3.0)
    assert np.isfinite(float(metrics["actor_loss"])) and np.isfinite(float(metrics["entropy"]))


def test_sb3_state_dependent_noise_distribution_agrees(gsde):
    """SB3's own SAC actor (use_sde=True, log_std_init -3, clip_mean 2, full_std) with our
    weights and exploration matrix gives the same actions and log-probabilities."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    from gymnasium import spaces
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import Actor

    policy, params, x, noise = gsde
    obs_space = spaces.Box(-np.inf, np.inf, (IN,), np.float32)
    actor = Actor(obs_space, spaces.Box(-1, 1, (A,), np.float32), list(HIDDEN),
                  FlattenExtractor(obs_space), IN, use_sde=True, log_std_init=-3.0,
                  full_std=True, clip_mean=2.0)
    p = jax.tree.map(lambda a: torch.tensor(np.asarray(a)), params)["params"]
    with torch.no_grad():
        for linear, layer in zip((actor.latent_pi[0], actor.latent_pi[2]),
                                 (p["MLP_0"]["Dense_0"], p["MLP_0"]["Dense_1"]), strict=True):
            linear.weight.copy_(layer["kernel"].T)
            linear.bias.copy_(layer["bias"])
        actor.mu[0].weight.copy_(p["Dense_0"]["kernel"].T)
        actor.mu[0].bias.copy_(p["Dense_0"]["bias"])
        actor.log_std.copy_(p["log_std"])
        actor.action_dist.exploration_mat = torch.exp(actor.log_std) * torch.tensor(
            np.asarray(noise))
        obs = torch.tensor(np.asarray(x))
        sb3_action, sb3_log_prob = actor.action_log_prob(obs)
        sb3_mode = actor(obs, deterministic=True)
    ours_action, ours_log_prob = policy.sample(params, x, noise)
    np.testing.assert_allclose(np.asarray(ours_action), sb3_action.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ours_log_prob), sb3_log_prob.numpy(), rtol=1e-4,
                               atol=1e-4)
    np.testing.assert_allclose(np.asarray(policy.mode(params, x)), sb3_mode.numpy(), rtol=1e-5,
                               atol=1e-6)


@pytest.mark.parametrize("override, message", [
    ("sac.exploration=ou", "sac.exploration must be gaussian or gsde"),
    ("sac.gsde_redraw_every=0", "sac.gsde_redraw_every must be >= 1"),
    ("eval_policy=noisy", "eval_policy must be deterministic or exploring"),
])
def test_bad_exploration_settings_are_refused(override, message):
    with pytest.raises(ConfigError, match=message):
        resolve(overrides=[override])


@pytest.mark.parametrize("every, redraws", [(None, [4, 6, 8, 10, 12, 14, 16]),
                                            (6, [3, 6, 9, 12, 15]),
                                            (5, [3, 5, 8, 10, 13, 15])])
def test_trainer_redraws_the_exploration_matrix_on_schedule(tiny_overrides, every, redraws):
    """Unset: each env's matrix changes only at the SAC update calls (2 envs: every 2
    iterations once learning starts at env step 8, iteration 4), as in the authors'
    loop; N: at the iteration that reaches each multiple of N env steps (2 per
    iteration)."""
    from pcljax.trainer import make_train, run_keys, stack_hyperparameters

    overrides = [*tiny_overrides, "sac.exploration=gsde", "sac.warmup_steps=8",
                 "sac.batch_size=8", "sac.train_every=4", "num_envs=2", "eval_every=2",
                 "env_options.dynamics=gym_dcmotor", "eval_policy=exploring"]
    if every is not None:
        overrides.append(f"sac.gsde_redraw_every={every}")
    config = resolve(overrides=overrides, steps=32, seeds=2)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.jit(trainer.init)(run_keys(config), hp)
    iteration = jax.jit(lambda s: trainer.iteration(s, hp)[0])
    changed = []
    for i in range(1, 17):
        new = iteration(state)
        if not np.array_equal(np.asarray(new.runs.exploration), np.asarray(state.runs.exploration)):
            changed.append(i)
        state = new
    assert changed == redraws
    matrices = np.asarray(state.runs.exploration)
    assert matrices.shape == (2, 2, 32, 1) and not np.allclose(matrices[:, 0], matrices[:, 1])
