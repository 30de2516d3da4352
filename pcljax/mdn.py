"""Mixture density network p(g | s, a): a diagonal Gaussian mixture over goals.

Architecture (paper, section 3.1.3): hidden blocks Dense -> nonlinearity -> BatchNorm
-> Dropout, then heads for K mixture logits, K x D means and K x D scales (softplus
plus a floor, so no component collapses to zero width).

Everything that can underflow is computed in log space: log-densities with
`logsumexp`, and the box probability (paper eq. 4 / appendix) with `log_ndtr`
differences. For a diagonal mixture the paper's prefactors cancel and

    P(g in C | s, a) = sum_j phi_j prod_i [Phi(b_ji) - Phi(a_ji)],
    a_ji = (g_i - eps - mu_ji) / sigma_ji,  b_ji = (g_i + eps - mu_ji) / sigma_ji,

which is what `log_box_probability` returns the log of.

Loss (eq. 6, DESIGN.md decision 3):
    lambda1 * mean NLL + lambda2 * ||Theta||^2 + lambda3 * KL(q || p_Theta)
- ||Theta||^2 is taken as the *mean* square of the kernel weights. The paper writes
  the plain sum, but with its lambda2 range (0.1-0.5) the sum over networks of ~1000
  units (||Theta||^2 ~ 10^3 at initialisation) would outweigh the NLL by orders of
  magnitude and drive the network to a constant; the mean keeps the term a regulariser.
- q is the diagonal Gaussian moment-matched to the minibatch targets; KL(q || p) is a
  Monte-Carlo estimate, E_{z~q}[log q(z) - log p(z | s_i, a_i)] averaged over the batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.scipy.special import log_ndtr, logsumexp

from pcljax.optim import injected_step

ACTIVATIONS = {"relu": nn.relu, "tanh": jnp.tanh, "gelu": nn.gelu}
LOG_2PI = jnp.log(2.0 * jnp.pi)


class Mixture(NamedTuple):
    """Diagonal Gaussian mixture parameters; leading batch axes, then K (and D)."""

    logits: jax.Array  # [..., K]
    means: jax.Array  # [..., K, D]
    scales: jax.Array  # [..., K, D]


class MDN(nn.Module):
    hidden: Sequence[int]
    num_mixtures: int
    goal_size: int
    activation: str = "relu"
    dropout: float = 0.1
    min_scale: float = 1e-3

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, train: bool = False) -> Mixture:
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = ACTIVATIONS[self.activation](nn.Dense(width)(x))
            x = nn.BatchNorm(use_running_average=not train, momentum=0.99)(x)
            x = nn.Dropout(self.dropout, deterministic=not train)(x)
        K, D = self.num_mixtures, self.goal_size
        logits = nn.Dense(K)(x)
        means = nn.Dense(K * D)(x).reshape(x.shape[:-1] + (K, D))
        scales = nn.softplus(nn.Dense(K * D)(x)).reshape(x.shape[:-1] + (K, D))
        return Mixture(logits, means, scales + self.min_scale)


# ------------------------------------------------------------------ mixture maths
def log_density(mixture: Mixture, goal: jax.Array) -> jax.Array:
    """log p(goal) under the mixture; goal [..., D] broadcast against the batch axes."""
    z = (goal[..., None, :] - mixture.means) / mixture.scales
    log_component = -0.5 * jnp.sum(z**2 + LOG_2PI, axis=-1) - jnp.sum(
        jnp.log(mixture.scales), axis=-1)
    return logsumexp(jax.nn.log_softmax(mixture.logits) + log_component, axis=-1)


def log1mexp(x: jax.Array) -> jax.Array:
    """log(1 - exp(x)) for x <= 0, accurate at both ends (Maechler 2012)."""
    x = jnp.minimum(x, -1e-30)
    return jnp.where(x > -jnp.log(2.0), jnp.log(-jnp.expm1(x)), jnp.log1p(-jnp.exp(x)))


def log_normal_interval(lower: jax.Array, upper: jax.Array) -> jax.Array:
    """log(Phi(upper) - Phi(lower)) for lower < upper, finite far in either tail.

    An interval wholly above 0 is mirrored below it (Phi(b) - Phi(a) = Phi(-a) - Phi(-b)),
    so the difference is always taken between the smaller, accurately represented tails.
    """
    mirror = lower > 0
    lo = jnp.where(mirror, -upper, lower)
    hi = jnp.where(mirror, -lower, upper)
    log_hi = log_ndtr(hi)
    return log_hi + log1mexp(log_ndtr(lo) - log_hi)


def log_box_probability(mixture: Mixture, goal: jax.Array, half_width: jax.Array) -> jax.Array:
    """log P(goal in C) for the hypercube C = goal +- half_width (paper eq. 4)."""
    g = goal[..., None, :]
    lower = (g - half_width - mixture.means) / mixture.scales
    upper = (g + half_width - mixture.means) / mixture.scales
    log_component = jnp.sum(log_normal_interval(lower, upper), axis=-1)
    return logsumexp(jax.nn.log_softmax(mixture.logits) + log_component, axis=-1)


def sample(mixture: Mixture, key: jax.Array) -> jax.Array:
    """One goal per batch element: component j ~ Cat(phi), then g ~ N(mu_j, sigma_j)."""
    component_key, noise_key = jax.random.split(key)
    j = jax.random.categorical(component_key, mixture.logits)[..., None, None]
    mean = jnp.take_along_axis(mixture.means, j, axis=-2)[..., 0, :]
    scale = jnp.take_along_axis(mixture.scales, j, axis=-2)[..., 0, :]
    return mean + scale * jax.random.normal(noise_key, mean.shape)


# ------------------------------------------------------------------------ training
class MDNState(NamedTuple):
    params: dict
    batch_stats: dict
    opt_state: optax.OptState
    updates: jax.Array


class MDNModel:
    """The MDN with its loss and update; numeric hyperparameters come traced: the
    learning rate at `init` (it lives in the optimiser state), `lambda1`, `lambda2`,
    `lambda3` in `hp`."""

    def __init__(self, obs_size: int, action_size: int, goal_size: int,
                 hidden: Sequence[int] = (256, 256, 256), num_mixtures: int = 8,
                 activation: str = "relu", dropout: float = 0.1, min_scale: float = 1e-3,
                 optimizer: str = "adam", max_grad_norm: float = 10.0, kl_samples: int = 16):
        self.obs_size, self.action_size, self.goal_size = obs_size, action_size, goal_size
        self.net = MDN(tuple(hidden), num_mixtures, goal_size, activation, dropout, min_scale)

        def transform(learning_rate: jax.Array) -> optax.GradientTransformation:
            direction = optax.scale_by_adam() if optimizer == "adam" else optax.identity()
            return optax.chain(optax.clip_by_global_norm(max_grad_norm), direction,
                               optax.scale_by_learning_rate(learning_rate))

        #: the optimiser at a learning rate that its state holds (set traced at `init`)
        self.optimizer = optax.inject_hyperparams(transform)
        self.kl_samples = kl_samples

    def init(self, key: jax.Array, learning_rate: jax.Array) -> MDNState:
        variables = self.net.init(key, jnp.zeros((1, self.obs_size)),
                                  jnp.zeros((1, self.action_size)))
        params = variables["params"]
        opt_state = self.optimizer(learning_rate=learning_rate).init(params)
        return MDNState(params, variables["batch_stats"], opt_state, jnp.zeros((), jnp.int32))

    def mixture(self, state: MDNState, obs: jax.Array, action: jax.Array) -> Mixture:
        """Inference mode: running BatchNorm statistics, no dropout."""
        return self.net.apply({"params": state.params, "batch_stats": state.batch_stats},
                              obs, action)

    def loss(self, params: dict, batch_stats: dict, batch: dict, key: jax.Array,
             hp: dict) -> tuple[jax.Array, tuple[dict, dict]]:
        dropout_key, kl_key = jax.random.split(key)
        mixture, updates = self.net.apply(
            {"params": params, "batch_stats": batch_stats}, batch["obs"], batch["action"],
            train=True, rngs={"dropout": dropout_key}, mutable=["batch_stats"])
        target = batch["goal"]
        nll = -jnp.mean(log_density(mixture, target))
        kernels = [p for path, p in jax.tree_util.tree_leaves_with_path(params)
                   if "kernel" in jax.tree_util.keystr(path)]
        l2 = sum(jnp.sum(k**2) for k in kernels) / sum(k.size for k in kernels)
        kl = self.kl_to_moment_matched(mixture, target, kl_key)
        total = hp["lambda1"] * nll + hp["lambda2"] * l2 + hp["lambda3"] * kl
        metrics = {"mdn_loss": total, "mdn_nll": nll, "mdn_l2": l2, "mdn_kl": kl}
        return total, (updates["batch_stats"], metrics)

    def kl_to_moment_matched(self, mixture: Mixture, target: jax.Array,
                             key: jax.Array) -> jax.Array:
        """MC estimate of KL(q || p(.|s_i, a_i)), q = N(mean(target), var(target))."""
        mean = jnp.mean(target, axis=0)
        std = jnp.std(target, axis=0) + 1e-3
        batch = target.shape[0]
        z = mean + std * jax.random.normal(key, (self.kl_samples, batch, self.goal_size))
        log_q = -0.5 * jnp.sum(((z - mean) / std) ** 2 + LOG_2PI + 2 * jnp.log(std), axis=-1)
        log_p = log_density(mixture, z)  # mixture batch axis broadcasts over samples
        return jnp.mean(log_q - log_p)

    def update(self, state: MDNState, batch: dict, key: jax.Array,
               hp: dict) -> tuple[MDNState, dict]:
        """One optimiser step on (obs, action) -> goal; SGD or Adam direction at the
        learning rate its state holds."""
        grads, (batch_stats, metrics) = jax.grad(self.loss, has_aux=True)(
            state.params, state.batch_stats, batch, key, hp)
        params, opt_state = injected_step(self.optimizer, grads, state.opt_state,
                                          state.params)
        return MDNState(params, batch_stats, opt_state, state.updates + 1), metrics
