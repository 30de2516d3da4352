"""SAC's policies and their noise processes: the seam where exploration is chosen.

A policy is an actor network plus the noise that turns its output into actions:

- `GaussianPolicy`: a tanh-squashed diagonal Gaussian with a state-dependent std head,
  fresh noise every step (Haarnoja et al. 2018; pcljax's default).
- `GSDEPolicy`: generalised state-dependent exploration (Raffin et al. 2022, gSDE) as
  stable-baselines3 2.4 defines it for SAC (`StateDependentNoiseDistribution` with
  `full_std=True`, `use_expln=False`, `learn_features=True`, `squash_output=True`, the
  actor's `clip_mean` Hardtanh): the pre-squash action is mean(s) + z(s) W, with z(s)
  the actor's last hidden layer and W an exploration matrix drawn from
  N(0, exp(log_std)^2), log_std a learned [latent, A] parameter. W is held fixed
  between redraws, so between them the behaviour policy is a deterministic, perturbed
  controller; its log-density is that of N(mean, sqrt(z^2 exp(log_std)^2 + 1e-6)).

Both share one interface, so SAC and the trainer never branch on the kind:
`sample(params, x, noise)` (a batch of actions and log-probabilities; `noise` is what
`draw_noise(key)` returns, one draw for the whole batch), `update_noise(key)` (the noise
of one SAC update's next-state and current-state samples: independent for the Gaussian,
one matrix for both under gSDE, as SB3 draws one per gradient step), `mode(params, x)`
(the deterministic action), and for acting in the envs `init_exploration(key, params, E)`,
`explore(params, x, exploration, key)` and `redraw(exploration, params, key)` (the
trainer calls it only at the steps where the noise is redrawn).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

from pcljax.networks import MLP

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
#: added to the gSDE variance (SB3's `StateDependentNoiseDistribution.epsilon`) and
#: inside the log of its squash correction (SB3's `TanhBijector.epsilon`)
GSDE_EPSILON = 1e-6


class GaussianActor(nn.Module):
    """Mean and log-std of the pre-squash Gaussian."""

    hidden: Sequence[int]
    action_size: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden, self.layer_norm)(x)
        mean = nn.Dense(self.action_size)(x)
        log_std = jnp.clip(nn.Dense(self.action_size)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


def tanh_gaussian(mean: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """tanh(N(mean, exp(log_std))) with an exact log-density (distrax's Tanh bijector)."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


class GaussianPolicy:
    """i.i.d. tanh-Gaussian noise, drawn anew for every action."""

    def __init__(self, hidden: Sequence[int], action_size: int, layer_norm: bool = False):
        self.network = GaussianActor(tuple(hidden), action_size, layer_norm)

    def draw_noise(self, key: jax.Array) -> jax.Array:
        return key

    def update_noise(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return tuple(jax.random.split(key))

    def sample(self, params: dict, x: jax.Array, noise: jax.Array):
        mean, log_std = self.network.apply(params, x)
        return tanh_gaussian(mean, log_std).sample_and_log_prob(seed=noise)

    def mode(self, params: dict, x: jax.Array) -> jax.Array:
        return jnp.tanh(self.network.apply(params, x)[0])

    def init_exploration(self, key: jax.Array, params: dict, num_envs: int) -> Any:
        return ()

    def explore(self, params: dict, x: jax.Array, exploration: Any, key: jax.Array):
        return self.sample(params, x, key)[0]

    def redraw(self, exploration: Any, params: dict, key: jax.Array) -> Any:
        return exploration


class GSDEActor(nn.Module):
    """Clipped mean, latent features z(s) and the [latent, A] log-std parameter."""

    hidden: Sequence[int]
    action_size: int
    log_std_init: float
    clip_mean: float
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        latent = MLP(self.hidden, self.layer_norm)(x)
        mean = nn.Dense(self.action_size)(latent)
        if self.clip_mean > 0:
            mean = jnp.clip(mean, -self.clip_mean, self.clip_mean)
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init),
                             (self.hidden[-1], self.action_size))
        return mean, latent, log_std


