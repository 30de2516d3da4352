"""The peer-SAC comparison (`benchmarks.peers`): its adapters replay our DC motor exactly
(through the wrappers and the auto-reset each library puts around them), and each
library's training loop runs end to end at a tiny setting. rejax needs the `peers`
extra; brax is a core dependency, so its tests always run."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import envs
from benchmarks import measure, peers

#: env options: episodes that end by truncation only (a 5-step hold within 0.001 of the
#: goal is out of reach of random actions), and ones that end on success (within 3 of
#: any goal: every step; held 2 steps) before the time limit
EPISODES = [{"episode_length": 5, "success_hold": 5},
            {"episode_length": 5, "success_tolerance": 3.0, "success_hold": 2}]
STEPS = 12  # over two episodes of 5 and into a third


def agent_input(state):
    return np.concatenate([np.asarray(state.obs), np.asarray(state.info["goal"])])


def actions(n=STEPS, size=1):
    return jax.random.uniform(jax.random.PRNGKey(7), (n, size), minval=-1.0, maxval=1.0)


@pytest.mark.parametrize("options", EPISODES)
def test_brax_adapter_is_our_env_under_brax_training_wrappers(options):
    """Through brax SAC's own `training.wrap` (vmap, episode, auto-reset): obs ++ goal,
    reward, done and truncation are ours step for step, our state's `steps`, `hold` and
    goal survive the wrappers' `info` keys, and after each episode the auto-reset
    restores the first reset state (brax's behaviour, stated in the notes)."""
    ours = envs.make("dc_motor", **options)
    wrapped = brax_training.wrap(peers.BraxGoalEnv(ours), episode_length=ours.episode_length)
    key = jax.random.PRNGKey(3)
    state = jax.jit(wrapped.reset)(key[None])
    first = ref = jax.jit(ours.reset)(key)
    np.testing.assert_allclose(state.obs[0], agent_input(ref), atol=1e-6)
    step, ref_step = jax.jit(wrapped.step), jax.jit(ours.step)
    ends = {"success": 0, "truncation": 0}
    for action in actions():
        state = step(state, action[None])
        ref = ref_step(ref, action)
        assert float(state.reward[0]) == float(ref.reward)
        assert float(state.done[0]) == float(ref.done)
        assert float(state.info["truncation"][0]) == float(ref.info["truncation"])
        inner = state.pipeline_state.info
        if ref.done:
            ends["success" if ref.info["success"] else "truncation"] += 1
            ref = first  # brax restores the first reset state, goal included
            assert int(inner["hold"][0]) == 0
        assert int(inner["steps"][0]) == int(ref.info["steps"])
        np.testing.assert_allclose(state.obs[0], agent_input(ref), atol=1e-6)
    expected = "success" if "success_tolerance" in options else "truncation"
    assert ends[expected] >= 2, ends


def test_brax_adapter_alone_ends_on_success_only():
    """Unwrapped, the adapter leaves the time limit to brax's `EpisodeWrapper` (so that
    brax marks it `truncation` and does not treat it as a terminal state)."""
    ours = envs.make("dc_motor", episode_length=3, success_hold=3)
    adapter = peers.BraxGoalEnv(ours)
    assert adapter.observation_size == ours.observation_size + ours.goal_size == 3
    state, ref = adapter.reset(jax.random.PRNGKey(0)), ours.reset(jax.random.PRNGKey(0))
    for action in actions(3):
        state, ref = adapter.step(state, action), ours.step(ref, action)
    assert float(ref.done) == 1.0 and float(ref.info["truncation"]) == 1.0
    assert float(state.done) == 0.0
    np.testing.assert_array_equal(state.obs, agent_input(ref))


@pytest.mark.parametrize("options", EPISODES)
def test_gymnax_adapter_is_our_env_under_gymnax_auto_reset(options):
    """Through gymnax's own `step` (the one rejax calls): obs ++ goal, reward and done
    are ours, and on done it resets with its reset key to a fresh start and goal."""
    pytest.importorskip("gymnax")
    ours = envs.make("dc_motor", **options)
    env = peers.gymnax_env("dc_motor", **options)
    params = env.default_params
    assert params.max_steps_in_episode == ours.episode_length
    assert env.observation_space(params).shape == (3,) and env.action_space(params).shape == (1,)
    key = jax.random.PRNGKey(3)
    obs, state = env.reset(key, params)
    ref = ours.reset(key)
    np.testing.assert_array_equal(obs, agent_input(ref))
    ref_step, goals, ends = jax.jit(ours.step), set(), 0
    for t, action in enumerate(actions()):
        step_key = jax.random.fold_in(key, t)
        obs, state, reward, done, _ = env.step(step_key, state, action, params)
        ref = ref_step(ref, action)
        assert float(reward) == float(ref.reward)
        assert bool(done) == bool(ref.done)
        if ref.done:  # gymnax's auto-reset: `step` splits its key, the second resets
            ends += 1
            ref = ours.reset(jax.random.split(step_key)[1])
        np.testing.assert_allclose(obs, agent_input(ref), atol=1e-6)
        goals.add(float(ref.info["goal"][0]))
    assert ends >= 2 and len(goals) == ends + 1  # a new goal every episode


@pytest.fixture
def tiny(monkeypatch):
    """A tiny SAC setting: 8 hidden units, batch 16, one update per 2 env steps."""
    monkeypatch.setitem(measure.SAC_SETTINGS, "tiny", ([8], 16, 2))
    return "tiny"


def check_row(row, library, seeds, timed_steps):
    assert set(row) >= {"library", "config", "seeds", "steps_per_s", "timed_steps",
                        "compile_s", "notes"}
    assert (row["library"], row["config"], row["seeds"]) == (library, "tiny", seeds)
    assert row["timed_steps"] == timed_steps
    assert math.isfinite(row["steps_per_s"]) and row["steps_per_s"] > 0
    assert math.isfinite(row["compile_s"])
    assert "num_envs=2" in row["notes"]  # train_every=2 cannot be one env's schedule


def test_brax_sac_throughput_runs(tiny):
    """brax's whole SAC `train()` on our motor (seeds run one after another), and the
    jax.device_put_replicated it needs is lent for the call only."""
    had = hasattr(jax, "device_put_replicated")
    row = peers.sac_throughput("brax", tiny, seeds=1, steps=60, capacity=1000)
    check_row(row, "brax", 1, 60)
    assert "sequential" in row["notes"]
    assert row["settings"]["num_envs"] == 2 and row["settings"]["grad_updates_per_step"] == 1
    assert row["settings"]["max_replay_size"] == 1000
    assert hasattr(jax, "device_put_replicated") == had


def test_rejax_sac_throughput_runs(tiny):
    """rejax's SAC.train vmapped over 2 seeds on our motor."""
    pytest.importorskip("gymnax")
    pytest.importorskip("rejax")
    row = peers.sac_throughput("rejax", tiny, seeds=2, steps=102, capacity=1000)
    check_row(row, "rejax", 2, 2 * 52)  # 51 steps per seed, rounded up to whole iterations
    assert "vmapped" in row["notes"]
    assert row["settings"]["num_envs"] == 2 and row["settings"]["num_epochs"] == 1


def test_peers_and_bad_arguments():
    assert set(peers.available()) == set(peers.PEERS)
    assert peers.available()["brax"]
    with pytest.raises(ValueError, match="unknown peer"):
        peers.sac_throughput("sb3", "small", 1, 10)
    with pytest.raises(KeyError):
        peers.sac_throughput("brax", "no-such-setting", 1, 10)


def test_replicated_is_device_put_replicated():
    """The stand-in for the removed `jax.device_put_replicated`: a leading device axis."""
    tree = {"a": jnp.arange(3.0), "b": 0}
    out = peers._replicated(tree, jax.local_devices()[:1])
    np.testing.assert_array_equal(out["a"], np.arange(3.0)[None])
    assert out["b"].shape == (1,)
