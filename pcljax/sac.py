"""Goal-conditioned soft actor-critic (Haarnoja et al. 2018), jitted end to end.

The agent sees `concat(obs, goal)`. Actor: a tanh-squashed Gaussian policy whose noise
process (i.i.d. per step, or gSDE) is chosen in `pcljax.exploration`. Critic: twin Q
networks evaluated as one vmapped ensemble, Polyak-averaged targets.
Temperature: learned towards target entropy -|A| by default, or fixed.

Numeric hyperparameters (learning rate, gamma, tau) arrive as traced values in `hp`, so
a batch of runs that differ in them is one compiled program; the learning rate enters
the Adam states at `init` (`optax.inject_hyperparams`) and is read from there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs.base import GoalEnv
from pcljax.agent import Agent, agent_config, register
from pcljax.config import TrainConfig
from pcljax.exploration import make_policy
from pcljax.networks import TwinCritic
from pcljax.optim import adam_init, adam_step


class SACState(NamedTuple):
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    updates: jax.Array
    #: the average of `actor_params` (`agent.init_state`); None when none is kept
    actor_ema: Any = None


@register("sac")
class SAC(Agent):
    """Networks, losses and the fused update of goal-conditioned SAC.

    Static configuration (layer sizes, the exploration kind and its gSDE settings,
    whether the temperature learns) is fixed at construction; numeric hyperparameters
    come in `hp` at call time: `learning_rate` (at `init`), `gamma`, `tau`,
    `init_temperature`.
    """

    def __init__(
        self,
        obs_size: int,
        goal_size: int,
        action_size: int,
        hidden: Sequence[int] = (256, 256),
        learn_temperature: bool = True,
        target_entropy: float | None = None,
        exploration: str = "gaussian",
        gsde_log_std_init: float = -3.0,
        gsde_clip_mean: float = 2.0,
        redraw_every: int | None = None,
        actor_layer_norm: bool = False,
        critic_layer_norm: bool = False,
    ):
        self.input_size = obs_size + goal_size
        self.action_size = action_size
        self.policy = make_policy(exploration, hidden, action_size, gsde_log_std_init,
                                  gsde_clip_mean, actor_layer_norm)
        self.actor = self.policy.network
        self.critic = TwinCritic(tuple(hidden), critic_layer_norm)
        self.learn_temperature = learn_temperature
        self.target_entropy = -float(action_size) if target_entropy is None else target_entropy
        #: gSDE: steps of each env between redraws of the exploration matrices
        self.redraw_every = redraw_every

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> SAC:
        sac = agent_config(config)
        target_entropy = (env.suggested_target_entropy() if sac.target_entropy is None
                          else sac.target_entropy)
        return cls(int(env.observation_size), env.goal_size, env.action_size, sac.hidden,
                   sac.learn_temperature, target_entropy, sac.exploration,
                   sac.gsde_log_std_init, sac.gsde_clip_mean, sac.gsde_redraw_every,
                   sac.actor_layer_norm, sac.critic_layer_norm)

    # ------------------------------------------------------------------ init / act
    def init(self, key: jax.Array, hp: dict) -> SACState:
        actor_key, critic_key = jax.random.split(key)
        x = jnp.zeros((1, self.input_size))
        a = jnp.zeros((1, self.action_size))
        actor_params = self.actor.init(actor_key, x)
        critic_params = self.critic.init(critic_key, x, a)
        log_alpha = jnp.log(jnp.asarray(hp["init_temperature"], jnp.float32))
        lr = hp["learning_rate"]
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt=adam_init(actor_params, lr),
            critic_opt=adam_init(critic_params, lr),
            alpha_opt=adam_init(log_alpha, lr),
            updates=jnp.zeros((), jnp.int32),
        )

    def sample_action(
        self, actor_params: dict, x: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Stochastic actions in [-1, 1] of a batch (noise drawn from `key`) and their
        log-probabilities."""
        return self.policy.sample(actor_params, x, self.policy.draw_noise(key))

    def deterministic_action(self, actor_params: dict, x: jax.Array) -> jax.Array:
        """tanh(mean): the action used for evaluation and goal scoring."""
        return self.policy.mode(actor_params, x)

    def value(self, critic_params: dict, x: jax.Array, action: jax.Array) -> jax.Array:
        """min_i Q_i(x, a) of the twin critics."""
        return jnp.min(self.critic.apply(critic_params, x, action), axis=0)

    def init_exploration(self, key: jax.Array, actor_params: dict, num_envs: int,
                         hp: dict) -> Any:
        return self.policy.init_exploration(key, actor_params, num_envs)

    def explore(self, actor_params: dict, x: jax.Array, exploration: Any,
                key: jax.Array) -> jax.Array:
        return self.policy.explore(actor_params, x, exploration, key)

    def redraw(self, exploration: Any, actor_params: dict, key: jax.Array) -> Any:
        return self.policy.redraw(exploration, actor_params, key)

    # ---------------------------------------------------------------------- losses
    def critic_loss(
        self, critic_params: dict, state: SACState, batch: dict, noise: jax.Array, hp: dict
    ) -> tuple[jax.Array, dict]:
        """0.5 * sum_i mean (Q_i(s, a) - y)^2 with the soft Bellman target
        y = r + gamma (1 - terminal) (min_i Q'_i(s', a') - alpha log pi(a'|s')); `noise`
        of the policy's `draw_noise` (a key for the Gaussian policy)."""
        next_action, next_log_prob = self.policy.sample(state.actor_params, batch["next_x"],
                                                        noise)
        next_q = self.critic.apply(state.target_critic_params, batch["next_x"], next_action)
        alpha = jnp.exp(state.log_alpha)
        soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
        target = batch["reward"] + hp["gamma"] * (1.0 - batch["terminal"]) * soft_value
        target = jax.lax.stop_gradient(target)
        q = self.critic.apply(critic_params, batch["x"], batch["action"])
        loss = 0.5 * jnp.sum(jnp.mean((q - target) ** 2, axis=1))
        return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}

    def actor_loss(
        self, actor_params: dict, critic_params: dict, log_alpha: jax.Array, x: jax.Array,
        noise: jax.Array,
    ) -> tuple[jax.Array, jax.Array]:
        """mean(alpha log pi(a|s) - min_i Q_i(s, a)), a ~ pi; also returns log pi."""
        action, log_prob = self.policy.sample(actor_params, x, noise)
        q = jnp.min(self.critic.apply(critic_params, x, action), axis=0)
        loss = jnp.mean(jnp.exp(log_alpha) * log_prob - q)
        return loss, log_prob

    def temperature_loss(self, log_alpha: jax.Array, log_prob: jax.Array) -> jax.Array:
        """-mean(log_alpha * (log pi + target_entropy)), log pi held fixed."""
        return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + self.target_entropy))

    # ---------------------------------------------------------------------- update
    def update(
        self, state: SACState, batch: dict, key: jax.Array, hp: dict
    ) -> tuple[SACState, dict]:
        """One gradient step on critic, actor and temperature, then the Polyak target.

        `batch`: x = obs ++ goal, action, reward, next_x, terminal (1 on success: no
        bootstrap; a time-limit truncation bootstraps).
        """
        critic_noise, actor_noise = self.policy.update_noise(key)
        (_, critic_info), critic_grads = jax.value_and_grad(self.critic_loss, has_aux=True)(
            state.critic_params, state, batch, critic_noise, hp
        )
        critic_params, critic_opt = adam_step(critic_grads, state.critic_opt,
                                              state.critic_params)
        (actor_loss, log_prob), actor_grads = jax.value_and_grad(self.actor_loss, has_aux=True)(
            state.actor_params, critic_params, state.log_alpha, batch["x"], actor_noise
        )
        actor_params, actor_opt = adam_step(actor_grads, state.actor_opt, state.actor_params)
        log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
        if self.learn_temperature:
            alpha_grad = jax.grad(self.temperature_loss)(state.log_alpha, log_prob)
            log_alpha, alpha_opt = adam_step(alpha_grad, state.alpha_opt, state.log_alpha)
        target = optax.incremental_update(critic_params, state.target_critic_params, hp["tau"])
        new_state = SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            updates=state.updates + 1,
        )
        metrics = {
            **critic_info,
            "actor_loss": actor_loss,
            "entropy": -jnp.mean(log_prob),
            "temperature": jnp.exp(log_alpha),
        }
        return new_state, metrics
