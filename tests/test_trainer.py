"""The scanned training program: it learns, reproduces, keeps runs apart; HER
relabelling, metrics, schedules."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcljax import replay as rb
from pcljax.config_fields import ConfigError
from pcljax.config_files import resolve
from pcljax.runs import run_keys, run_seeds, run_table, stack_hyperparameters
from pcljax.trainer import make_train, schedule

#: the learning run's seeds: three to learn on, and seed 0 again
LEARNING_SEEDS = [0, 1, 2, 0]


@pytest.fixture(scope="module")
def trained(tiny_config):
    trainer = make_train(tiny_config)
    keys = jax.vmap(jax.random.key)(jnp.array([0, 1, 0]))  # runs 0 and 2 share a seed
    hp = stack_hyperparameters(tiny_config)
    state, metrics = jax.jit(trainer.train)(keys, hp)
    return trainer, state, jax.device_get(metrics)


@pytest.fixture(scope="module")
def learned(learning_overrides):
    """10k steps of 4 DC-motor runs (`LEARNING_SEEDS`); the compiled program is
    returned too, for other batches of 4 runs of the same static config."""
    config = resolve(overrides=learning_overrides, steps=10_000, seeds=len(LEARNING_SEEDS))
    train = jax.jit(make_train(config).train)
    state, metrics = train(jax.vmap(jax.random.key)(jnp.array(LEARNING_SEEDS)),
                           stack_hyperparameters(config))
    return config, train, state, jax.device_get(metrics)


def test_sac_learns_the_dc_motor(learned):
    """Trained coverage (the mean of the last two evaluations) beats the untrained
    policy's (the first evaluation, before any update) by 0.3 on the mean of seeds
    0-2. Seen: untrained 0.1 on each seed, trained 0.7, 0.85 and 0.75."""
    config, _, state, metrics = learned
    coverage = metrics["coverage"][:, :3]  # [evaluations, seeds 0-2]
    chex.assert_shape(coverage, (10, 3))
    # successes of 10 goals x 4 attempts: a multiple of 1/40
    np.testing.assert_allclose(coverage * 40, np.round(coverage * 40), atol=1e-4)
    untrained, trained = coverage[0].mean(), coverage[-2:].mean()
    assert trained >= untrained + 0.3, (coverage[0], coverage[-2:])
    # updates every 8 env steps from step 1200 on
    np.testing.assert_array_equal(state.runs.agent.updates, (10_000 - 1200) // 8 + 1)


def early(metrics, run):
    """One run's scalar metrics at the first two evaluations (1k steps, untrained, and
    2k steps, after 100 updates)."""
    return {name: m[:2, run] for name, m in metrics.items() if not isinstance(m, dict)
            and m.ndim == 2}


#: Bit-identical results need the same batch: XLA's CPU kernels round a run's values
#: differently by its place in a batched computation and by what its neighbours do
#: (seen: seed 0 as run 0 and as run 3 of one batch differ by 1e-5 relative after 100
#: updates, and their coverage parts after 4k steps). A run elsewhere in a batch is
#: compared to rounding, over the first evaluations, where a wrong seed or
#: hyperparameter moves the losses by far more.
ROUNDING = 1e-3


def test_same_seed_reproduces_and_seeds_differ(learned):
    """The program run again from the same keys gives every metric and parameter bit
    for bit, on runs whose coverage moves (so equal coverage is not equal zeros); seed 0
    elsewhere in the batch gives run 0's results to rounding; seed 1 other results."""
    config, train, state, metrics = learned
    again_state, again = jax.device_get(
        train(jax.vmap(jax.random.key)(jnp.array(LEARNING_SEEDS)), stack_hyperparameters(config)))
    chex.assert_trees_all_equal(again, metrics)
    chex.assert_trees_all_equal(again_state.runs.agent, jax.device_get(state.runs.agent))
    coverage = metrics["coverage"]
    assert all(len(set(coverage[:, run])) >= 3 for run in range(4)), coverage
    chex.assert_trees_all_close(early(metrics, 3), early(metrics, 0), rtol=ROUNDING)
    np.testing.assert_array_equal(metrics["coverage"][0, 3], metrics["coverage"][0, 0])
    for name in ("sac/critic_loss", "sac/actor_loss", "sac/q_mean"):
        assert not np.allclose(metrics[name][1, 1], metrics[name][1, 0], rtol=10 * ROUNDING)
    assert not np.array_equal(coverage[:, 0], coverage[:, 1])


