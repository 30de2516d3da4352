"""Rare per-row work whose cost follows the rows that need it, not the rows there are.

Under `jax.vmap` a `lax.cond` with a batched predicate becomes a select that computes
both branches for every row, so "propose a goal for the envs whose episode ended"
written as a per-env cond costs a proposal for every env of every run. `map_marked`
instead gathers the marked rows into fixed-size slot batches (`jnp.nonzero(..., size=)`),
computes `fn` for one batch at a time in a `lax.while_loop` whose predicate is a scalar
(a real loop, not a select), and scatters the results back. Each pass takes the
largest batch size of `pass_sizes` (powers of 2) that the rows left fill, so n marked
rows cost exactly n calls of `fn`, in at most log2(n) + 1 passes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def pass_sizes(rows: int) -> list[int]:
    """Slot batch sizes for a mask of `rows` rows: the powers of 2 below it, and itself."""
    sizes, size = [], 1
    while size < rows:
        sizes.append(size)
        size *= 2
    return [*sizes, rows]


def map_marked(fn: Callable[[jax.Array], Any], mask: jax.Array, initial: Any) -> Any:
    """`initial` (leaves [N, ...]) with row i replaced by `fn(i)` wherever `mask[i]`
    ([N] bool, not batched); `fn(i)` runs only for marked rows (see the module doc).

    `fn` takes a row index (int32 scalar) and returns a pytree shaped like one row of
    `initial`. Rows are handled in ascending order, in batches whose rows are computed
    independently (as by `jax.vmap`), so `fn` must not depend on other rows' results."""
    rows = mask.shape[0]
    sizes = pass_sizes(rows)
    count = jnp.sum(mask, dtype=jnp.int32)
    # the marked rows, ascending (every batch is full, so no slot is ever padding)
    order = jnp.nonzero(mask, size=rows, fill_value=0)[0].astype(jnp.int32)

    def batch_of(size: int):
        def run(carry):
            start, out = carry
            index = jax.lax.dynamic_slice(order, (start,), (size,))
            values = jax.vmap(fn)(index)
            out = jax.tree.map(lambda o, v: o.at[index].set(v, unique_indices=True),
                               out, values)
            return start + size, out
        return run

    branches = [batch_of(size) for size in sizes]

    def one_pass(carry):
        left = count - carry[0]
        # the largest size that what is left fills (sizes[0] = 1, so always one)
        level = jnp.searchsorted(jnp.asarray(sizes), left, side="right") - 1
        return jax.lax.switch(level, branches, carry)

    return jax.lax.while_loop(lambda carry: carry[0] < count, one_pass,
                              (jnp.zeros((), jnp.int32), initial))[1]
