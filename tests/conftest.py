"""Shared tiny configurations, so the suite compiles each program once, and a
persistent compilation cache shared by the tests and their subprocesses: every CLI
test builds its trainer anew, and identical programs then compile only once. The
tests' programs compile with XLA's backend at optimisation level 0: they compile far
more than they run, and compile about twice as fast so."""

import atexit
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.config_files import resolve

if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(
        [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]).strip()
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="pcljax-test-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], True)
CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_compilation_cache_dir", CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
# JAX started now, on its default devices: a CLI test that would split the CPU into
# several devices (`execution.use_cpu_devices`) leaves them as they are for the tests after it
jax.devices()


TINY = [
    "sac.hidden=[32, 32]",
    "sac.batch_size=64",
    "sac.warmup_steps=200",
    "sac.train_every=1",
    "sac.warmup_action_repeat=1",
    "replay.her_ratio=0.0",
    "replay.capacity=5000",
    "eval_every=400",
    "env_options.episode_length=40",
]


#: a DC-motor run that learns in 10k steps: the first evaluation (1000 steps) comes
#: before the first update (1200), so it scores the untrained policy; by 10k steps most
#: seeds hold 7-9 of the 10 evaluation speeds (coverage 0.1 -> 0.7-0.9)
LEARNING = [
    "env_options.success_tolerance=0.025",
    "env_options.episode_length=50",
    "sac.hidden=[64, 64]",
    "sac.batch_size=128",
    "sac.warmup_steps=1200",
    "replay.capacity=20000",
    "eval_every=1000",
]


@pytest.fixture(scope="session")
def agent_batch():
    """A minibatch of 32 transitions as agents take them: x = obs (3) ++ goal (2), 2-d
    actions, 0/1 rewards and terminals."""
    rng = np.random.default_rng(0)
    return {
        "x": jnp.asarray(rng.normal(size=(32, 5)), jnp.float32),
        "action": jnp.asarray(rng.uniform(-1, 1, size=(32, 2)), jnp.float32),
        "reward": jnp.asarray(rng.integers(0, 2, 32), jnp.float32),
        "next_x": jnp.asarray(rng.normal(size=(32, 5)), jnp.float32),
        "terminal": jnp.asarray(rng.integers(0, 2, 32), jnp.float32),
    }


@pytest.fixture(scope="session")
def tiny_overrides():
    return list(TINY)


@pytest.fixture(scope="session")
def learning_overrides():
    return list(LEARNING)


@pytest.fixture(scope="session")
def tiny_config():
    return resolve(overrides=TINY, steps=800, seeds=3)
