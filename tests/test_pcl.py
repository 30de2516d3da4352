"""PCL's selection pieces on hand-made inputs, the adaptive rule against a plain-Python
transcription of section 3.2.2, and the PCL loop compiled and vmapped."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax import pcl
from pcljax import summary as summaries
from pcljax.boundary import agent_view
from pcljax.config_files import resolve
from pcljax.curriculum import AgentView
from pcljax.trainer import make_train, stack_hyperparameters


def test_band_mask_on_hand_made_scores():
    scores = jnp.array([5.0, 0.0, 9.0, 3.0, 1.0, 8.0, 2.0, 7.0, 4.0, 6.0])
    # linear-interpolated quantiles of 0..9: q(0.2) = 1.8, q(0.8) = 7.2
    mask = pcl.band_mask(scores, 0.2, 0.8)
    np.testing.assert_array_equal(np.asarray(mask), (scores >= 2) & (scores <= 7))
    assert bool(jnp.all(pcl.band_mask(scores, 0.0, 1.0)))


def probabilities(logits):
    return np.asarray(jax.nn.softmax(logits))


def test_weighted_is_proportional_within_the_band():
    weights = jnp.array([0.1, 0.2, 0.3, 0.4])
    mask = jnp.array([True, True, False, True])
    np.testing.assert_allclose(probabilities(pcl.selection_logits(weights, mask)),
                               [0.1 / 0.7, 0.2 / 0.7, 0.0, 0.4 / 0.7], rtol=1e-6)


def test_weighted_falls_back_to_uniform_below_1e_12():
    weights = jnp.array([1e-14, 3e-14, 2e-13, 1e-15])
    mask = jnp.array([True, False, True, True])
    np.testing.assert_allclose(probabilities(pcl.selection_logits(weights, mask)),
                               [1 / 3, 0, 1 / 3, 1 / 3], rtol=1e-6)


def test_multiweighted_terms():
    hp = {"beta1": 2.0, "beta2": 0.0, "beta3": 0.0}
    p, p_old = jnp.array([0.1, 0.5, 0.9]), jnp.array([0.3, 0.5, 0.2])
    novel = jnp.array([1.0, 2.0, 0.5])
    np.testing.assert_allclose(pcl.multiweighted_score(p, p_old, novel, hp), [0.18, 0.5, 0.18],
                               rtol=1e-6)
    hp = {"beta1": 0.0, "beta2": 1.5, "beta3": 0.0}
    np.testing.assert_allclose(pcl.multiweighted_score(p, p_old, novel, hp), [0.3, 0.0, 1.05],
                               rtol=1e-6)
    hp = {"beta1": 0.0, "beta2": 0.0, "beta3": 0.5}
    np.testing.assert_allclose(pcl.multiweighted_score(p, p_old, novel, hp), [0.5, 1.0, 0.25])


def test_novelty_uses_only_remembered_goals():
    goals = jnp.array([[0.0, 0.0], [3.0, 4.0]])
    recent = jnp.array([[0.0, 1.0], [3.0, 0.0], [100.0, 100.0]])
    valid = jnp.array([True, True, False])
    np.testing.assert_allclose(pcl.novelty(goals, recent, valid), [1.0, 4.0])
    np.testing.assert_allclose(pcl.novelty(goals, recent, jnp.zeros(3, bool)), [0.0, 0.0])


def reference_adaptive(outcomes, q_lower, q_upper, hp, window):
    """Section 3.2.2 transcribed literally, with the clamp read as intended."""
    history, trace = [], []
    for outcome in outcomes:
        history = (history + [outcome])[-window:]
        sr = sum(history) / len(history)
        s = 0
        for value in reversed(history):
            if value != history[-1]:
                break
            s += 1
        cf = (1 - abs(sr - hp["success_target"])) * hp["alpha"] ** s
        sign = -1 if outcome == 1 else 1
        q_lower = min(max(q_lower + sign * hp["quantile_lr"] * cf, hp["q_lower_min"]),
                      hp["q_lower_max"])
        q_upper = min(max(q_upper + sign * hp["quantile_lr"] * cf, hp["q_upper_min"]),
                      hp["q_upper_max"])
        q_lower = min(q_lower, q_upper - pcl.QUANTILE_GAP)
        trace.append((q_lower, q_upper, s))
    return trace


def test_adaptive_quantiles_follow_the_formula():
    hp = {"success_target": 0.6, "alpha": 1.3, "quantile_lr": 0.05, "q_lower_min": 0.05,
          "q_lower_max": 0.5, "q_upper_min": 0.62, "q_upper_max": 0.95}
    rng = np.random.default_rng(0)
    outcomes = [1, 1, 1, 1, 1, 1, 1, 0, 0, 1] + rng.integers(0, 2, 30).tolist() + [0] * 12
    window = 8
    expected = reference_adaptive(outcomes, 0.3, 0.8, hp, window)
    ring = jnp.zeros(window)
    q_lower, q_upper = jnp.float32(0.3), jnp.float32(0.8)
    hit_bounds = set()
    for count, (outcome, (ql, qu, s)) in enumerate(zip(outcomes, expected, strict=True), 1):
        ring = ring.at[(count - 1) % window].set(outcome)
        assert int(pcl.streak(ring, jnp.int32(count))) == s
        q_lower, q_upper = pcl.adapt_quantiles(q_lower, q_upper, ring, jnp.int32(count), hp)
        np.testing.assert_allclose([float(q_lower), float(q_upper)], [ql, qu], atol=1e-5)
        hit_bounds |= {v for v in (ql, qu) if v in (0.05, 0.95, 0.62, 0.5)}
    assert {0.05, 0.62} <= hit_bounds and 0.95 in hit_bounds  # clamps were exercised


def pcl_trainer(overrides: list[str], steps: int):
    """(config, trainer, hyperparameters, keys) of a tiny 2-seed PCL run."""
    config = resolve(overrides=overrides, curriculum="pcl", steps=steps, seeds=2)
    return (config, make_train(config), stack_hyperparameters(config),
            jax.vmap(jax.random.key)(jnp.array([0, 1])))


@pytest.fixture(scope="module")
def pcl_run(tiny_overrides):
    config, trainer, hp, config_keys = pcl_trainer(
        tiny_overrides + ["pcl.strategy=multiweighted", "pcl.adaptive_quantiles=true",
                          "pcl.candidates=mdn",
                          "pcl.mdn.hidden=[32, 32]", "pcl.num_samples=128",
                          "pcl.warmup_episodes=5", "pcl.mdn.batch_size=64"], 2000)
    state, metrics = jax.jit(trainer.train)(config_keys, hp)
    return config, state, jax.device_get(metrics)


def test_pcl_loop_runs_vmapped_with_finite_losses(pcl_run):
    config, state, metrics = pcl_run
    for name in ("pcl/mdn_loss", "pcl/mdn_nll", "pcl/mdn_kl", "pcl/mdn_l2", "sac/critic_loss"):
        assert np.all(np.isfinite(metrics[name])), name
    # after the 5 warm-up episodes every choice comes from the model
    assert metrics["pcl/proposed_by_model"][-1].min() == 1.0
    assert np.all(metrics["pcl/band_size"][-1] > 0)
    assert np.all(metrics["pcl/band_size"][-1] <= config.pcl.num_samples)
    assert not np.array_equal(metrics["pcl/mdn_loss"][:, 0], metrics["pcl/mdn_loss"][:, 1])
    # MDN trained every 4 env steps once learning started (step 200)
    assert int(state.runs.curriculum.mdn.updates[0]) == (2000 - 200) // 4 + 1
    assert np.all(metrics["pcl/q_lower"] < metrics["pcl/q_upper"])


def test_chosen_goals_stay_in_the_goal_space(pcl_run):
    """Candidates drawn from the MDN (which can draw outside the goal space) in the
    compiled loop: every chosen goal lies in [-1, 1]."""
    _, _, metrics = pcl_run
    goals = metrics["chosen_goals"][metrics["chosen_mask"]]
    assert goals.size > 0 and goals.min() >= -1 and goals.max() <= 1


def test_model_candidates_are_kept_in_the_goal_space_and_chosen_from_the_band(tiny_overrides):
    """An MDN whose 8 components sit at -3 ... 3 (scale 0.5) around a goal space of
    [-1, 1]: its candidates are clipped into the space (some at each bound, some
    inside), and each chosen goal is one of the candidates of the band."""
    config = resolve(overrides=tiny_overrides + [
        "pcl.candidates=mdn", "pcl.strategy=weighted", "pcl.mdn.hidden=[16]",
        "pcl.num_samples=64", "pcl.warmup_episodes=0"], curriculum="pcl", seeds=1)
    trainer = make_train(config)
    curriculum = trainer.curriculum
    hp = jax.tree.map(lambda leaf: leaf[0], stack_hyperparameters(config))
    state = curriculum.init(jax.random.key(0), hp)
    K = config.pcl.mdn.num_mixtures
    params = dict(state.mdn.params)  # the heads after the hidden block: logits, means, scales
    for head, bias in (("Dense_1", np.zeros(K)), ("Dense_2", np.linspace(-3, 3, K)),
                       ("Dense_3", np.full(K, np.log(np.expm1(0.5))))):
        params[head] = {"kernel": jnp.zeros_like(params[head]["kernel"]),
                        "bias": jnp.asarray(bias, jnp.float32)}
    state = state._replace(mdn=state.mdn._replace(params=params, updates=jnp.int32(1)))
    s0 = trainer.env.reset(jax.random.key(1)).obs
    def policy(obs, goals):  # the MDN's action input; any policy will do
        return 0.5 * goals

    prepared = curriculum.prepare(state, jax.random.key(2), s0, AgentView(policy, None), hp)
    goals = np.asarray(prepared["goals"])[:, 0]
    assert goals.min() == -1 and goals.max() == 1 and np.any(np.abs(goals) < 1)
    band = np.asarray(prepared["band"])
    assert 0 < band.sum() < band.size
    for seed in range(5):
        _, goal, info = curriculum.choose(state, prepared, jax.random.key(10 + seed), hp)
        assert float(info["proposed_by_model"]) == 1
        assert np.isin(float(goal[0]), goals[band]), (goal, goals[band])


def test_each_ended_episode_reports_the_score_its_goal_was_chosen_with(tiny_overrides):
    """The goals pending at the end of one chunk end in the next: their first ended
    record per env carries exactly the score and quantile they were chosen with, and a
    static band holds every chosen quantile."""
    _, trainer, hp, keys = pcl_trainer(
        tiny_overrides + ["pcl.mdn.hidden=[16]", "pcl.num_samples=64",
                          "pcl.warmup_episodes=2", "pcl.mdn.batch_size=32",
                          "pcl.q_lower=0.25", "pcl.q_upper=0.75"], 1200)
    chunk = jax.jit(trainer.chunk, static_argnums=2)
    state = jax.jit(trainer.init)(keys, hp)
    state, _ = chunk(state, hp, 300)
    pending = jax.device_get(state.runs.goal_diagnostics)
    state, summary = jax.device_get(chunk(state, hp, 300))
    done = summary["chosen_mask"]  # [I, K, E]
    ended = summary["ended_goal"]
    checked = 0
    for k, e in np.argwhere(done.any(axis=0)):
        first = np.argmax(done[:, k, e])
        for name in ("chosen_score", "chosen_quantile"):
            np.testing.assert_array_equal(ended[name][first, k, e], pending[name][k, e])
        checked += np.isfinite(pending["chosen_score"][k, e])
    assert checked > 0
    outcomes = summaries.goal_outcomes(summary)
    assert len(outcomes) == 2 and sum(map(len, outcomes)) > 0
    for run_outcomes in outcomes:
        score, quantile, success = np.asarray(run_outcomes).T
        assert np.all((score > 0) & (score <= 1)) and set(success) <= {0.0, 1.0}
        assert np.all((quantile >= 0.25) & (quantile <= 0.75 + 1 / 64))


def test_batched_boundary_matches_proposing_env_by_env(tiny_overrides):
    """The trainer resets and prepares proposals for all ended episodes of all runs at
    once (`sparse.map_marked`), then chooses env by env: the same goals, diagnostics
    and curriculum state as proposing for each ended env in order, one `propose` after
    another. Multiweighted right after a model update, so the learning-progress term
    (scores under the MDN of the previous choice) is live for each run's first choice."""
    config = resolve(overrides=tiny_overrides + [
        "num_envs=4", "pcl.strategy=multiweighted", "pcl.adaptive_quantiles=true",
        "pcl.mdn.hidden=[16]", "pcl.num_samples=32", "pcl.warmup_episodes=0",
        "pcl.mdn.batch_size=16", "pcl.beta2=5.0"], curriculum="pcl", seeds=2)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.jit(trainer.init)(jax.vmap(jax.random.key)(jnp.array([3, 4])), hp)
    runs = state.runs
    learned, _ = jax.jit(jax.vmap(lambda cur, key, replay, networks, hp: trainer.curriculum.learn(
        cur, key, replay, agent_view(trainer.agent, networks), hp)))(
        runs.curriculum, jax.random.split(jax.random.key(5), 2), runs.replay, runs.agent, hp)
    assert bool(jnp.all(learned.model_changed))
    done = jnp.array([[1, 0, 1, 1], [0, 1, 0, 1]], jnp.float32)
    success = jnp.array([[1, 0, 0, 1], [0, 1, 0, 0]], jnp.float32)
    runs = runs._replace(curriculum=learned, env_state=runs.env_state.replace(
        done=done, info={**runs.env_state.info, "success": success}))
    keys = jax.random.split(jax.random.key(6), 2)
    after, episode = jax.jit(trainer.episode_boundaries)(runs, keys, hp)

    # the reference's steps compiled one by one (eager dispatch was most of the time)
    update, reset = jax.jit(trainer.curriculum.update), jax.jit(trainer.env.reset)
    prepare = jax.jit(lambda cur, key, obs, networks, hp: trainer.curriculum.prepare(
        cur, key, obs, agent_view(trainer.agent, networks), hp))
    choose = jax.jit(trainer.curriculum.choose)
    for k in range(2):
        cur = jax.tree.map(lambda leaf, k=k: leaf[k], learned)
        run_hp = jax.tree.map(lambda leaf, k=k: leaf[k], hp)
        networks = jax.tree.map(lambda leaf, k=k: leaf[k], runs.agent)
        ended = [e for e in range(4) if done[k, e]]
        for e in ended:
            cur = update(cur, success[k, e] > 0, run_hp)
        reset_key, prepare_key, choose_key = jax.random.split(keys[k], 3)
        reset_keys = jax.random.split(reset_key, 4)
        prepare_keys = jax.random.split(prepare_key, 4)
        choose_keys = []  # env by env off the run's choice key (`keys.scan_with_keys`)
        for _ in range(4):
            choose_key, env_key = jax.random.split(choose_key)
            choose_keys.append(env_key)
        for e in ended:
            fresh = reset(reset_keys[e])
            prepared = prepare(cur, prepare_keys[e], fresh.obs, networks, run_hp)
            cur, goal, info = choose(cur, prepared, choose_keys[e], run_hp)
            np.testing.assert_allclose(np.asarray(after.env_state.obs[k, e]),
                                       np.asarray(fresh.obs), rtol=1e-6)
            # the record holds the goal of the episode that ended, not the new one
            np.testing.assert_array_equal(np.asarray(episode["goal"][k, e]),
                                          np.asarray(runs.env_state.info["goal"][k, e]))
            np.testing.assert_allclose(np.asarray(after.env_state.info["goal"][k, e]),
                                       np.asarray(goal), rtol=1e-5)
            for name, value in info.items():
                np.testing.assert_allclose(np.asarray(episode["curriculum"][name][k, e]),
                                           np.asarray(value), rtol=1e-4, err_msg=name)
        got = jax.tree.map(lambda leaf, k=k: leaf[k], after.curriculum)
        names = ("recent_goals", "recent_count", "outcome_count", "q_lower", "q_upper",
                 "model_changed", "previous_params")
        chex.assert_trees_all_close({name: getattr(got, name) for name in names},
                                    {name: getattr(cur, name) for name in names}, rtol=1e-6)
    # envs whose episode did not end keep their state
    kept = np.asarray(done) == 0
    np.testing.assert_array_equal(np.asarray(after.env_state.obs)[kept],
                                  np.asarray(runs.env_state.obs)[kept])


