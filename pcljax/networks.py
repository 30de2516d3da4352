"""The networks the agents share: an MLP trunk and a twin Q ensemble."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """Dense -> ReLU blocks; with `layer_norm`, Dense -> LayerNorm -> ReLU (JaxGCRL's
    `use_ln`, BRO, SimBa: each block's pre-activations normalised per sample, with a
    learned scale and offset)."""

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return x


class QNetwork(nn.Module):
    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, action: jax.Array) -> jax.Array:
        x = MLP(self.hidden, self.layer_norm)(jnp.concatenate([x, action], axis=-1))
        return nn.Dense(1)(x)[..., 0]


class TwinCritic(nn.Module):
    """Two independent Q networks as one ensemble: output shape [2, batch]."""

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return ensemble(self.hidden, self.layer_norm)(x, action)
