"""Why evaluation episodes succeed less often than training episodes: one trained
policy's episodes run training-style and evaluation-style on the same goals and start
states, with the policy frozen or moving as it moves during training.

    python -m benchmarks.eval_gap --out benchmarks/results/eval-gap/cpu-2core.json \\
        --figures docs/figures/eval-gap

Trains `--seeds` runs of a config (default: pcljax's defaults on the DC motor) for
`--steps` env steps, then keeps the actor after each of the next `--snapshots` agent
updates (a snapshot every `train_every` env steps, as training changes it). From the
first snapshot on, on fixed goal sets and fixed start states (the same for every mode):

    frozen    the first snapshot for the whole episode (what an evaluation runs)
    moving    the snapshots in order, the next one every `train_every` env steps (what a
              training episode meets), starting at several offsets

each with the deterministic and the exploring (behaviour) policy, on the env's
evaluation goals (x its attempts) and on goals drawn from the training distribution.
Every snapshot is also evaluated alone on the evaluation goals, which shows how often a
goal's outcome flips from one update to the next and by how much it misses (each
episode's closest hold, `pcljax.evaluate`). The JSON keeps every number; `--figures`
draws the closest holds per goal over the snapshots.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pcljax.config_files import resolve
from pcljax.evaluate import eval_goal_set
from pcljax.keys import scan_with_keys
from pcljax.loop import Program, drive
from pcljax.runs import run_keys, stack_hyperparameters
from pcljax.trainer import Trainer


def snapshots(program: Program, state, hp: dict, count: int):
    """The state after `count` more agent updates, the actor after each ([count] leading,
    after the run axis), and the in-loop training episodes meanwhile (ended, succeeded)."""
    trainer = program.trainer
    period = trainer.update_periods()[trainer.agent.name]
    actors, ended, succeeded = [], 0.0, 0.0
    for _ in range(count):
        state, summary = program.compiled(state, hp, period, False)(state, hp)
        actors.append(state.runs.agent.actor_params)
        episodes = np.asarray(summary["episodes"])
        ended += episodes
        succeeded += episodes * np.asarray(summary["train_success_rate"])
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves, axis=1), *actors)
    return state, stacked, ended, succeeded


def episodes(trainer: Trainer, actors, exploration, goals: jax.Array, key: jax.Array,
             offset: int, moving: bool, exploring: bool):
    """One run's episodes on `goals` [N, G] from start states drawn with `key` (the same
    key gives the same starts for every mode): the actor is snapshot `offset` throughout
    (frozen) or the snapshot `offset + t // period` at env step t (moving). Returns
    success [N], closest hold [N] and the step of success (0: none) [N]."""
    env, agent = trainer.env, trainer.agent
    period = trainer.update_periods()[agent.name] * trainer.config.num_envs
    reset_key, act_key = jax.random.split(key)
    n = goals.shape[0]
    state = jax.vmap(env.reset_with_goal)(jax.random.split(reset_key, n), goals)

    def step(carry, t, key):
        state, finished, window, closest, success_step = carry
        index = offset + (t // period if moving else 0)
        params = jax.tree.map(lambda leaf: leaf[index], actors)
        x = jnp.concatenate([state.obs, state.info["goal"]], axis=-1)
        action = (agent.explore(params, x, exploration, key) if exploring
                  else agent.deterministic_action(params, x))
        state = jax.vmap(env.step)(state, action)
        window = jnp.concatenate([window[:, 1:], env.goal_distance(
            env.achieved_goal(state.obs), state.info["goal"])[:, None]], axis=1)
        closest = jnp.where(finished, closest, jnp.minimum(closest, window.max(axis=1)))
        success_step = jnp.where(~finished & (state.info["success"] > 0), t + 1, success_step)
        finished = finished | (state.done > 0)
        return (state, finished, window, closest, success_step), None

    carry = (state, jnp.zeros(n, bool), jnp.full((n, env.success_hold), jnp.inf),
             jnp.full(n, jnp.inf), jnp.zeros(n, jnp.int32))
    (_, _, _, closest, success_step), _ = scan_with_keys(
        step, carry, jnp.arange(env.episode_length), act_key)
    return (success_step > 0).astype(jnp.float32), closest, success_step


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=None, help="config file or packaged name")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--steps", type=int, default=120_000,
                        help="env steps trained before the first snapshot")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--snapshots", type=int, default=125,
                        help="agent updates kept after --steps (each its actor)")
    parser.add_argument("--offsets", type=int, default=4,
                        help="starting snapshots of the moving policy's episodes")
    parser.add_argument("--training-goals", type=int, default=400,
                        help="goals drawn from the training distribution")
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--figures", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.out.exists():
        parser.error(f"{args.out} exists")

    config = resolve(args.config, args.overrides, steps=args.steps, seeds=args.seeds)
    trainer = Trainer(config)
    env = trainer.env
    program = Program(trainer)
    hp = stack_hyperparameters(config)
    state = program.init(run_keys(config), hp)
    start = time.perf_counter()
    state, hp, step = drive(program, state, hp, trainer.chunk_sizes(), 0)
    state, actors, ended, succeeded = snapshots(program, state, hp, args.snapshots)
    train_seconds = time.perf_counter() - start

    K = config.runs
    key = jax.random.key(20261219)
    goal_key, eval_key, train_key, act_key = jax.random.split(key, 4)
    eval_goals = jnp.asarray(eval_goal_set(env))
    training_goals = jax.vmap(env.sample_goal)(jax.random.split(goal_key, args.training_goals))
    exploration = trainer.frozen_exploration(state.runs.exploration, 1)  # [K, 1, ...]
    span = env.episode_length // (trainer.update_periods()[trainer.agent.name]
                                  * config.num_envs) + 1
    last_offset = args.snapshots - span
    if last_offset < 0:
        parser.error(f"--snapshots must be at least {span} (one episode of updates)")
    offsets = np.linspace(0, last_offset, args.offsets).astype(int).tolist()

    def run_modes(goals, start_key, moving, exploring, offset):
        def one(actors, exploration, key):
            return episodes(trainer, actors, exploration, goals, key, offset, moving,
                            exploring)
        keys = jax.random.split(start_key, K)  # per run; the same for every mode
        noise = jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, (K, goals.shape[0],
                                                                  *leaf.shape[2:])),
                             exploration)
        return jax.device_get(jax.jit(jax.vmap(one))(actors, noise, keys))

    modes = {}
    for goals_name, goals, start_key in (("evaluation", eval_goals, eval_key),
                                         ("training", training_goals, train_key)):
        for moving in (False, True):
            for exploring in (False, True):
                name = (f"{goals_name} goals, {'moving' if moving else 'frozen'}, "
                        f"{'exploring' if exploring else 'deterministic'}")
                results = [run_modes(goals, start_key, moving, exploring, offset)
                           for offset in offsets]
                success = np.stack([r[0] for r in results], axis=1).astype(float)
                closest = np.stack([r[1] for r in results], axis=1).astype(float)
                steps_taken = np.stack([r[2] for r in results], axis=1)
                modes[name] = {
                    "success": success.mean(axis=(1, 2)).round(4).tolist(),
                    "closest_over_tolerance_median": np.median(
                        closest / env.success_tolerance, axis=(1, 2)).round(3).tolist(),
                    "success_step_mean": [float(np.round(s[s > 0].mean(), 1)) if (s > 0).any()
                                          else None for s in steps_taken.reshape(K, -1)],
                }

    # every snapshot alone on the evaluation goals (deterministic): flips and misses
    def per_snapshot(actors, key):
        def one(offset):
            return episodes(trainer, actors, None, eval_goals, key, offset, False, False)[:2]
        return jax.lax.map(one, jnp.arange(args.snapshots))

    success, closest = (np.asarray(a, float) for a in jax.device_get(jax.jit(jax.vmap(
        per_snapshot))(actors, jax.random.split(eval_key, K))))  # [K, U, N]
    goals_flat = np.asarray(eval_goals)[:, 0]
    per_goal_success = success.reshape(K, args.snapshots, -1, env.eval_attempts).mean(axis=3)
    flips = np.abs(np.diff(per_goal_success, axis=1)).mean(axis=1)  # [K, goals]
    coverage = success.mean(axis=2)  # [K, U]
    report = {
        "command": " ".join(["python -m benchmarks.eval_gap",
                             *(sys.argv[1:] if argv is None else argv)]),
        "machine": f"{platform.machine()} {jax.devices()[0].device_kind}",
        "jax": jax.__version__,
        "config": {"steps": args.steps, "seeds": args.seeds, "snapshots": args.snapshots,
                   "offsets": offsets, "training_goals": args.training_goals,
                   "overrides": args.overrides, "tolerance": env.success_tolerance,
                   "success_hold": env.success_hold},
        "train_seconds": round(train_seconds, 1),
        "in_loop_training_success": (succeeded / np.maximum(ended, 1)).round(4).tolist(),
        "in_loop_training_episodes": ended.tolist(),
        "modes": modes,
        "per_snapshot": {
            "coverage_mean": coverage.mean(axis=1).round(4).tolist(),
            "coverage_min": coverage.min(axis=1).round(4).tolist(),
            "coverage_max": coverage.max(axis=1).round(4).tolist(),
            "mean_abs_change_between_updates": np.abs(np.diff(coverage, axis=1)).mean(
                axis=1).round(4).tolist(),
            "goals": goals_flat[::env.eval_attempts].round(3).tolist(),
            "goal_success_rate": per_goal_success.mean(axis=1).round(3).tolist(),
            "goal_flip_rate": flips.round(3).tolist(),
            "goal_closest_over_tolerance_median": np.median(
                closest.reshape(K, args.snapshots, -1, env.eval_attempts)
                / env.success_tolerance, axis=(1, 3)).round(3).tolist(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: report[k] for k in ("in_loop_training_success", "modes")}, indent=1))
    if args.figures is not None:
        from pcljax.plots import plot_closest_holds

        args.figures.mkdir(parents=True, exist_ok=True)
        for path in plot_closest_holds(
                closest.reshape(K, args.snapshots, -1, env.eval_attempts).min(axis=3),
                np.arange(args.snapshots), goals_flat[::env.eval_attempts],
                env.success_tolerance, args.figures / "closest-holds",
                f"{config.env}: closest hold per evaluation goal after each of "
                f"{args.snapshots} updates from env step {step}"):
            print(path)


if __name__ == "__main__":
    main()