def test_varied_hyperparameters_share_one_program(learned, learning_overrides):
    """A batch over two learning rates x two seeds runs in the learning run's compiled
    program: its learning-rate-1e-3 runs are that run's seeds 0 and 1 (to rounding,
    over the first evaluations: runs do not leak into each other), the 4e-3 ones differ."""
    config = resolve(overrides=learning_overrides + ["vary.sac.learning_rate=[0.001, 0.004]"],
                     steps=10_000, seeds=2)
    assert config.runs == 4
    hp = stack_hyperparameters(config)
    np.testing.assert_allclose(hp["sac"]["learning_rate"], [1e-3, 1e-3, 4e-3, 4e-3])
    np.testing.assert_array_equal(run_seeds(config), [0, 1, 0, 1])
    plain_config, train, _, plain = learned
    assert plain_config.sac.learning_rate == 1e-3
    _, metrics = jax.device_get(train(run_keys(config), hp))
    for run in (0, 1):
        chex.assert_trees_all_close(early(metrics, run), early(plain, run), rtol=ROUNDING)
    for name in ("sac/critic_loss", "sac/actor_loss", "sac/q_mean"):
        assert not np.allclose(metrics[name][1, 2], metrics[name][1, 0], rtol=10 * ROUNDING)
    assert len(set(metrics["coverage"][:, 2])) >= 3  # its coverage moves too


def test_run_order_of_a_grid(tiny_overrides):
    """Variant-major, the last varied name fastest, seeds fastest of all; hyperparameters,
    seeds and the run table agree."""
    config = resolve(overrides=tiny_overrides + ["vary.sac.learning_rate=[0.001, 0.004]",
                                                 "vary.sac.tau=[0.01, 0.02]"], seeds=2)
    hp = stack_hyperparameters(config)
    np.testing.assert_allclose(hp["sac"]["learning_rate"], [1e-3] * 4 + [4e-3] * 4)
    np.testing.assert_allclose(hp["sac"]["tau"], [0.01, 0.01, 0.02, 0.02] * 2)
    table = run_table(config)
    assert [r["seed"] for r in table] == [0, 1] * 4
    for r, entry in enumerate(table):
        assert entry["run"] == r
        assert entry["vary"] == {
            "sac.learning_rate": pytest.approx(float(hp["sac"]["learning_rate"][r])),
            "sac.tau": pytest.approx(float(hp["sac"]["tau"][r]))}


def test_init_refuses_mismatched_keys(tiny_config):
    trainer = make_train(tiny_config)
    with pytest.raises(ConfigError, match="run keys for hyperparameters of"):
        trainer.init(jax.vmap(jax.random.key)(jnp.arange(2)), stack_hyperparameters(tiny_config))


def test_sequential_updates_only_for_large_networks_on_one_cpu():
    paper = resolve(overrides=["sac.hidden=[400, 600, 600]", "sac.batch_size=900"])
    assert make_train(paper).updates.sequential  # 5.4e8 multiply-adds per update
    assert not make_train(resolve()).updates.sequential  # [256, 256] / 256: 1.7e7
    forced = dataclasses.replace(resolve(), run_updates="sequential")
    assert make_train(forced).updates_sequentially(3)
    assert not make_train(forced).updates_sequentially(1)


