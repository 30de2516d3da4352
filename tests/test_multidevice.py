"""Runs sharded over two (forced) host devices give the single-device results."""

import json
import os
import subprocess
import sys

import numpy as np

SCRIPT = """
import json, sys
import jax
from pcljax.config import resolve
from pcljax.trainer import make_train, shard_runs, stack_hyperparameters
config = resolve(overrides=json.loads(sys.argv[1]), steps=800, seeds=2)
trainer = make_train(config)
keys = shard_runs(jax.vmap(jax.random.key)(jax.numpy.arange(2)), 2)
hp = shard_runs(stack_hyperparameters(config), 2)
state, metrics = jax.jit(trainer.train)(keys, hp)
leaf = jax.tree.leaves(state.runs.sac.actor_params)[0]
print(json.dumps({"devices": len(leaf.sharding.device_set),
                  "critic_loss": metrics["critic_loss"].tolist(),
                  "coverage": metrics["coverage"].tolist()}))
"""


def run(overrides, devices):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    out = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(overrides)], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_two_devices_match_one(tiny_overrides):
    one, two = run(tiny_overrides, 1), run(tiny_overrides, 2)
    assert one["devices"] == 1 and two["devices"] == 2
    np.testing.assert_allclose(two["critic_loss"], one["critic_loss"], rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(two["coverage"], one["coverage"])
