"""The benchmark suite: one entry point, a JSON result file and markdown tables.

    python -m benchmarks.run                      # everything (about 40 min on 2 cores)
    python -m benchmarks.run --quick              # shorter measurements
    python -m benchmarks.run --sections peak components --configs paper
    python -m benchmarks.run --host-devices 2     # split run batches over 2 CPU devices

Sections:
  peak        float32 matmul GFLOP/s of this machine: the roofline's ceiling
  components  agent update (--agent; SAC by default), acting step, and each curriculum's
              goal proposal and model update (PCL's MDN, MEGA's KDE refit, VDS's Q
              ensemble; also MEGA's OMEGA estimate, `mega_omega`): time, FLOPs (XLA
              cost analysis) and achieved GFLOP/s as a fraction of the peak
  loop        env steps/s of the training loop (--curricula: uniform, PCL, MEGA and VDS;
              DC motor, the 21x21 maze and the toy maze), compile apart, 1 run and
              vmapped batches of runs, a batch whose runs differ in traced
              hyperparameters, and the loop's FLOP lower bound; `--variants` times
              option sets beside each plain row ("vs plain": their ratio to it)
  baselines   SB3 and sbx SAC (when installed: pip install -e .[baselines]) on the same
              tasks and SAC settings, against ours (uniform and PCL), as ratios
  peers       brax's SAC (a dependency) and rejax's (pip install -e .[peers]), the JAX-native
              SACs, on the DC motor at the same SAC settings, 1 and 16 seeds, against ours

Every ratio compares rows measured in this same process. Run nothing else meanwhile.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

SECTIONS = ("peak", "components", "loop", "baselines", "peers")
#: replay capacity of each peer: brax at ours (10^6); rejax at its own default, since its
#: sampling cost grows with capacity (a Gumbel top-k over every slot per update)
PEER_CAPACITY = {"brax": 1_000_000, "rejax": 131_072}
#: env steps (all runs together) timed per loop and per baseline measurement with
#: --quick; four times as many without
LOOP_STEPS = {"small": 3000, "medium": 1500, "paper": 700}
BASELINE_STEPS = {"small": 1000, "medium": 500, "paper": 700}
BASELINE_TASKS = ("dc_motor", "PointMaze_UMaze-v3")
#: the spread of traced hyperparameters in the "hp batch" rows (run r takes value r mod n;
#: "agent." names the agent's section)
HP_SPREAD = {"agent.learning_rate": [3e-4, 1e-3, 3e-3], "agent.tau": [0.005, 0.01],
             "pcl.q_lower": [0.1, 0.2, 0.3], "pcl.q_upper": [0.8, 0.9],
             "pcl.mdn.learning_rate": [3e-4, 1e-3]}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a quarter of the steps")
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument("--envs", nargs="+",
                        default=["dc_motor", "point_maze/square21", "toy_maze"])
    parser.add_argument("--configs", nargs="+", default=["medium", "paper"],
                        choices=list(LOOP_STEPS), help="agent settings of the loop section")
    parser.add_argument("--agent", default="sac",
                        help="the agent of the components and loop sections (the baselines "
                             "and peers are SAC's and time ours with SAC)")
    parser.add_argument("--curricula", nargs="+", default=["uniform", "pcl", "mega", "vds"],
                        help="curricula of the loop section (each has its components row)")
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 4, 16],
                        help="batch sizes (vmapped seeds) of the loop section")
    parser.add_argument("--desynchronise", action="store_true",
                        help="loop rows of several runs also once with episodes ending at "
                        "different steps (as success makes them), where goal proposals "
                        "are no longer batched by a shared time limit")
    parser.add_argument("--repeats", type=int, default=1,
                        help="chunks timed one after another per loop row (the median is "
                        "reported; this machine's run-to-run noise is about 10%%)")
    parser.add_argument("--variants", nargs="+", default=[], metavar="NAME=VALUE[,...]",
                        help="option sets (comma-separated overrides), each timed beside "
                        "every plain loop row, e.g. sac.actor_ema_rate=0.01 "
                        "sac.critic_layer_norm=true,sac.actor_layer_norm=true")
    parser.add_argument("--hp-batch", type=int, default=4,
                        help="runs of the batch with differing hyperparameters (0: none)")
    parser.add_argument("--baseline-configs", nargs="+", default=["small", "medium", "paper"],
                        choices=list(LOOP_STEPS))
    parser.add_argument("--peer-seeds", type=int, nargs="+", default=[1, 16],
                        help="seed counts of the peers section")
    parser.add_argument("--brax-sequential-seeds", action="store_true",
                        help="also time brax at several seeds (its train() cannot be "
                        "vmapped: the seeds run one after another, each compiling anew)")
    parser.add_argument("--host-devices", type=int, default=1,
                        help="CPU devices to split run batches over (XLA host devices)")
    parser.add_argument("--out", type=Path, help="result file (default "
                        "benchmarks/results/<platform>-<date>.json)")
    return parser.parse_args()


def table(rows: list[dict], columns: dict[str, str]) -> str:
    """A markdown table of `rows` with `columns` {key: header}; floats shown short."""
    def cell(value):
        if isinstance(value, float):
            return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"
        if isinstance(value, list):
            return ", ".join(map(str, value))
        return "" if value is None else str(value)

    lines = ["| " + " | ".join(columns.values()) + " |",
             "| " + " | ".join("---" for _ in columns) + " |"]
    lines += ["| " + " | ".join(cell(r.get(k)) for k in columns) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    args = parse_args()
    if args.agent != "sac" and {"baselines", "peers"} & set(args.sections):
        raise SystemExit("--agent other than sac times only the components and loop "
                         "sections: the baselines and peers are SAC against SAC")
    if args.host_devices > 1:  # must precede the first jax import
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_"
                                   f"platform_device_count={args.host_devices}")
    import jax

    from benchmarks import measure

    scale = 0.25 if args.quick else 1.0
    device = jax.devices()[0]
    machine = {**measure.machine(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "quick": args.quick, "date": time.strftime("%Y-%m-%d %H:%M")}
    out = args.out or Path("benchmarks/results") / (
        f"{device.platform}-{time.strftime('%Y%m%d-%H%M%S')}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": machine}

    def save() -> None:
        out.write_text(json.dumps(result, indent=2) + "\n")

    print(f"machine: {json.dumps(machine)}\n", flush=True)
    peak = measure.matmul_peak()
    result["peak"] = peak
    print(f"float32 matmul peak: {peak['matmul_peak_gflops']:.0f} GFLOP/s\n", flush=True)

    components: dict[tuple[str, str], list] = {}

    def costs(env: str, config: str) -> list:
        if (env, config) not in components:
            components[env, config] = measure.component_costs(
                env, config, peak["matmul_peak_gflops"], agent=args.agent,
                curricula=tuple(c for c in args.curricula if c != "uniform"))
        return components[env, config]

    if "components" in args.sections:
        rows = [row for env in args.envs for config in args.configs
                for row in costs(env, config)]
        result["components"] = rows
        save()
        print(table(rows, {"env": "env", "config": "config", "component": "component",
                           "ms": "ms", "per_s": "per s", "gflop": "GFLOP",
                           "gflops": "GFLOP/s", "peak_fraction": "of peak"}) + "\n",
              flush=True)

    loop_rows: list[dict] = []

    def measured_row(env: str, config: str, curriculum: str, runs: int) -> dict | None:
        """The plain row (same hyperparameters, episodes as they fall) already measured."""
        return next((r for r in loop_rows if (
            r["env"], r["config"], r["curriculum"], r["runs"], r["hp_batch"], r["extra"],
            r["desynchronised"]) == (env, config, curriculum, runs, False, [], False)), None)

    def one_run_row(env: str, config: str, curriculum: str) -> dict | None:
        """The plain single-run row already measured for this env/config/curriculum."""
        return measured_row(env, config, curriculum, 1)

    def loop(env: str, config: str, curriculum: str, runs: int, spread: bool = False,
             extra: tuple[str, ...] = (), desynchronise: bool = False,
             plain: dict | None = None):
        hp_batch = (lambda c: spread_hyperparameters(c, runs)) if spread else None
        row = measure.loop_throughput(env, curriculum, config, runs,
                                      int(LOOP_STEPS[config] * scale * 4), hp_batch, extra,
                                      desynchronise, args.agent, args.repeats)
        bound = measure.flops_per_env_step(costs(env, config), row)  # NaN if uncounted
        row["bound_steps_per_s"] = peak["matmul_peak_gflops"] * 1e9 / bound
        row["time_over_bound"] = row["bound_steps_per_s"] / row["steps_per_s"]
        single = one_run_row(env, config, curriculum)  # one run always updates vmapped
        row["vs_one_run"] = row["steps_per_s"] / single["steps_per_s"] if single else None
        row["vs_plain"] = row["steps_per_s"] / plain["steps_per_s"] if plain else None
        if not loop_rows:
            print(table([], LOOP_COLUMNS), flush=True)
        loop_rows.append(row)
        result["loop"] = loop_rows
        save()  # after every row, so an interrupted suite keeps what it measured
        print(table([row], LOOP_COLUMNS).splitlines()[-1], flush=True)
        return row

    if "loop" in args.sections:
        for env in args.envs:
            for config in args.configs:
                for curriculum in args.curricula:
                    for runs in args.runs:
                        plain = loop(env, config, curriculum, runs)
                        for variant in args.variants:
                            loop(env, config, curriculum, runs,
                                 extra=tuple(variant.split(",")), plain=plain)
                        if args.desynchronise and runs > 1:
                            loop(env, config, curriculum, runs, desynchronise=True)
                    if curriculum == "pcl" and args.hp_batch and env == args.envs[0]:
                        loop(env, config, curriculum, args.hp_batch, spread=True)
                    if (config == "paper" and curriculum == "uniform" and env == args.envs[0]
                            and jax.default_backend() == "cpu"):
                        # the alternative to this CPU's sequential updates, for the record
                        for runs in args.runs[1:]:
                            loop(env, config, curriculum, runs,
                                 extra=("run_updates=vmapped",))
        print(flush=True)

    if "baselines" in args.sections:
        from benchmarks import baselines

        have = baselines.available()
        rows = []
        for task in BASELINE_TASKS:
            ours_env = baselines.OUR_ENV[task]
            for config in args.baseline_configs:
                row = {"task": task, "config": config}
                for curriculum in ("uniform", "pcl"):
                    ours = (one_run_row(ours_env, config, curriculum)
                            or loop(ours_env, config, curriculum, 1))
                    row[f"ours_{curriculum}"] = ours["steps_per_s"]
                settings = measure.SAC_SETTINGS[config]
                for library in ("sb3", "sbx"):
                    if not have[library]:
                        continue
                    theirs = baselines.sac_throughput(
                        library, task, *settings, steps=int(BASELINE_STEPS[config] * scale * 4))
                    row[library] = theirs["steps_per_s"]
                    row[f"ours_over_{library}"] = row["ours_uniform"] / theirs["steps_per_s"]
                    row[f"pcl_over_{library}"] = row["ours_pcl"] / theirs["steps_per_s"]
                rows.append(row)
                result["baselines"] = rows
                save()
        print(flush=True)
        if not any(have.values()):
            print("baselines: neither stable-baselines3 nor sbx is installed "
                  "(pip install -e .[baselines])")
        print(table(rows, {"task": "task", "config": "config", "ours_uniform": "ours SAC",
                           "ours_pcl": "ours PCL", "sb3": "SB3", "sbx": "sbx",
                           "ours_over_sb3": "ours/SB3", "ours_over_sbx": "ours/sbx",
                           "pcl_over_sb3": "PCL/SB3", "pcl_over_sbx": "PCL/sbx"}), flush=True)
    if "peers" in args.sections:
        from benchmarks import peers

        have = peers.available()
        rows = []
        for config in args.baseline_configs:
            for seeds in args.peer_seeds:
                row = {"config": config, "seeds": seeds}
                for curriculum in ("uniform", "pcl"):
                    ours = (measured_row("dc_motor", config, curriculum, seeds)
                            or loop("dc_motor", config, curriculum, seeds))
                    row[f"ours_{curriculum}"] = ours["steps_per_s"]
                row["pcl_over_ours"] = row["ours_pcl"] / row["ours_uniform"]
                steps = int(LOOP_STEPS[config] * scale * 4)
                for library in peers.PEERS:
                    if not have[library] or (library == "brax" and seeds > 1
                                             and not args.brax_sequential_seeds):
                        continue
                    theirs = peers.sac_throughput(library, config, seeds, steps,
                                                  capacity=PEER_CAPACITY[library])
                    row[library] = theirs["steps_per_s"]
                    row[f"ours_over_{library}"] = row["ours_uniform"] / theirs["steps_per_s"]
                    row.setdefault("notes", {})[library] = theirs["notes"]
                rows.append(row)
                result["peers"] = rows
                save()
        print(table(rows, {"config": "config", "seeds": "seeds", "ours_uniform": "ours SAC",
                           "ours_pcl": "ours PCL", "brax": "brax SAC", "rejax": "rejax SAC",
                           "ours_over_brax": "ours/brax", "ours_over_rejax": "ours/rejax",
                           "pcl_over_ours": "PCL/ours SAC"}), flush=True)
        if not have["rejax"]:
            print("peers: rejax is not installed (pip install -e .[peers])")
    save()
    print(f"\nwrote {out}")


LOOP_COLUMNS = {"env": "env", "config": "config", "curriculum": "curriculum",
                "runs": "runs", "hp_batch": "varied hp", "desynchronised": "desync",
                "run_updates": "run updates", "extra": "options",
                "steps_per_s": "env steps/s",
                "per_run_steps_per_s": "per run", "vs_one_run": "vs 1 run",
                "vs_plain": "vs plain",
                "compile_s": "compile s", "bound_steps_per_s": "FLOP bound steps/s",
                "time_over_bound": "time / bound", "devices": "devices"}


def spread_hyperparameters(config, runs: int) -> dict:
    """Traced hyperparameters that differ per run (`HP_SPREAD`, run r taking value
    r mod n of each list), through the same `vary` path as `pcljax train --vary`."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from pcljax.traced import hyperparameters, variants

    per_run = []
    for r in range(runs):
        vary = {name.replace("agent.", f"{config.agent}.", 1): [values[r % len(values)]]
                for name, values in HP_SPREAD.items()}
        ((_, variant),) = variants(dataclasses.replace(config, vary=vary))
        per_run.append(hyperparameters(variant))
    return jax.tree.map(lambda *v: jnp.stack(v), *per_run)


if __name__ == "__main__":
    main()
