"""Optimisers whose (traced) learning rate lives in their state
(`optax.inject_hyperparams`): set when the state is made, read at every step, so runs
that differ in it share one compiled program. The agents' Adam and the MDN's chain both
step through `injected_step`. A `LearningRate` schedule moves the rate in the agents'
states before each update (`at_learning_rate`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax

#: Adam with its learning rate in its state. Its other constants stay Python numbers:
#: injected as arrays, b1 and b2 changed the bias correction's rounding
ADAM = optax.inject_hyperparams(optax.adam, static_args=("b1", "b2", "eps", "eps_root"))


def adam_init(params: Any, learning_rate: jax.Array) -> optax.OptState:
    """An Adam state for `params` with its learning rate."""
    return ADAM(learning_rate=learning_rate).init(params)


def injected_step(optimizer: Callable[..., optax.GradientTransformation], grads: Any,
                  opt_state: optax.OptState, params: Any) -> tuple[Any, optax.OptState]:
    """One step of an `inject_hyperparams` optimiser at the hyperparameters its state
    holds (the optimiser reads them from the state; making one just needs values)."""
    step = optimizer(**opt_state.hyperparams)
    updates, opt_state = step.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def adam_step(grads: Any, opt_state: optax.OptState, params: Any) -> tuple[Any, optax.OptState]:
    """One Adam step at the learning rate the state holds."""
    return injected_step(ADAM, grads, opt_state, params)


@dataclass(frozen=True)
class LearningRate:
    """A learning-rate schedule over a run's `horizon` agent updates (static: the
    schedule's name and the horizon; the rate and its floor arrive traced):
    "constant", or "cosine" / "linear" decay from `rate` to `floor` x `rate` at update
    `horizon`, held there after it."""

    schedule: str = "constant"
    horizon: int = 1

    @property
    def decays(self) -> bool:
        return self.schedule != "constant"

    def __call__(self, rate: jax.Array, floor: jax.Array, step: jax.Array) -> jax.Array:
        """The rate of update `step` (counted from 0)."""
        horizon = max(self.horizon, 1)
        if self.schedule == "cosine":
            return optax.cosine_decay_schedule(rate, horizon, floor)(step)
        if self.schedule == "linear":
            return optax.linear_schedule(rate, rate * floor, horizon)(step)
        return rate


#: the learning rate as given, throughout
CONSTANT = LearningRate()


#: the states `inject_hyperparams` makes (stateful: where a hyperparameter has a state)
INJECTED = (optax.InjectHyperparamsState, optax.InjectStatefulHyperparamsState)


def at_learning_rate(tree: Any, learning_rate: jax.Array) -> Any:
    """`tree` with the learning rate of every `inject_hyperparams` state in it set to
    `learning_rate` (what its next step reads)."""
    def set_rate(node: Any) -> Any:
        if isinstance(node, INJECTED):
            return node._replace(hyperparams={
                **node.hyperparams, "learning_rate": jnp.asarray(
                    learning_rate, node.hyperparams["learning_rate"].dtype)})
        return node

    return jax.tree.map(set_rate, tree,
                        is_leaf=lambda node: isinstance(node, INJECTED))
