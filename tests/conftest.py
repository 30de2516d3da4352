"""Shared tiny configurations, so the suite compiles each program once."""

import pytest

from pcljax.config import resolve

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


@pytest.fixture(scope="session")
def tiny_overrides():
    return list(TINY)


@pytest.fixture(scope="session")
def tiny_config():
    return resolve(overrides=TINY, steps=800, seeds=3)
