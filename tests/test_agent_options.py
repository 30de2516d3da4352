"""The agents' shared options against independent references: the actor's moving
average (a numpy recurrence; what evaluation and the saved policy act with)."""

import dataclasses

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


def test_no_average_is_kept_at_rate_1(tiny_config):
    """At rate 1 (TD3's default; SAC's under the paper's and authors' configs) the state
    holds no average: checkpoints keep the structure of a run without the option. SAC's
    default averages."""
    assert resolve(agent="td3").td3.actor_ema_rate == 1.0
    assert resolve("dc_motor-uniform").sac.actor_ema_rate == 1.0
    assert resolve().sac.actor_ema_rate == 0.01
    online = dataclasses.replace(tiny_config, sac=dataclasses.replace(tiny_config.sac,
                                                                        actor_ema_rate=1.0))
    for config, kept in ((online, False), (tiny_config, True)):
        trainer = make_train(config)
        state = jax.eval_shape(trainer.init, run_keys(config), stack_hyperparameters(config))
        assert (state.runs.agent.actor_ema is not None) == kept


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
            mean = jnp.full(self.episodes, first_kernel_mean(policy[0]))
            return evaluate.Episodes(mean, mean)

    trainer.evaluate = Parameters()
    records = run(config, tmp_path / "run", progress=False, trainer=trainer)
    state, step, _ = restore(trainer, tmp_path / "run")
    agent = state.runs.agent
    assert step == 400 and agent.actor_ema is not None
    averaged = np.asarray(jax.vmap(first_kernel_mean)(agent.actor_ema))
    online = np.asarray(jax.vmap(first_kernel_mean)(agent.actor_params))
    np.testing.assert_allclose(records[-1]["coverage"], averaged, rtol=1e-6)
    assert averaged[0] == online[0] and abs(averaged[1] - online[1]) > 1e-5

    def rollout(env, act, policy, goals, key, record):
        mean = jnp.full(goals.shape[0], first_kernel_mean(policy[0]))
        return evaluate.Episodes(mean, mean)

    monkeypatch.setattr(evaluate, "rollout", rollout)
    report = evaluate_checkpoint(tmp_path / "run")
    np.testing.assert_allclose(report["success"][:, 0, 0], averaged, rtol=1e-6)


# ------------------------------------------------------------ learning-rate schedules
@pytest.mark.parametrize("schedule", ["constant", "cosine", "linear"])
def test_schedules_match_their_closed_forms(schedule):
    """lr(t) = rate x (floor + (1 - floor) c(t)) with c = (1 + cos(pi t / H)) / 2
    (cosine) or 1 - t / H (linear), held at the floor after H; 1 for constant."""
    from pcljax.optim import LearningRate

    rate, floor, horizon = 3e-4, 0.1, 40
    steps = np.array([0, 1, 10, 20, 39, 40, 100])
    t = np.minimum(steps, horizon) / horizon
    shape = {"constant": np.ones_like(t), "cosine": (1 + np.cos(np.pi * t)) / 2,
             "linear": 1 - t}[schedule]
    got = jax.vmap(lambda s: LearningRate(schedule, horizon)(
        jnp.float32(rate), jnp.float32(floor), s))(jnp.asarray(steps))
    np.testing.assert_allclose(got, rate * (floor + (1 - floor) * shape), rtol=1e-5)


def test_each_update_steps_at_its_scheduled_rate(agent_batch):
    """Halfway through a linear decay to 0.2 over 8 updates the rate is 0.6 lr: the
    state's optimisers hold it, it is reported, and a fresh Adam's first step moves
    each weight by about it (bias-corrected m / sqrt(v) = sign)."""
    from pcljax.optim import LearningRate

    agent, hp = small_agent("sac", ["sac.lr_schedule=\"linear\"", "sac.lr_floor=0.2",
                                    "sac.learning_rate=1e-3"])
    state = agent.init(jax.random.key(0), hp)._replace(updates=jnp.int32(4))
    new, metrics = jax.jit(lambda s: update_many(
        agent, s, jax.tree.map(lambda x: x[None], agent_batch), jax.random.key(1), hp,
        LearningRate("linear", 8)))(state)
    np.testing.assert_allclose(metrics["learning_rate"], 6e-4, rtol=1e-6)
    for opt in (new.actor_opt, new.critic_opt, new.alpha_opt):
        np.testing.assert_allclose(opt.hyperparams["learning_rate"], 6e-4, rtol=1e-6)

    def weights(state):
        return np.asarray(state.critic_params["params"]["VmapQNetwork_0"]["MLP_0"][
            "Dense_0"]["kernel"])

    moved = np.abs(weights(new) - weights(state))
    np.testing.assert_allclose(np.median(moved[moved > 0]), 6e-4, rtol=0.05)