def gsde_log_prob(mean: jax.Array, latent: jax.Array, log_std: jax.Array,
                  action: jax.Array) -> jax.Array:
    """SB3's gSDE log-density of squashed actions: the Gaussian log-density of
    atanh(action) (clipped to +-(1 - float eps)) under N(mean, sqrt(z^2 std^2 + 1e-6)),
    minus sum log(1 - action^2 + 1e-6)."""
    variance = (latent**2) @ jnp.exp(log_std) ** 2 + GSDE_EPSILON
    limit = 1.0 - jnp.finfo(action.dtype).eps
    pre_squash = jnp.arctanh(jnp.clip(action, -limit, limit))
    gaussian = -0.5 * ((pre_squash - mean) ** 2 / variance + jnp.log(2 * jnp.pi * variance))
    correction = jnp.log(1.0 - jnp.tanh(pre_squash) ** 2 + GSDE_EPSILON)
    return jnp.sum(gaussian - correction, axis=-1)


class GSDEPolicy:
    """gSDE as SB3 defines it (module docstring). `noise` is a standard-normal matrix
    [latent, A], turned into W = exp(log_std) * noise inside `sample`, so the gradient
    reaches log_std through the sampled actions too (SB3's reparametrised `rsample`)."""

    def __init__(self, hidden: Sequence[int], action_size: int, log_std_init: float = -3.0,
                 clip_mean: float = 2.0, layer_norm: bool = False):
        self.network = GSDEActor(tuple(hidden), action_size, log_std_init, clip_mean,
                                 layer_norm)
        self.shape = (int(hidden[-1]), action_size)

    def draw_noise(self, key: jax.Array) -> jax.Array:
        return jax.random.normal(key, self.shape)

    def update_noise(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        noise = self.draw_noise(key)
        return noise, noise

    def sample(self, params: dict, x: jax.Array, noise: jax.Array):
        mean, latent, log_std = self.network.apply(params, x)
        return self.act_and_log_prob(mean, latent, log_std, jnp.exp(log_std) * noise)

    @staticmethod
    def act_and_log_prob(mean, latent, log_std, matrix):
        """tanh(mean + z W) (W [latent, A], or one per row: [..., latent, A]) and its
        log-density."""
        action = jnp.tanh(mean + jnp.einsum("...l,...la->...a", latent, matrix))
        return action, gsde_log_prob(mean, latent, log_std, action)

    def mode(self, params: dict, x: jax.Array) -> jax.Array:
        return jnp.tanh(self.network.apply(params, x)[0])

    def init_exploration(self, key: jax.Array, params: dict, num_envs: int) -> jax.Array:
        """One exploration matrix W per env: [E, latent, A]."""
        return self.redraw(jnp.zeros((num_envs, *self.shape)), params, key)

    def explore(self, params: dict, x: jax.Array, exploration: jax.Array, key: jax.Array):
        mean, latent, log_std = self.network.apply(params, x)
        return self.act_and_log_prob(mean, latent, log_std, exploration)[0]

    def redraw(self, exploration: jax.Array, params: dict, key: jax.Array) -> jax.Array:
        """Fresh matrices from the current log_std."""
        std = jnp.exp(params["params"]["log_std"])
        return std * jax.random.normal(key, exploration.shape)


def make_policy(exploration: str, hidden: Sequence[int], action_size: int,
                log_std_init: float = -3.0, clip_mean: float = 2.0, layer_norm: bool = False):
    """The policy of an exploration kind: "gaussian" or "gsde" (`layer_norm`: in its
    actor's hidden blocks)."""
    if exploration == "gaussian":
        return GaussianPolicy(hidden, action_size, layer_norm)
    if exploration == "gsde":
        return GSDEPolicy(hidden, action_size, log_std_init, clip_mean, layer_norm)
    raise ValueError(f"unknown exploration {exploration!r}; choose gaussian or gsde")
