"""Runs sharded over two (forced) host devices give the single-device results; how
many devices the CPU is split into."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pcljax.config_files import resolve
from pcljax.execution import cpu_devices

SCRIPT = """
import json, sys
import jax
from pcljax.config_files import resolve
from pcljax.runs import shard_runs, stack_hyperparameters
from pcljax.trainer import make_train
config = resolve(overrides=json.loads(sys.argv[1]), steps=3000, seeds=2)
trainer = make_train(config)
keys = shard_runs(jax.vmap(jax.random.key)(jax.numpy.arange(2)), 2)
hp = shard_runs(stack_hyperparameters(config), 2)
state, metrics = jax.jit(trainer.train)(keys, hp)
leaf = jax.tree.leaves(state.runs.agent.actor_params)[0]
print(json.dumps({"devices": len(leaf.sharding.device_set),
                  "critic_loss": metrics["sac/critic_loss"].tolist(),
                  "actor_loss": metrics["sac/actor_loss"].tolist(),
                  "coverage": metrics["coverage"].tolist()}))
"""


def host_devices(count: int) -> str:
    """XLA_FLAGS that split the CPU into `count` devices, the suite's flags kept."""
    return f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}"


def run(overrides, devices):
    env = dict(os.environ, XLA_FLAGS=host_devices(devices))
    out = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(overrides)], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_two_devices_match_one(learning_overrides):
    """3k steps of the learning run (tests/conftest.py), one run per device: the
    single-device results after 100 and 225 updates, to rounding in the losses (XLA
    rounds a batch of one run and one of two differently) and exactly in coverage."""
    one, two = run(learning_overrides, 1), run(learning_overrides, 2)
    assert one["devices"] == 1 and two["devices"] == 2
    for name in ("critic_loss", "actor_loss"):
        np.testing.assert_allclose(two[name][1:], one[name][1:], rtol=1e-3, err_msg=name)
    np.testing.assert_array_equal(two["coverage"], one["coverage"])
    # coverage moves off the untrained policy's (seen: 0.1 -> 0.2 -> 0.0 and 0.1 -> 0.075
    # -> 0.05), so equal coverage is not equal zeros
    coverage = np.asarray(one["coverage"])  # [evaluations, runs]
    assert all(len(set(coverage[:, run])) >= 2 for run in range(2)), coverage


CHUNKS_SCRIPT = """
import json, sys
from pcljax import loop, runner
from pcljax.config_files import resolve
compiles = []
class Recording(loop.Program):
    def compiled(self, state, hp, iterations, evaluate=True):
        known = len(self._compiled)
        chunk = super().compiled(state, hp, iterations, evaluate)
        compiles.extend([iterations] * (len(self._compiled) - known))
        return chunk
runner.Program = Recording
config = resolve(overrides=json.loads(sys.argv[1]), steps=1200, seeds=2)
records = runner.run(config, sys.argv[2], progress=False)
print(json.dumps({"compiles": compiles, "steps": [r["step"] for r in records]}))
"""