def test_pcl_proposes_only_once_its_model_has_learned(tiny_overrides):
    """One warm-up episode, but the agent (and so the MDN) learns only from env step
    600: every goal chosen before the MDN's first update is a uniform one, not logged
    as the model's (no score, no quantile); once it learns, the model proposes."""
    _, trainer, hp, keys = pcl_trainer(
        tiny_overrides + ["pcl.mdn.hidden=[16]", "pcl.num_samples=16", "pcl.warmup_episodes=1",
                          "pcl.mdn.batch_size=16", "sac.warmup_steps=600"], 1200)
    chunk = jax.jit(trainer.chunk, static_argnums=(2, 3))
    state = jax.jit(trainer.init)(keys, hp)
    by_model, scored = [], []
    for _ in range(3):  # env steps 0-400, 400-800, 800-1200
        updates = np.asarray(state.runs.curriculum.mdn.updates)
        state, summary = jax.device_get(chunk(state, hp, 400, False))
        by_model.append(summary["pcl/proposed_by_model"])
        ended = summary["ended_goal"]["chosen_score"][summary["chosen_mask"]]
        scored.append(np.isfinite(ended).sum())
    assert updates.min() > 0 and np.asarray(state.runs.curriculum.mdn.updates).min() > 0
    np.testing.assert_array_equal(by_model[0], 0.0)  # 10 episodes, the model untrained
    assert scored[0] == 0
    np.testing.assert_array_equal(by_model[2], 1.0)
    assert scored[2] > 0
