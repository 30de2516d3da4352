"""Goal-conditioned TD3 (Fujimoto et al. 2018, "Addressing Function Approximation Error
in Actor-Critic Methods"), the second agent behind `pcljax.agent`.

A deterministic tanh actor mu(x) and twin Q networks with Polyak-averaged targets of
both. The three changes from DDPG:

- clipped double-Q: the target is y = r + gamma (1 - terminal) min_i Q'_i(s', a');
- target policy smoothing: a' = clip(mu'(s') + clip(eps, -c, c), -1, 1),
  eps ~ N(0, target_noise^2), c = target_noise_clip;
- delayed updates: the actor and both targets move once every `policy_delay` critic
  updates (at the 2nd, 4th, ... update for a delay of 2, as stable-baselines3 counts).

Behaviour actions are clip(mu(x) + N(0, action_noise^2), -1, 1). Learning rate, gamma,
tau and the three noise scales are traced (`hp`): the learning rate enters the Adam
states and the behaviour noise scale the exploration state at `init`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs.base import GoalEnv
from pcljax.agent import Agent, agent_config, register
from pcljax.config import TrainConfig
from pcljax.networks import MLP, TwinCritic
from pcljax.optim import adam_init, adam_step


class DeterministicActor(nn.Module):
    """tanh(Dense(MLP(x))): an action in [-1, 1]."""

    hidden: Sequence[int]
    action_size: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return jnp.tanh(nn.Dense(self.action_size)(MLP(self.hidden, self.layer_norm)(x)))


class TD3State(NamedTuple):
    actor_params: dict
    target_actor_params: dict
    critic_params: dict
    target_critic_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    updates: jax.Array
    #: the average of `actor_params` (`agent.init_state`); None when none is kept
    actor_ema: Any = None


@register("td3")
class TD3(Agent):
    """Networks, losses and the update of goal-conditioned TD3 (module docstring)."""

    def __init__(self, obs_size: int, goal_size: int, action_size: int,
                 hidden: Sequence[int] = (256, 256), policy_delay: int = 2,
                 actor_layer_norm: bool = False, critic_layer_norm: bool = False):
        self.input_size = obs_size + goal_size
        self.action_size = action_size
        self.actor = DeterministicActor(tuple(hidden), action_size, actor_layer_norm)
        self.critic = TwinCritic(tuple(hidden), critic_layer_norm)
        self.policy_delay = policy_delay

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> TD3:
        td3 = agent_config(config)
        return cls(int(env.observation_size), env.goal_size, env.action_size, td3.hidden,
                   td3.policy_delay, td3.actor_layer_norm, td3.critic_layer_norm)

    def init(self, key: jax.Array, hp: dict) -> TD3State:
        actor_key, critic_key = jax.random.split(key)
        x = jnp.zeros((1, self.input_size))
        actor_params = self.actor.init(actor_key, x)
        critic_params = self.critic.init(critic_key, x, jnp.zeros((1, self.action_size)))
        lr = hp["learning_rate"]
        return TD3State(actor_params, actor_params, critic_params, critic_params,
                        adam_init(actor_params, lr), adam_init(critic_params, lr),
                        jnp.zeros((), jnp.int32))

    # --------------------------------------------------------------------- acting
    def deterministic_action(self, actor_params: dict, x: jax.Array) -> jax.Array:
        return self.actor.apply(actor_params, x)

    def value(self, critic_params: dict, x: jax.Array, action: jax.Array) -> jax.Array:
        """min_i Q_i(x, a) of the twin critics."""
        return jnp.min(self.critic.apply(critic_params, x, action), axis=0)

    def init_exploration(self, key: jax.Array, actor_params: dict, num_envs: int,
                         hp: dict) -> jax.Array:
        """The behaviour noise std of each env: [E]."""
        return jnp.full((num_envs,), hp["action_noise"], jnp.float32)

    def explore(self, actor_params: dict, x: jax.Array, exploration: jax.Array,
                key: jax.Array) -> jax.Array:
        mean = self.actor.apply(actor_params, x)
        noise = exploration[..., None] * jax.random.normal(key, mean.shape)
        return jnp.clip(mean + noise, -1.0, 1.0)

    # --------------------------------------------------------------------- losses
    def target_action(self, target_actor_params: dict, next_x: jax.Array, key: jax.Array,
                      hp: dict) -> jax.Array:
        """Target policy smoothing: clip(mu'(s') + clip(eps, -c, c), -1, 1)."""
        mean = self.actor.apply(target_actor_params, next_x)
        eps = hp["target_noise"] * jax.random.normal(key, mean.shape)
        eps = jnp.clip(eps, -hp["target_noise_clip"], hp["target_noise_clip"])
        return jnp.clip(mean + eps, -1.0, 1.0)

    def critic_loss(self, critic_params: dict, state: TD3State, batch: dict, key: jax.Array,
                    hp: dict) -> tuple[jax.Array, dict]:
        """sum_i mean (Q_i(s, a) - y)^2 with the clipped double-Q target y."""
        next_action = self.target_action(state.target_actor_params, batch["next_x"], key, hp)
        next_q = self.critic.apply(state.target_critic_params, batch["next_x"], next_action)
        target = batch["reward"] + hp["gamma"] * (1.0 - batch["terminal"]) * jnp.min(
            next_q, axis=0)
        target = jax.lax.stop_gradient(target)
        q = self.critic.apply(critic_params, batch["x"], batch["action"])
        loss = jnp.sum(jnp.mean((q - target) ** 2, axis=1))
        return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}

    def actor_loss(self, actor_params: dict, critic_params: dict, x: jax.Array) -> jax.Array:
        """-mean Q_1(s, mu(s)) (the first critic, as in the paper)."""
        q = self.critic.apply(critic_params, x, self.actor.apply(actor_params, x))
        return -jnp.mean(q[0])

    # --------------------------------------------------------------------- update
    def update(self, state: TD3State, batch: dict, key: jax.Array,
               hp: dict) -> tuple[TD3State, dict]:
        """A critic step; on every `policy_delay`-th update also an actor step (on the
        new critic) and the Polyak targets. The actor loss (on the new critic) is
        reported at every update; its gradient is taken only when the actor moves."""
        (_, info), critic_grads = jax.value_and_grad(self.critic_loss, has_aux=True)(
            state.critic_params, state, batch, key, hp)
        critic_params, critic_opt = adam_step(critic_grads, state.critic_opt,
                                              state.critic_params)
        delayed = (state.updates + 1) % self.policy_delay == 0

        def delayed_step(_):
            loss, grads = jax.value_and_grad(self.actor_loss)(
                state.actor_params, critic_params, batch["x"])
            actor_params, actor_opt = adam_step(grads, state.actor_opt, state.actor_params)
            return (loss, actor_params, actor_opt,
                    optax.incremental_update(actor_params, state.target_actor_params,
                                             hp["tau"]),
                    optax.incremental_update(critic_params, state.target_critic_params,
                                             hp["tau"]))

        def wait(_):
            loss = self.actor_loss(state.actor_params, critic_params, batch["x"])
            return (loss, state.actor_params, state.actor_opt, state.target_actor_params,
                    state.target_critic_params)

        actor_loss, actor_params, actor_opt, target_actor, target_critic = jax.lax.cond(
            delayed, delayed_step, wait, None)
        new_state = TD3State(actor_params, target_actor, critic_params, target_critic,
                             actor_opt, critic_opt, state.updates + 1)
        return new_state, {**info, "actor_loss": actor_loss}