def test_a_run_on_two_devices_compiles_its_chunk_once(tiny_overrides, tmp_path):
    """Three equal chunks of a run split over 2 devices use one compiled program: the
    first state came out of `init` with the leaves that do not depend on the keys
    replicated, the chunks' outputs split, so the second chunk compiled again (20-60 s
    of every multi-device run)."""
    env = dict(os.environ, XLA_FLAGS=host_devices(2))
    out = subprocess.run([sys.executable, "-c", CHUNKS_SCRIPT, json.dumps(tiny_overrides),
                          str(tmp_path / "run")], env=env, capture_output=True, text=True,
                         check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["steps"] == [400, 800, 1200]
    assert len(result["compiles"]) == 1, result


SWEEP_SCRIPT = """
import json, sys
import jax, optuna
from pcljax import loop, sweep
from pcljax.config_files import resolve
base = resolve(overrides=json.loads(sys.argv[1]), steps=2000, seeds=1)
devices = []
class Recording(loop.Program):
    def compiled(self, state, hp, iterations, evaluate=True):
        devices.append(len(jax.tree.leaves(state.runs.agent)[0].sharding.device_set))
        return super().compiled(state, hp, iterations, evaluate)
sweep.Program = Recording
study = optuna.create_study(direction="maximize")
for rate in (3e-4, 1e-3):
    study.enqueue_trial({"sac.learning_rate": rate})
sweep.sweep(base, study, trials=2, batch=2, space="traced", log=lambda _: None)
print(json.dumps({"devices": devices,
                  "coverage": [t.user_attrs["coverage"] for t in study.get_trials()]}))
"""


@pytest.mark.slow  # over a minute on 2 cores: kept out of CI (pytest -m slow)
def test_a_sweep_batch_is_split_over_the_devices(learning_overrides):
    """2 trials x 1 seed of 2k steps of the learning run on 2 devices: one run per
    device, the single-device coverage."""
    env = dict(os.environ, XLA_FLAGS=host_devices(2))
    result = subprocess.run([sys.executable, "-c", SWEEP_SCRIPT, json.dumps(learning_overrides)],
                            env=env, capture_output=True, text=True, check=True)
    two = json.loads(result.stdout.strip().splitlines()[-1])
    one = json.loads(subprocess.run(
        [sys.executable, "-c", SWEEP_SCRIPT, json.dumps(learning_overrides)], capture_output=True,
        text=True, check=True).stdout.strip().splitlines()[-1])
    assert two["devices"] == [2, 2] and one["devices"] == [1, 1]
    assert two["coverage"] == one["coverage"]
    # the trials end apart (seen: 0.0 at rate 3e-4, 0.2 at 1e-3), so equal coverage is
    # not equal zeros and trials swapped between devices would show
    finals = [curve[-1][1] for curve in one["coverage"]]
    assert len(set(finals)) == 2, one["coverage"]


SMALL = ["sac.hidden=[64, 64]", "sac.batch_size=256"]
PAPER = ["sac.hidden=[400, 600, 600]", "sac.batch_size=900"]


@pytest.mark.parametrize("runs, cores, setting, devices", [
    (16, 2, SMALL, 2),
    (6, 4, SMALL, 3),  # the most that divide the runs
    (3, 2, SMALL, 1),
    (1, 8, SMALL, 1),
    (16, 2, PAPER, 1),  # large updates: one after another on one device
])
def test_cpu_devices(runs, cores, setting, devices):
    assert cpu_devices(runs, resolve(overrides=setting), cores) == devices


TWO_CORES = """
import os, sys
os.sched_getaffinity = lambda pid: {0, 1}
os.cpu_count = lambda: 2
"""

SPLIT_SCRIPT = TWO_CORES + """
import jax
from pcljax.config_files import resolve
from pcljax.execution import use_cpu_devices
count = None if sys.argv[1] == "auto" else int(sys.argv[1])
use_cpu_devices(count, 4, resolve(seeds=4))
print(len(jax.devices()))
"""


def fresh_env(**settings):
    """This process's environment less any CPU device count, plus `settings`."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    return {**env, **settings}


@pytest.mark.parametrize("count, settings, devices", [
    ("auto", {}, 2),
    # the user's choice kept
    ("auto", {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}, 1),
    ("auto", {"JAX_NUM_CPU_DEVICES": "1"}, 1),
    ("4", {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}, 4),  # explicit wins
])
def test_a_fresh_process_splits_the_cpu(count, settings, devices):
    out = subprocess.run([sys.executable, "-c", SPLIT_SCRIPT, count], env=fresh_env(**settings),
                         capture_output=True, text=True, check=True)
    assert int(out.stdout.strip().splitlines()[-1]) == devices


TRAIN_SCRIPT = TWO_CORES + """
from pcljax.cli import app
app(sys.argv[1:])
"""


@pytest.mark.slow  # over a minute on 2 cores: kept out of CI (pytest -m slow)
def test_pcljax_train_splits_the_cpu_by_default(tiny_overrides, tmp_path):
    """The CLI's wiring: 2 runs on 2 (patched) cores train on 2 devices, and so does
    the resume of the run from its first checkpoint."""
    run = tmp_path / "run"
    args = ["train", "--seeds", "2", "--steps", "800", "--no-progress", "--out", str(run),
            "--set=checkpoint_every=400", *[f"--set={item}" for item in tiny_overrides]]
    for command in (args, ["train", "--resume", str(run), "--no-progress"]):
        out = subprocess.run([sys.executable, "-c", TRAIN_SCRIPT, *command],
                             env=fresh_env(), capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert "on 2 device(s)" in " ".join((out.stdout + out.stderr).split())
        shutil.rmtree(run / "checkpoints" / "800", ignore_errors=True)  # as if stopped at 400
