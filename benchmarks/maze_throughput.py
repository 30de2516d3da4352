"""Env steps per second of the MJX point mazes, one env and vmapped, vs native MuJoCo.

    python -m benchmarks.maze_throughput            # all mazes, batches 1, 16, 256
    python -m benchmarks.maze_throughput --quick    # three mazes, shorter runs

A step is one `PointMaze.step` (physics, velocity clip, goal check, reward and flags)
with uniform random actions in [-1, 1], inside one jitted `lax.scan`, vmapped over the
batch. The first call of each compiled function is timed separately as the compile
time and excluded from the throughput; the best of a few timed calls is reported.
"Native" steps the same MJCF with `mujoco.mj_step` from a Python loop, one env, with
the same velocity clip. Prints a markdown table and the machine it ran on.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import mujoco
import numpy as np

from benchmarks.measure import cpu_name
from envs.maze_layouts import LAYOUTS
from envs.point_maze import VELOCITY_LIMIT, PointMaze

QUICK_MAZES = ("u", "bidirectional", "square21")


def mjx_throughput(env: PointMaze, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(steps/s, compile seconds) of `batch` vmapped envs stepped `steps` times."""

    def run(states, key):
        def body(states, key):
            actions = jax.random.uniform(key, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(states, actions), None

        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    run = jax.jit(run)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    key = jax.random.key(1)
    start = time.perf_counter()
    jax.block_until_ready(run(states, key))
    compile_s = time.perf_counter() - start
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(states, key))
        best = min(best, time.perf_counter() - start)
    return batch * steps / best, compile_s


def native_throughput(env: PointMaze, steps: int, repeats: int) -> float:
    """steps/s of one env stepped with mujoco.mj_step from a Python loop."""
    model = env.mj_model
    data = mujoco.MjData(model)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_size))
    best = np.inf
    for _ in range(repeats):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = env.reset_centres[0]
        start = time.perf_counter()
        for action in actions:
            data.ctrl[:] = action
            mujoco.mj_step(model, data)
            np.clip(data.qvel, -VELOCITY_LIMIT, VELOCITY_LIMIT, out=data.qvel)
        best = min(best, time.perf_counter() - start)
    return steps / best


def machine_info() -> str:
    """One line: CPU, cores, OS and library versions."""
    cpu = cpu_name()
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
        f"python {platform.python_version()}, jax {jax.__version__} "
        f"({jax.devices()[0].platform}), mujoco {mujoco.__version__}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="three mazes, shorter runs")
    parser.add_argument("--mazes", help="comma-separated maze names (default: all)")
    parser.add_argument("--batches", default="1,16,256", help="comma-separated batch sizes")
    args = parser.parse_args()
    default = QUICK_MAZES if args.quick else tuple(LAYOUTS)
    mazes = args.mazes.split(",") if args.mazes else list(default)
    batches = [int(b) for b in args.batches.split(",")]
    repeats = 1 if args.quick else 2
    # the same number of env steps per timed call at every batch size
    env_steps = 8000 if args.quick else 32000

    def steps_for(batch: int) -> int:
        return max(env_steps // batch, 100)

    print(f"Machine: {machine_info()}\n")
    header = ["maze", "walls"] + [f"MJX x{b} (steps/s)" for b in batches]
    header += ["native mj_step (steps/s)", "MJX compile (s)"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name in mazes:
        env = PointMaze(name)
        rates, compile_s = [], 0.0
        for batch in batches:
            rate, seconds = mjx_throughput(env, batch, steps_for(batch), repeats)
            rates.append(f"{rate:,.0f}")
            compile_s += seconds
        native = native_throughput(env, env_steps, repeats)
        row = [name, str(len(env.cells.walls)), *rates, f"{native:,.0f}", f"{compile_s:.1f}"]
        print("| " + " | ".join(row) + " |", flush=True)
    print(f"\nMJX compile: total over the {len(batches)} batch sizes of a maze.")


if __name__ == "__main__":
    main()
