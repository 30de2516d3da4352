"""`map_marked` against a plain select of `fn` over every (run, env) pair, and the work
it does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.sparse import map_marked, pass_sizes

RUNS, ENVS = 3, 4


def test_pass_sizes():
    assert pass_sizes(1) == [1]
    assert pass_sizes(4) == [1, 2, 4]
    assert pass_sizes(6) == [1, 2, 4, 6]
    assert pass_sizes(64) == [1, 2, 4, 8, 16, 32, 64]


def fn(run, env):
    """A per-pair result built from both inputs."""
    return {"sum": jnp.sum(run["weights"] * env), "row": run["weights"] ** 2 + env[0]}


def inputs():
    per_run = {"weights": jax.random.normal(jax.random.key(0), (RUNS, 3))}
    per_env = jax.random.normal(jax.random.key(1), (RUNS, ENVS, 3))
    return per_run, per_env


@pytest.mark.parametrize("marked", [[], [3], [0, 5, 6], list(range(12)), [1, 2, 3, 4, 5, 11]])
def test_marked_pairs_get_fn_and_the_rest_zeros(marked):
    mask = jnp.zeros(RUNS * ENVS, bool).at[jnp.asarray(marked, jnp.int32)].set(True)
    mask = mask.reshape(RUNS, ENVS)
    per_run, per_env = inputs()
    got = jax.jit(map_marked, static_argnums=0)(fn, mask, per_run, per_env)
    every = jax.vmap(jax.vmap(fn, in_axes=(None, 0)))(per_run, per_env)
    for name, value in every.items():
        keep = np.asarray(mask).reshape(RUNS, ENVS, *[1] * (value.ndim - 2))
        np.testing.assert_allclose(np.asarray(got[name]), np.where(keep, value, 0), rtol=1e-6)


def test_work_follows_the_marked_pairs():
    """Pairs computed (counted on the host) for n marked pairs of 6 x 8: exactly n, never
    the 48 there are."""
    computed = []

    def counted(run, env):
        jax.debug.callback(lambda value: computed.append(value.size), env)
        return run + env

    run = jax.jit(lambda mask: map_marked(counted, mask, jnp.arange(6.0), jnp.ones((6, 8))))
    for n in (0, 1, 3, 5, 16, 17, 40, 48):
        computed.clear()
        mask = jax.random.permutation(jax.random.key(n), jnp.arange(48) < n).reshape(6, 8)
        out = jax.block_until_ready(run(mask))
        want = np.where(mask, np.arange(6.0)[:, None] + 1, 0)
        np.testing.assert_array_equal(np.asarray(out), want)
        assert sum(computed) == n
