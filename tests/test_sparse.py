"""`map_marked` against a plain select of `fn` over every row, and the work it does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.sparse import map_marked, pass_sizes


def test_pass_sizes():
    assert pass_sizes(1) == [1]
    assert pass_sizes(4) == [1, 2, 4]
    assert pass_sizes(6) == [1, 2, 4, 6]
    assert pass_sizes(64) == [1, 2, 4, 8, 16, 32, 64]


@pytest.mark.parametrize("marked", [[], [3], [0, 5, 6], list(range(9)), [1, 2, 3, 4, 5, 8]])
def test_marked_rows_get_fn_and_the_rest_keep_their_values(marked):
    rows = 9
    mask = jnp.zeros(rows, bool).at[jnp.asarray(marked, jnp.int32)].set(True)
    table = jax.random.normal(jax.random.key(0), (rows, 3))

    def fn(i):
        return {"sum": jnp.sum(table[i]) * i, "row": table[i] ** 2}

    initial = {"sum": jnp.full(rows, -7.0), "row": jnp.full((rows, 3), -7.0)}
    got = jax.jit(map_marked, static_argnums=0)(fn, mask, initial)
    want = jax.tree.map(lambda a, b: np.where(np.asarray(mask).reshape(-1, *[1] * (a.ndim - 1)),
                                              a, b), jax.vmap(fn)(jnp.arange(rows)), initial)
    for name in want:
        np.testing.assert_allclose(np.asarray(got[name]), want[name], rtol=1e-6)


def test_work_follows_the_marked_rows():
    """Rows computed (counted on the host) for n marked rows of 48: exactly n, never
    the 48 rows there are."""
    batches = []

    def fn(i):
        jax.debug.callback(lambda rows: batches.append(rows.size), i)
        return i.astype(jnp.float32) + 1

    run = jax.jit(lambda mask: map_marked(fn, mask, jnp.zeros(48)))
    for n in (0, 1, 3, 5, 16, 17, 40, 48):
        batches.clear()
        mask = jax.random.permutation(jax.random.key(n), jnp.arange(48) < n)
        out = jax.block_until_ready(run(mask))
        np.testing.assert_array_equal(np.asarray(out), np.where(mask, np.arange(48) + 1, 0))
        assert sum(batches) == n
