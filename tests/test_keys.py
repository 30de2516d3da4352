"""PRNG discipline, checked by JAX: no key is both used and split (or used twice) in
training and evaluation (`jax_debug_key_reuse`), and `scan_with_keys` draws each step's
key as the split chain it documents."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.config_files import resolve
from pcljax.keys import scan_with_keys
from pcljax.trainer import make_train, run_keys, stack_hyperparameters

CASES = {
    # PCL (multiweighted, MDN candidates), gSDE redrawn on its own schedule, the
    # exploring evaluation, agent updates one run after another
    "pcl-gsde": ["curriculum=pcl", "pcl.strategy=multiweighted", "pcl.candidates=mdn",
                 "sac.exploration=gsde", "sac.gsde_redraw_every=6", "eval_policy=exploring",
                 "run_updates=sequential", "num_envs=2"],
    # the curricula the field compares against (MEGA's value cutoff and KDE, VDS's
    # ensemble), with Gaussian exploration and the deterministic evaluation
    "mega": ["curriculum=mega"],
    # and its OMEGA estimate, a scheduled call of its own
    "mega-omega": ["curriculum=mega", "mega.omega=true", "mega.omega_every=50",
                   "mega.omega_samples=32", "mega.kde_samples=64"],
    "vds": ["curriculum=vds"],
}


@pytest.mark.parametrize("case", CASES)
def test_training_and_evaluation_reuse_no_key(tiny_overrides, case):
    """Init, a chunk of iterations past learning_starts (acting, boundaries, agent and
    curriculum updates) and its coverage evaluation, under JAX's key-reuse checker."""
    pcl = ["pcl.mdn.hidden=[16]", "pcl.num_samples=16", "pcl.mdn.batch_size=16",
           "pcl.warmup_episodes=1"] if case.startswith("pcl") else []
    config = resolve(overrides=tiny_overrides + CASES[case] + pcl + [
        "sac.hidden=[16]", "sac.batch_size=16", "sac.warmup_steps=100"], steps=400, seeds=2)
    trainer = make_train(config)
    with jax.debug_key_reuse(True):
        state = jax.jit(trainer.init)(run_keys(config), stack_hyperparameters(config))
        chunk = jax.jit(trainer.chunk, static_argnums=2)
        state, summary = chunk(state, stack_hyperparameters(config), 200 // config.num_envs)
    assert int(state.env_steps) == 200 and np.isfinite(summary["coverage"]).all()
    assert int(state.runs.agent.updates[0]) > 0  # the agent's updates ran
    if "mega.omega=true" in CASES[case]:  # and OMEGA's estimates, after the first refit
        assert np.all(np.asarray(summary["mega_omega/alpha"]) > 0)


def test_the_checker_catches_a_key_used_and_split():
    """The check above is live: a key split and then used is refused inside the same
    context."""
    def reuse(key):
        return jax.random.normal(jax.random.split(key)[1]) + jax.random.normal(key)

    with jax.debug_key_reuse(True), pytest.raises(jax.errors.KeyReuseError):
        jax.jit(reuse)(jax.random.key(0))


def test_scan_with_keys_splits_a_carried_key():
    def body(total, x, key):
        return total + x, jax.random.uniform(key)

    key = jax.random.key(3)
    total, draws = scan_with_keys(body, 0.0, jnp.arange(4.0), key)
    expected = []
    for _ in range(4):
        key, step_key = jax.random.split(key)
        expected.append(jax.random.uniform(step_key))
    assert float(total) == 6.0
    np.testing.assert_array_equal(draws, np.asarray(expected))
