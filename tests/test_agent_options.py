"""The agents' shared options against independent references: the actor's moving
average (a numpy recurrence; what evaluation and the saved policy act with)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax.agent import init_state, update_many
from pcljax.config_files import resolve
from pcljax.runs import run_keys, stack_hyperparameters
from pcljax.sac import SAC
from pcljax.td3 import TD3
from pcljax.traced import hyperparameters
from pcljax.trainer import make_train

AGENTS = {"sac": SAC, "td3": TD3}


def small_agent(name: str, overrides: list[str]):
    """An agent of the `agent_batch` fixture's sizes and its `hp` under `overrides`."""
    config = resolve(agent=name, overrides=overrides)
    return AGENTS[name](obs_size=3, goal_size=2, action_size=2, hidden=(16, 16)), \
        hyperparameters(config)[name]


def leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


# ------------------------------------------------------------ the actor's average
@pytest.mark.parametrize("name", ["sac", "td3"])
def test_the_actor_average_follows_its_recurrence(agent_batch, name):
    """avg_k = (1 - r) avg_{k-1} + r actor_k after every update, from avg_0 = actor_0,
    by hand in numpy."""
    rate = 0.3
    agent, hp = small_agent(name, [f"{name}.actor_ema_rate={rate}"])
    step = jax.jit(lambda state, key: update_many(
        agent, state, jax.tree.map(lambda x: x[None], agent_batch), key, hp))
    assert agent.init(jax.random.key(0), hp).actor_ema is None
    averaged = init_state(agent, jax.random.key(0), hp, True)
    expected = leaves(averaged.actor_params)
    for k in range(4):
        averaged, _ = step(averaged, jax.random.key(k))
        expected = [(1 - rate) * e + rate * a
                    for e, a in zip(expected, leaves(averaged.actor_params), strict=True)]
    for got, want in zip(leaves(averaged.actor_ema), expected, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert not np.allclose(leaves(averaged.actor_ema)[-1], leaves(averaged.actor_params)[-1])


def test_no_average_is_kept_by_default(tiny_config):
    """At the default rate (1) the state holds no average: checkpoints keep their
    structure."""
    trainer = make_train(tiny_config)
    state = jax.eval_shape(trainer.init, run_keys(tiny_config),
                           stack_hyperparameters(tiny_config))
    assert state.runs.agent.actor_ema is None


def first_kernel_mean(params) -> jax.Array:
    return jnp.mean(jax.tree.leaves(params)[0])


def test_evaluations_and_the_saved_policy_act_with_the_average(tiny_overrides, tmp_path,
                                                               monkeypatch):
    """A run folder trained with the average (rate 1 and 0.05 varied): each in-loop
    evaluation and `pcljax eval`'s evaluation of the checkpoint see the averaged
    parameters (the evaluations are replaced by the mean of the actor's first kernel)."""
    from pcljax import evaluate
    from pcljax.runner import evaluate_checkpoint, restore, run

    config = resolve(overrides=[*tiny_overrides, "vary.sac.actor_ema_rate=[1.0, 0.05]"],
                     steps=400, seeds=1)
    trainer = make_train(config)

    class Parameters:
        """An evaluation that reports the mean of the policy's first kernel."""
        episodes = 2

        def __call__(self, policy, key):
            return jnp.full(self.episodes, first_kernel_mean(policy[0]))

    trainer.evaluate = Parameters()
    records = run(config, tmp_path / "run", progress=False, trainer=trainer)
    state, step, _ = restore(trainer, tmp_path / "run")
    agent = state.runs.agent
    assert step == 400 and agent.actor_ema is not None
    averaged = np.asarray(jax.vmap(first_kernel_mean)(agent.actor_ema))
    online = np.asarray(jax.vmap(first_kernel_mean)(agent.actor_params))
    np.testing.assert_allclose(records[-1]["coverage"], averaged, rtol=1e-6)
    assert averaged[0] == online[0] and abs(averaged[1] - online[1]) > 1e-5

    monkeypatch.setattr(evaluate, "rollout", lambda env, act, policy, goals, key, record: (
        jnp.full(goals.shape[0], first_kernel_mean(policy[0]))))
    report = evaluate_checkpoint(tmp_path / "run")
    np.testing.assert_allclose(report["success"][:, 0, 0], averaged, rtol=1e-6)