def test_sequential_updates_match_vmapped(trained, tiny_config):
    """Updating runs one after another (the CPU path for large networks) computes what
    the vmapped updates compute, each run with its own hyperparameters. One call's
    updates from the trained state are compared, not whole runs: over 600 updates the
    rounding of batched vs plain matmuls grew to 1.9e-3 relative on one CI machine."""
    vmapped_trainer, state, _ = trained
    sequential_trainer = make_train(dataclasses.replace(tiny_config, run_updates="sequential"))
    assert sequential_trainer.updates_sequentially(3)
    assert not vmapped_trainer.updates_sequentially(3)
    hp = stack_hyperparameters(tiny_config)
    # runs 0 and 2 hold the same state: a learning rate of their own (which lives in the
    # optimiser states) tells them apart
    rates = jnp.array([1e-3, 1e-3, 4e-3])

    def at_rates(opt):
        return opt._replace(hyperparams={**opt.hyperparams, "learning_rate": rates})

    agent = state.runs.agent
    runs = state.runs._replace(agent=agent._replace(
        actor_opt=at_rates(agent.actor_opt), critic_opt=at_rates(agent.critic_opt),
        alpha_opt=at_rates(agent.alpha_opt)))
    keys = jax.vmap(jax.random.key)(jnp.array([5, 6, 5]))
    sequential = jax.jit(sequential_trainer.update_agents)(runs, keys, hp)
    vmapped = jax.jit(vmapped_trainer.update_agents)(runs, keys, hp)
    for got, want in zip(jax.tree.leaves(sequential), jax.tree.leaves(vmapped), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    # the learning rate reached run 2: its critic moved further than run 0's
    gap = max(np.max(np.abs(leaf[2] - leaf[0]))
              for leaf in jax.tree.leaves(vmapped[0].critic_params))
    assert gap > 1e-4


def test_metrics_are_finite_and_counted(trained):
    trainer, state, metrics = trained
    chex.assert_shape(metrics["coverage"], (2, 3))  # 2 evaluations x 3 runs
    chex.assert_tree_all_finite({name: metrics[name] for name in (
        "sac/critic_loss", "sac/actor_loss", "sac/temperature", "sac/entropy")})
    # 40-step episodes, 800 steps: at least 20 episodes per run (more if some succeed)
    assert np.all(metrics["episodes"].sum(axis=0) >= 20)
    chosen = metrics["chosen_mask"].sum(axis=(1, 3))
    np.testing.assert_array_equal(chosen, metrics["episodes"])
    assert int(state.env_steps) == 800
    assert int(state.runs.replay.size[0]) == 800
    # (800 - 200 warm-up) / 1 update per step
    assert int(state.runs.agent.updates[0]) == 800 - 200 + 1


def test_her_relabels_with_the_hold_rule(tiny_overrides):
    """HER's goals are future achieved goals of the same episode, and its rewards those
    of the hold rule, recomputed here from the stored ring; 400 steps into a ring of 280
    slots, so the ring has wrapped."""
    config = resolve(overrides=tiny_overrides + ["replay.her_ratio=1.0",
                                                 "env_options.success_tolerance=0.6",
                                                 "replay.capacity=280"],
                     steps=400, seeds=1)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state, _ = jax.jit(trainer.chunk, static_argnums=2)(
        jax.jit(trainer.init)(jax.vmap(jax.random.key)(jnp.array([3])), hp), hp, 400)
    replay = jax.tree.map(lambda a: a[0], state.runs.replay)
    run_hp = jax.tree.map(lambda a: a[0], hp)
    key = jax.random.key(11)
    batch = rb.her_batch(replay, trainer.env, key, config.sac.batch_size,
                         run_hp["replay"]["her_ratio"])
    index_key, future_key, _ = jax.random.split(key, 3)
    index = rb.sample_indices(replay, index_key, config.sac.batch_size)
    future = rb.future_index(replay, index, future_key)
    next_obs = np.asarray(replay.next_obs)
    ids, steps = np.asarray(replay.episode_id), np.asarray(replay.step_in_episode)
    T = next_obs.shape[0]
    assert int(replay.pointer) == 400 % T and int(replay.size) == T
    slot, future_slot = np.asarray(index.slot), np.asarray(future.slot)
    env_index = np.asarray(index.env)
    # the future transition: same episode, same step or later
    np.testing.assert_array_equal(ids[future_slot, env_index], ids[slot, env_index])
    assert np.all(steps[future_slot, env_index] >= steps[slot, env_index])
    goal = next_obs[future_slot, np.asarray(future.env), :1]
    np.testing.assert_allclose(np.asarray(batch["x"][:, 2:]), goal)
    expected = []
    for b, (s, e) in enumerate(zip(np.asarray(index.slot), np.asarray(index.env), strict=True)):
        ok = steps[s, e] >= 9
        for lag in range(10):
            p = (s - lag) % T
            ok &= ids[p, e] == ids[s, e] and steps[p, e] == steps[s, e] - lag
            ok &= abs(next_obs[p, e, 0] - goal[b, 0]) < 0.6
        expected.append(float(ok))
    np.testing.assert_array_equal(np.asarray(batch["reward"]), expected)
    np.testing.assert_array_equal(np.asarray(batch["terminal"]), expected)
    assert 0 < np.mean(expected) < 1  # both outcomes occur, so the test can fail


def test_schedule():
    assert schedule(14, 1, "x") == (14, 1)
    assert schedule(16, 4, "x") == (4, 1)
    assert schedule(2, 8, "x") == (1, 4)
    with pytest.raises(ConfigError, match="divide"):
        schedule(6, 4, "x")


def test_chunks_cover_the_requested_steps(tiny_overrides):
    trainer = make_train(resolve(overrides=tiny_overrides, steps=1000))
    assert trainer.chunk_sizes() == [400, 400, 200]
    with pytest.raises(ConfigError, match="multiple of eval_every"):
        trainer.train(jax.vmap(jax.random.key)(jnp.arange(1)),
                      stack_hyperparameters(trainer.config))


def key_data(tree):
    """`tree` with its PRNG keys as their raw data (which compares as arrays do)."""
    return jax.tree.map(lambda leaf: jax.random.key_data(leaf) if jax.dtypes.issubdtype(
        leaf.dtype, jax.dtypes.prng_key) else leaf, tree)


def test_checkpoint_round_trip(trained, tmp_path):
    from pcljax import checkpoints

    trainer, state, _ = trained
    checkpoints.save_checkpoint(tmp_path, state, 800)
    restored, step = checkpoints.load_checkpoint(tmp_path, jax.eval_shape(lambda: state))
    assert step == 800 and checkpoints.latest_checkpoint(tmp_path) == 800
    chex.assert_trees_all_equal(key_data(restored), key_data(state))


def equations(jaxpr, context=()):
    """(enclosing control-flow primitives, equation) of every equation of a jaxpr, those
    of its sub-jaxprs included."""
    for eqn in jaxpr.eqns:
        yield context, eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from equations(sub, (*context, eqn.primitive.name))


def matmuls(jaxpr):
    """(enclosing control-flow primitives, operand shapes) of every matmul of a jaxpr."""
    return [(context, [v.aval.shape for v in eqn.invars])
            for context, eqn in equations(jaxpr) if eqn.primitive.name == "dot_general"]


#: per curriculum: its overrides, the candidate count of its proposals and the batch
#: sizes of its model's updates (none for MEGA, whose refit has no matmul)
RARE_WORK = {
    "pcl": (["pcl.num_samples=37", "pcl.mdn.batch_size=29", "pcl.mdn.hidden=[16]",
             "pcl.strategy=multiweighted"], 37, (29,)),
    "mega": (["mega.num_candidates=37", "mega.kde_samples=41"], 37, ()),
    "vds": (["vds.num_candidates=37", "vds.batch_size=29", "vds.hidden=[16]"], 37, (29,)),
}


@pytest.mark.parametrize("curriculum", RARE_WORK)
def test_rare_work_stays_under_real_branches(tiny_overrides, curriculum):
    """In the jaxpr of one loop iteration of 3 vmapped runs, every matmul of a goal
    proposal (M = 37 candidates) sits in the while loop of `map_marked` inside the
    boundary's cond, and every SAC (batch 23) and curriculum model (batch 29) update
    matmul under a cond: none has become a select that computes it for every env or run
    at every step (what a per-env `lax.cond` under `jax.vmap` turns into)."""
    overrides, candidates, model_batches = RARE_WORK[curriculum]
    config = resolve(overrides=tiny_overrides + ["num_envs=2", "sac.batch_size=23",
                                                 *overrides],
                     curriculum=curriculum, seeds=3)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.eval_shape(trainer.init, run_keys(config), hp)
    found = {size: [] for size in (candidates, 23, *model_batches)}
    for context, shapes in matmuls(jax.make_jaxpr(trainer.iteration)(state, hp).jaxpr):
        for size, seen in found.items():
            if any(size in shape for shape in shapes):
                seen.append(context)
    assert all(found.values()), {size: len(seen) for size, seen in found.items()}
    for context in found[candidates]:
        assert "while" in context and context.index("cond") < context.index("while"), context
    for size in (23, *model_batches):
        for context in found[size]:
            assert "cond" in context, context


def shaped(jaxpr, size):
    """The enclosing control-flow primitives of every equation of a jaxpr with an output
    that has an axis of `size`."""
    return [context for context, eqn in equations(jaxpr)
            if any(size in getattr(v.aval, "shape", ()) for v in eqn.outvars)]


def test_omegas_estimate_stays_under_a_real_branch(tiny_overrides):
    """MEGA's OMEGA estimate (its 43 env goals' KDEs, no matmul) runs only under its
    scheduled call's cond: no equation of that size sits outside a cond, nor in the env
    step and its episode boundaries."""
    config = resolve(overrides=tiny_overrides + [
        "num_envs=2", "mega.kde_samples=41", "mega.num_candidates=37", "mega.omega=true",
        "mega.omega_samples=43"], curriculum="mega", seeds=3)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.eval_shape(trainer.init, run_keys(config), hp)
    contexts = shaped(jax.make_jaxpr(trainer.iteration)(state, hp).jaxpr, 43)
    assert contexts and all("cond" in context for context in contexts), contexts
    # and not in the env step and its episode boundaries (a cond of their own)
    assert not shaped(jax.make_jaxpr(trainer._step)(state, hp).jaxpr, 43)


@pytest.mark.parametrize("sac_every, model_every, num_envs, levels", [
    (14, 4, 1, ((14, ("sac",)), (4, ("pcl",)), (1, ()))),  # the paper's
    (4, 8, 2, ((4, ("pcl",)), (2, ("sac",)), (1, ()))),  # 2 envs: 2 and 4 iterations
    (6, 6, 1, ((6, ("sac", "pcl")), (1, ()))),
    (1, 4, 1, ((4, ("pcl",)), (1, ("sac",)))),
])
def test_update_levels(tiny_overrides, sac_every, model_every, num_envs, levels):
    config = resolve(overrides=tiny_overrides + [
        f"sac.train_every={sac_every}", f"pcl.mdn.train_every={model_every}",
        f"num_envs={num_envs}", "eval_every=800"], curriculum="pcl")
    assert make_train(config).update_levels() == levels


WINDOW_CASES = {
    # nested periods (the model's windows inside the agent's), 2 envs, gSDE redrawn
    # with the agent's updates
    "nested": ["sac.train_every=8", "pcl.mdn.train_every=4", "num_envs=2",
               "sac.exploration=gsde"],
    # the paper's periods (the agent's windows cut the model's), gSDE redrawn on its
    # own schedule
    "crossed": ["sac.train_every=14", "pcl.mdn.train_every=4", "sac.exploration=gsde",
                "sac.gsde_redraw_every=3"],
}


@pytest.mark.parametrize("case", WINDOW_CASES)
def test_chunks_give_the_results_of_iterations_one_by_one(tiny_overrides, case):
    """Three chunks of 2 PCL runs, of 4 agent periods and 3 iterations each (so the
    second and third start in the middle of windows, and end there), leave every leaf
    of the state bit-identical to `Trainer.iteration` called one iteration at a time,
    which checks every update at every iteration (the chunk's end splitting the keys as
    an evaluation does); and their episode counts match."""
    config = resolve(overrides=tiny_overrides + WINDOW_CASES[case] + [
        "pcl.mdn.hidden=[16]", "pcl.num_samples=16", "pcl.warmup_episodes=1",
        "sac.warmup_steps=40", "sac.batch_size=32"], curriculum="pcl", steps=800, seeds=2)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    start = jax.jit(trainer.init)(run_keys(config), hp)
    iterations = 4 * trainer.update_levels()[0][0] + 3
    chunk = jax.jit(trainer.chunk, static_argnums=(2, 3))
    state, episodes = start, 0
    for _ in range(3):
        state, summary = chunk(state, hp, iterations, False)
        episodes += np.asarray(summary["episodes"])
    iteration = jax.jit(trainer.iteration)
    one_by_one, ended = start, 0
    for i in range(1, 3 * iterations + 1):
        one_by_one, trace = iteration(one_by_one, hp)
        ended += np.asarray(trace["episode"]["done"]).sum(axis=1)
        if i % iterations == 0:  # a chunk's end takes the evaluation's key
            runs = one_by_one.runs
            runs = runs._replace(key=jax.vmap(jax.random.split)(runs.key)[:, 0])
            one_by_one = one_by_one._replace(runs=runs)
    assert int(state.env_steps) == int(one_by_one.env_steps) > trainer.learning_starts
    chex.assert_trees_all_equal(key_data(state), key_data(one_by_one))
    np.testing.assert_array_equal(episodes, ended)
    assert ended.min() >= 2  # episodes ended, so goals were proposed on the way


def test_scheduled_updates_are_one_cond_per_window(tiny_overrides):
    """In the jaxpr of a chunk (agent every 14 iterations, model every 4), every SAC
    update matmul sits under a cond in the loop over the agent's windows, every model
    update matmul under a cond in the loop over the model's windows inside it, and every
    goal proposal matmul in the loop over iterations inside that: no update is a cond
    at every iteration any more."""
    config = resolve(overrides=tiny_overrides + [
        "sac.train_every=14", "pcl.mdn.train_every=4", "sac.batch_size=23",
        "pcl.mdn.batch_size=29", "pcl.mdn.hidden=[16]", "pcl.num_samples=37"],
        curriculum="pcl", seeds=2)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.eval_shape(trainer.init, run_keys(config), hp)
    jaxpr = jax.make_jaxpr(lambda s: trainer.chunk(s, hp, 30, False))(state).jaxpr
    found = {23: [], 29: [], 37: []}
    for context, shapes in matmuls(jaxpr):
        for size, seen in found.items():
            if any(size in shape for shape in shapes):
                seen.append(context)
    assert all(found.values()), {size: len(seen) for size, seen in found.items()}
    assert all(context[:2] == ("while", "cond") for context in found[23]), found[23]
    assert all(context[:3] == ("while", "while", "cond") for context in found[29]), found[29]
    assert all(context[:4] == ("while", "while", "while", "cond") for context in found[37])
