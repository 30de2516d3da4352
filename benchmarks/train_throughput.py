"""Env steps/s of the full training loop on this machine (compile excluded), and the
cost of one PCL goal proposal and one MDN update.

    python benchmarks/train_throughput.py            # DC motor, default + paper-like
    python benchmarks/train_throughput.py --quick    # fewer steps per measurement
    python benchmarks/train_throughput.py --env point_maze/square21 --configs default

Every row of a table is measured in the same process, so ratios between rows compare
like with like. Nothing else should run on the machine meanwhile.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp

from pcljax.config import resolve
from pcljax.trainer import make_train, stack_hyperparameters

PAPER_LIKE = ["sac.hidden=[400, 600, 600]", "sac.batch_size=900", "sac.train_every=14"]
CONFIGS = {"default": [], "paper-like": PAPER_LIKE}


def loop_throughput(env: str, curriculum: str, overrides: list[str], seeds: int,
                    steps: int) -> dict:
    """Aggregate env steps/s of `steps` loop steps per run after a warm-up chunk."""
    config = resolve(env=env, curriculum=curriculum, seeds=seeds, steps=2 * steps, overrides=[
        *overrides, f"eval_every={steps}", "sac.warmup_steps=0", "pcl.warmup_episodes=0"])
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    keys = jax.vmap(jax.random.key)(jnp.arange(seeds))
    t0 = time.perf_counter()
    chunk = jax.jit(trainer.chunk, static_argnums=2, donate_argnums=0)
    state = jax.jit(trainer.init)(keys, hp)
    compiled = chunk.lower(state, hp, steps).compile()
    compile_s = time.perf_counter() - t0
    state, m = compiled(state, hp)  # first chunk: replay fills, learning starts
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    state, m = compiled(state, hp)
    jax.block_until_ready(m)
    seconds = time.perf_counter() - t0
    return {"steps_per_s": seeds * steps / seconds, "compile_s": compile_s}


def proposal_and_mdn_cost(env: str, overrides: list[str], repeats: int = 50) -> dict:
    """Milliseconds per goal proposal (M = 1000) and per MDN update, one run."""
    config = resolve(env=env, curriculum="pcl", seeds=1,
                     overrides=[*overrides, "pcl.num_samples=1000"])
    trainer = make_train(config)
    hp = jax.tree.map(lambda v: v[0], stack_hyperparameters(config))
    run = jax.tree.map(lambda a: a[0], trainer.init(jax.random.split(jax.random.key(0), 1),
                                                   stack_hyperparameters(config)).runs)
    policy = trainer.policy(run.sac.actor_params)
    cur = trainer.curriculum
    s0 = run.env_state.obs[0]
    propose = jax.jit(lambda state, key: cur.propose(state, key, s0, policy, hp)[1])
    learn = jax.jit(lambda state, key: cur.learn(state, key, run.replay, hp)[0])
    timings = {}
    for name, fn in (("proposal_ms", propose), ("mdn_update_ms", learn)):
        jax.block_until_ready(fn(run.curriculum, jax.random.key(1)))
        t0 = time.perf_counter()
        for i in range(repeats):
            out = fn(run.curriculum, jax.random.key(i))
        jax.block_until_ready(out)
        timings[name] = 1e3 * (time.perf_counter() - t0) / repeats
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps per measurement")
    parser.add_argument("--env", default="dc_motor")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--curricula", nargs="+", default=["uniform", "pcl"],
                        choices=["uniform", "pcl"])
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}; env {args.env}\n")
    print("| config | curriculum | seeds | env steps/s (all seeds) | per seed | compile s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in args.configs:
        overrides = CONFIGS[name]
        steps = (1400 if args.quick else 5600) if name == "paper-like" else (
            2000 if args.quick else 8000)
        for curriculum in args.curricula:
            for seeds in args.seeds:
                r = loop_throughput(args.env, curriculum, overrides, seeds, steps)
                print(f"| {name} | {curriculum} | {seeds} | {r['steps_per_s']:.0f} | "
                      f"{r['steps_per_s'] / seeds:.0f} | {r['compile_s']:.1f} |", flush=True)
    print("\n| config | goal proposal (M = 1000) ms | MDN update ms |")
    print("| --- | --- | --- |")
    for name in args.configs:
        t = proposal_and_mdn_cost(args.env, CONFIGS[name])
        print(f"| {name} | {t['proposal_ms']:.2f} | {t['mdn_update_ms']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