def test_a_run_decays_its_rate_over_its_updates(tiny_overrides):
    """TD3 under a cosine schedule, its floor varied: the schedule spans exactly the
    run's updates, so the last update steps at the closed form's rate of update H - 1."""
    tiny = [o.replace("sac.", "td3.") for o in tiny_overrides]
    config = resolve(overrides=[*tiny, "td3.lr_schedule=\"cosine\"",
                                "vary.td3.lr_floor=[0.1, 0.5]"],
                     agent="td3", steps=400, seeds=1)
    trainer = make_train(config)
    state, metrics = jax.jit(trainer.train)(run_keys(config), stack_hyperparameters(config))
    horizon = trainer.agent_updates
    np.testing.assert_array_equal(state.runs.agent.updates, [horizon, horizon])
    assert horizon == 400 - 200 + 1
    floor = np.array([0.1, 0.5])
    last = 1e-3 * (floor + (1 - floor) * (1 + np.cos(np.pi * (horizon - 1) / horizon)) / 2)
    for opt in (state.runs.agent.actor_opt, state.runs.agent.critic_opt):
        np.testing.assert_allclose(opt.hyperparams["learning_rate"], last, rtol=1e-5)
    assert np.all(np.isfinite(metrics["td3/learning_rate"]))


# ------------------------------------------------------------------------ LayerNorm
def test_layer_norm_blocks_match_the_hand_computation():
    """Dense -> LayerNorm -> ReLU: the normalised pre-activations have zero mean and unit
    variance per row, and the block is relu((h - mean) / sqrt(var + 1e-6) * scale +
    offset) by hand in numpy."""
    from pcljax.networks import MLP

    mlp = MLP((16, 8), layer_norm=True)
    x = jax.random.normal(jax.random.key(0), (5, 3))
    params = mlp.init(jax.random.key(1), x)
    # scales and offsets away from their initial 1 and 0, so the test sees them used
    params = jax.tree_util.tree_map_with_path(
        lambda path, p: p + 0.3 * jax.random.normal(jax.random.key(len(path)), p.shape)
        if "LayerNorm" in jax.tree_util.keystr(path) else p, params)
    out, seen = mlp.apply(params, x, capture_intermediates=True)
    for name in ("LayerNorm_0", "LayerNorm_1"):
        layer = params["params"][name]
        normed = (np.asarray(seen["intermediates"][name]["__call__"][0])
                  - np.asarray(layer["bias"])) / np.asarray(layer["scale"])
        np.testing.assert_allclose(normed.mean(axis=1), 0.0, atol=1e-5)
        np.testing.assert_allclose(normed.var(axis=1), 1.0, rtol=1e-4)
    h = np.asarray(x)
    for i in range(2):
        dense, norm = params["params"][f"Dense_{i}"], params["params"][f"LayerNorm_{i}"]
        h = h @ np.asarray(dense["kernel"]) + np.asarray(dense["bias"])
        h = (h - h.mean(axis=1, keepdims=True)) / np.sqrt(h.var(axis=1, keepdims=True) + 1e-6)
        h = np.maximum(h * np.asarray(norm["scale"]) + np.asarray(norm["bias"]), 0.0)
    np.testing.assert_allclose(np.asarray(out), h, rtol=1e-4, atol=1e-5)


def layer_norms(params) -> int:
    return sum("LayerNorm" in jax.tree_util.keystr(path)
               for path, _ in jax.tree_util.tree_leaves_with_path(params))


@pytest.mark.parametrize("name", ["sac", "td3"])
@pytest.mark.parametrize("critic, actor", [(False, False), (True, False), (True, True)])
def test_layer_norm_goes_where_asked(name, critic, actor):
    """Each network gets LayerNorm in each hidden block only with its own option."""
    config = resolve(agent=name, overrides=[f"{name}.hidden=[8, 8]",
                                            f"{name}.critic_layer_norm={str(critic).lower()}",
                                            f"{name}.actor_layer_norm={str(actor).lower()}"])
    agent = AGENTS[name].from_config(config, __import__("envs").make("dc_motor"))
    state = jax.eval_shape(agent.init, jax.random.key(0), hyperparameters(config)[name])
    # a scale and an offset per block of 2 (the twin critics' stacked on one axis)
    assert layer_norms(state.critic_params) == 2 * 2 * critic
    assert layer_norms(state.actor_params) == 2 * 2 * actor


def test_a_run_trains_with_layer_norm_everywhere(tiny_overrides):
    """SAC with LayerNorm in the critics and the actor runs the whole program."""
    config = resolve(overrides=[*tiny_overrides, "sac.critic_layer_norm=true",
                                "sac.actor_layer_norm=true"], steps=400, seeds=1)
    state, metrics = jax.jit(make_train(config).train)(run_keys(config),
                                                       stack_hyperparameters(config))
    assert layer_norms(state.runs.agent.critic_params) == 4
    assert layer_norms(state.runs.agent.actor_params) == 4
    for name in ("sac/critic_loss", "sac/actor_loss", "coverage"):
        assert np.all(np.isfinite(metrics[name])), name
