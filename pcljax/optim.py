"""Optimisers whose (traced) learning rate lives in their state
(`optax.inject_hyperparams`): set when the state is made, read at every step, so runs
that differ in it share one compiled program. The agents' Adam and the MDN's chain both
step through `injected_step`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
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
