"""The paper's experiments, and the curricula the field compares PCL against (MEGA and
VDS): train each packaged experiment config under three settings and report coverage
beside the paper's numbers.

    python -m benchmarks.experiments run --out experiments            # all, 150k steps
    python -m benchmarks.experiments run --out experiments --only dc_motor-pcl \\
        --settings defaults --seeds 5
    python -m benchmarks.experiments report experiments --figures docs/figures

`report` prints per setting: final coverage per seed; over seeds, the mean and IQM with
95% stratified-bootstrap intervals of the final coverage and of the mean coverage over
all evaluations, the best 3 of N seeds, the first step each seed reached 0.5, P(experiment
> the uniform curriculum of its task) and P(PCL > each other curriculum of its task);
per task, its experiments ranked by mean coverage with the intervals that exclude 0.5;
with `--window STEP`, the mean coverage over the evaluations from STEP on and P(X >
uniform) on it; and for PCL runs, how well the MDN's score told success from failure
(`pcljax.stats`; the `stats` extra).

Settings:
  paper     the packaged config as it is: the hyperparameters of exp_1 of the paper's
            appendix table (the first of its three best runs)
  defaults  only what defines the experiment (env, curriculum, strategy, adaptive
            quantiles, steps) taken from the packaged config; every hyperparameter at
            pcljax's default
  authors   the packaged `<name>-authors` config: the paper's exp_1 hyperparameters
            trained as the authors' public code trains them (their motor / maze wrapper,
            SB3 SAC with gSDE, no HER, their evaluator; README "The authors' setting")

The far-goal tasks (MEGA's point maze `toy_maze-*` and the MJX large maze `large_far-*`,
not in the paper) have no authors' setting; "paper" runs their packaged configs as they
are.

`report` pools OUT/<setting>/<name> with OUT/<setting>-<anything>/<name>: further seeds
of an experiment trained later (`run --first-seed`) count as its own.

`run` writes one run folder per (setting, experiment) under OUT/<setting>/<name>, plus
`experiment.json` there (wall time, machine). A complete folder is skipped and one with a
checkpoint is resumed, so an interrupted `run` continues where it stopped. Start one
process per experiment (`--only`) to run several side by side on a GPU.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pcljax.stats import CurveSummary, Estimate, first_reach

#: the paper's experiments in its order: (packaged config, group of the report)
EXPERIMENTS = {
    "dc_motor-uniform": "DC motor",
    "dc_motor-pcl": "DC motor",
    "bidirectional-uniform": "Bidirectional maze",
    "bidirectional-pcl": "Bidirectional maze",
    "square21-uniform": "21x21 maze",
    "square21-pcl": "21x21 maze",
    "square21-pcl-weighted": "21x21 maze",
    "square21-pcl-multiweighted": "21x21 maze",
    "square21-pcl-adaptive": "21x21 maze",
    "square21-pcl-weighted-adaptive": "21x21 maze",
    "square21-pcl-multiweighted-adaptive": "21x21 maze",
    # the curricula the field compares against (not in the paper)
    "dc_motor-mega": "DC motor",
    "dc_motor-vds": "DC motor",
    "square21-mega": "21x21 maze",
    "square21-vds": "21x21 maze",
    # MEGA's point maze, where the desired goals are far from the start (not in the
    # paper; no authors' setting: run it under "paper", the packaged config as it is)
    "toy_maze-uniform": "Toy maze",
    "toy_maze-box": "Toy maze",
    "toy_maze-pcl": "Toy maze",
    "toy_maze-pcl-mdn": "Toy maze",
    "toy_maze-pcl-uniform": "Toy maze",
    "toy_maze-mega": "Toy maze",
    "toy_maze-omega": "Toy maze",
    "toy_maze-vds": "Toy maze",
    # the same question on the MJX large maze: one start corner, the far corner desired
    "large_far-uniform": "Large far-goal maze",
    "large_far-mega": "Large far-goal maze",
    "large_far-pcl": "Large far-goal maze",
}
#: the tasks whose desired goals are far from the start (not in the paper)
FAR_GOAL_TASKS = ("toy_maze-", "large_far-")
#: the experiments with an authors' setting (a packaged `<name>-authors` config)
AUTHORS = tuple(name for name in EXPERIMENTS if not name.startswith(FAR_GOAL_TASKS))
SETTINGS = ("paper", "defaults", "authors")
#: fields a "defaults" experiment keeps from its packaged config (dotted names)
DEFINING = ("env", "env_options", "curriculum", "steps", "pcl.strategy",
            "pcl.adaptive_quantiles")
#: the paper's reported coverage at 150k steps, per experiment: its three best runs of
#: the tuning (exp_1..exp_3) where it lists them, else the single number it gives
PAPER = {
    "dc_motor-uniform": "reaches 0.9",
    "dc_motor-pcl": "0.9 on all three runs, non-zero before 90k",
    "bidirectional-uniform": "0.5 / 0.25 / 0.25",
    "bidirectional-pcl": "1.0 / 0.5 / 0.5",
    "square21-uniform": "0.188",
    "square21-pcl": "0.272",
    "square21-pcl-weighted": "0.154",
    "square21-pcl-multiweighted": "0.200",
    "square21-pcl-adaptive": "0.196",
    "square21-pcl-weighted-adaptive": "0.351",
    "square21-pcl-multiweighted-adaptive": "0.304",
    **{name: "not in the paper" for name in ("dc_motor-mega", "dc_motor-vds",
                                              "square21-mega", "square21-vds")},
    **{name: "not in the paper (MEGA's paper: MEGA and OMEGA far ahead of HER on the "
             "desired goals)" for name in EXPERIMENTS if name.startswith(FAR_GOAL_TASKS)},
}
#: env steps after which the stability table measures the evaluations' noise (the
#: DC motor's training success has levelled off by then under our defaults)
STABLE_AFTER = 80_000
#: the coverage whose first evaluated step the comparison of curricula reports
REACH_LEVEL = 0.5
#: the fewest seeds a side for the ranking to name a difference its interval supports:
#: with fewer, the percentile bootstrap's interval collapses onto chance orderings (2
#: seeds a side ranked all one way, 1 time in 3 between equals, give P = 1 [1, 1] or
#: 0 [0, 0]; at 5 a side, 1 time in 126)
VERDICT_SEEDS = 5
RECORD = "experiment.json"


def experiment_config(name: str, setting: str, seeds: int, steps: int | None = None,
                      first_seed: int = 0):
    """The TrainConfig of experiment `name` under `setting`, with `seeds` seeds from
    `first_seed` on (and `steps` env steps per run instead of the experiment's, if
    given)."""
    from pcljax.config_files import from_dict, load_file, validate
    from pcljax.traced import get

    if setting not in SETTINGS:
        raise ValueError(f"unknown setting {setting!r}; choose from {', '.join(SETTINGS)}")
    if setting == "authors" and name not in AUTHORS:
        raise ValueError(f"{name} has no authors' setting (not in the paper): run it "
                         "under --settings paper")
    data = load_file(f"{name}-authors" if setting == "authors" else name)
    if setting == "defaults":
        packaged, data = from_dict(data), {}
        for dotted in DEFINING:
            *sections, key = dotted.split(".")
            node = data
            for section in sections:
                node = node.setdefault(section, {})
            node[key] = get(packaged, dotted)
    data["seeds"], data["seed"] = seeds, first_seed
    if steps is not None:
        data["steps"] = steps
    return validate(from_dict(data))


def run_experiments(out: Path, names: list[str], settings: list[str], seeds: int,
                    steps: int | None, first_seed: int = 0) -> None:
    """Train each (setting, experiment) into OUT/<setting>/<name>, skipping complete
    folders and resuming ones with a checkpoint."""
    from benchmarks.measure import machine
    from pcljax import checkpoints, io, runner

    for setting in settings:
        for name in names:
            folder = out / setting / name
            config = experiment_config(name, setting, seeds, steps, first_seed)
            record_file = folder / RECORD
            previous = json.loads(record_file.read_text()) if record_file.exists() else {}
            t0 = time.perf_counter()
            if folder.exists() and checkpoints.latest_checkpoint(folder) is not None:
                records = io.read_metrics(folder)
                if runner.finished(io.open_run(folder, checkpoints=False), records):
                    print(f"{setting}/{name}: complete, skipped", flush=True)
                    continue
                records = runner.resume(folder, progress=False, tensorboard=False)
            else:
                # a folder without a checkpoint holds nothing a resume could use
                records = runner.run(config, folder, overwrite=True, progress=False,
                                     tensorboard=False)
            wall = time.perf_counter() - t0 + previous.get("wall_s", 0.0)
            summary = {"experiment": name, "setting": setting, "wall_s": wall,
                       "train_s": sum(r["chunk_seconds"] for r in records),
                       "machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M")}
            io.write_atomic(record_file, json.dumps(summary, indent=2) + "\n")
            final = np.round(records[-1]["coverage"], 3).tolist()
            print(f"{setting}/{name}: coverage {final} at env step {records[-1]['step']}, "
                  f"{wall:.0f} s", flush=True)
            if not runner.finished(config, records):  # stopped (SIGTERM, Ctrl-C)
                raise SystemExit(130)


def run_parallel(args: argparse.Namespace) -> None:
    """`run` with one child process per (setting, experiment), each logging to
    OUT/<setting>/<name>.log; fails if any child failed. A SIGTERM is passed on to
    every child, so each checkpoints after its current chunk and stops."""
    children = []

    def forward(signum: int, frame) -> None:
        for _, child in children:
            child.send_signal(signum)

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        for setting in args.settings:
            for name in args.only:
                command = [sys.executable, "-m", "benchmarks.experiments", "run", "--out",
                           str(args.out), "--only", name, "--settings", setting, "--seeds",
                           str(args.seeds), "--first-seed", str(args.first_seed),
                           *(["--steps", str(args.steps)] if args.steps else [])]
                log = args.out / setting / f"{name}.log"
                log.parent.mkdir(parents=True, exist_ok=True)
                with open(log, "w") as handle:
                    children.append((f"{setting}/{name}", subprocess.Popen(
                        command, stdout=handle, stderr=subprocess.STDOUT)))
        failed = [label for label, child in children if child.wait() != 0]
    finally:
        signal.signal(signal.SIGTERM, previous)
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)} (see their .log files)")


class Pooled(NamedTuple):
    """An experiment's seeds pooled over the run folders that trained them."""

    folders: list[Path]
    steps: np.ndarray  # [N], the evaluations every folder reached
    coverage: np.ndarray  # [N, seeds]
    seeds: list[int]
    #: success on the env's held-out goals [N, seeds] (None: a folder did not record it)
    heldout: np.ndarray | None = None
    #: in-loop training success [N, seeds]
    training: np.ndarray | None = None


def pool(folders: list[Path]) -> Pooled:
    """Pool run folders of one experiment that differ only in their seeds (further
    seeds trained later, in OUT/<setting>-<anything>/<name>), up to the evaluations all
    of them reached; refuses other differences and a seed trained twice."""
    import dataclasses

    from pcljax import io, plots
    from pcljax.config_files import from_dict

    def identity(folder):
        # through the config class, so a field added since a folder was written counts
        # as its default (the behaviour of the version that wrote it)
        config = dataclasses.asdict(from_dict(io.config_data(folder, io.folder_format(folder))))
        return {k: v for k, v in config.items() if k not in ("seed", "seeds")}

    curves, seeds, reference = [plots.coverage_curves(f) for f in folders], [], identity(
        folders[0])
    for folder in folders:
        if identity(folder) != reference:
            raise ValueError(f"{folder} and {folders[0]} differ in more than their seeds")
        seeds += [entry["seed"] for entry in io.read_runs(folder)]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a seed is trained twice in {', '.join(map(str, folders))}")
    length = min(len(steps) for steps, _ in curves)
    steps = curves[0][0][:length]
    if any(not np.array_equal(s[:length], steps) for s, _ in curves):
        raise ValueError(f"{', '.join(map(str, folders))} evaluate at different steps")

    def pooled(metric):
        if not plots.has_curve(folders, metric):
            return None
        parts = [plots.coverage_curves(f, metric)[1][:length] for f in folders]
        return np.concatenate(parts, axis=1) if all(len(p) == length for p in parts) else None

    return Pooled(folders, steps, np.concatenate([c[:length] for _, c in curves], axis=1),
                  seeds, pooled("heldout_success"), pooled("train_success_rate"))


def summarise(experiment: Pooled) -> dict:
    """One report row of an experiment: final coverage per seed and its statistics, each
    seed's best evaluation, the first step each seed reached 0.9, wall time and device."""
    steps, coverage = experiment.steps, experiment.coverage
    final = coverage[-1]
    records = [json.loads((f / RECORD).read_text()) for f in experiment.folders
               if (f / RECORD).exists()]
    devices = dict.fromkeys(r.get("machine", {}).get("device") for r in records)
    return {"final": final.round(3).tolist(), "mean": float(final.mean()),
            "best": coverage.max(axis=0).round(3).tolist(),
            "std": float(final.std()), "steps": int(steps[-1]),
            "reach_0.9": first_reach(steps, coverage, 0.9),
            "wall_s": sum(r["wall_s"] for r in records) if records else None,
            "device": ", ".join(d for d in devices if d) or None}


def is_uniform(name: str) -> bool:
    """Whether experiment `name` is its task's uniform baseline (`<task>-uniform`; not
    `toy_maze-pcl-uniform`, PCL with uniform selection)."""
    return name.split("-", 1)[1] == "uniform"


def uniform_of(name: str) -> str:
    """The uniform-curriculum experiment of `name`'s task group."""
    return next(n for n, group in EXPERIMENTS.items()
                if group == EXPERIMENTS[name] and is_uniform(n))


def common_span(*experiments: Pooled) -> tuple[int, list[np.ndarray]]:
    """(last step, each experiment's coverage [N, seeds]) over the evaluations all of
    them reached."""
    length = min(len(e.steps) for e in experiments)
    return int(experiments[0].steps[length - 1]), [e.coverage[:length] for e in experiments]


def is_pcl(name: str) -> bool:
    """Whether experiment `name` trains the PCL curriculum."""
    return "-pcl" in name


class Comparisons:
    """The bootstrap estimates a report shows, each computed once however many tables
    show it: per experiment its `stats.CurveSummary`, per ordered pair P(X > Y) on final
    coverage and on mean coverage; both over the first `length` evaluations (None: all
    the experiment reached, or both of the pair did)."""

    def __init__(self, experiments: dict[str, Pooled], reps: int):
        #: bootstrap resamples per interval
        self.experiments, self.reps, self.done = experiments, reps, {}

    def summary(self, name: str, length: int | None = None) -> CurveSummary:
        """The `stats.CurveSummary` of `name`'s first `length` evaluations."""
        from pcljax import stats

        experiment = self.experiments[name]
        length = length or len(experiment.steps)
        if (name, length) not in self.done:
            self.done[name, length] = stats.curve_summary(
                experiment.steps[:length], experiment.coverage[:length], REACH_LEVEL,
                self.reps)
        return self.done[name, length]

    def __call__(self, name: str, other: str,
                 length: int | None = None) -> tuple[int, Estimate, Estimate]:
        """(up to step, P(name > other) on final coverage, on mean coverage)."""
        from pcljax import stats

        _, (x, y) = common_span(self.experiments[name], self.experiments[other])
        length = length or len(x)
        if (name, other, length) not in self.done:
            self.done[name, other, length] = (int(self.experiments[name].steps[length - 1]),
                                              *stats.improvement(x[:length], y[:length],
                                                                 self.reps))
        return self.done[name, other, length]

    def row(self, name: str, other: str) -> str:
        """A markdown row of P(`name` > `other`)."""
        step, final, area = self(name, other)
        return f"| {EXPERIMENTS[name]} | {name} | {other} | {step // 1000}k | {final} | {area} |"


def statistics_tables(experiments: dict[str, Pooled], reps: int) -> list[str]:
    """Markdown: per experiment, final coverage over seeds with 95% intervals and best 3
    of N, the mean coverage over all evaluations (the area under the curve: who learns
    earlier) likewise, and the first step each seed reached `REACH_LEVEL`; then, on both
    final and mean coverage, P(experiment > its task's uniform curriculum) and, for each
    other curriculum X of a task with PCL experiments, P(PCL > X); then each task's
    `ranking`."""
    from pcljax import stats

    lines = ["| task | experiment | seeds | steps | mean [95% CI] | IQM [95% CI] | best 3 of N "
             f"| paper | mean coverage over evaluations: mean [95% CI] | its IQM [95% CI] "
             f"| first step >= {REACH_LEVEL} per seed (median) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    compare = Comparisons(experiments, reps)
    for name, experiment in experiments.items():
        summary = compare.summary(name)
        best = stats.best_of(experiment.coverage[-1])
        reach = " / ".join("-" if s is None else f"{s // 1000}k" for s in summary.reach)
        lines.append(
            f"| {EXPERIMENTS[name]} | {name} | {experiment.coverage.shape[1]} | "
            f"{int(experiment.steps[-1]) // 1000}k | {summary.final_mean} | "
            f"{summary.final_iqm} | "
            f"{' / '.join(f'{c:.2f}' for c in best)} (mean {best.mean():.3f}) | "
            f"{PAPER[name]} | {summary.area_mean} | {summary.area_iqm} | {reach} "
            f"({median_step(summary)}) |")
    pairs = [(name, uniform_of(name)) for name in experiments
             if not is_uniform(name) and uniform_of(name) in experiments]
    if pairs:
        lines += ["", "| task | experiment | vs | up to step | P(experiment > uniform) "
                  "[95% CI]: final coverage | mean coverage over all evaluations |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [compare.row(name, baseline) for name, baseline in pairs]
    rivals = [(pcl, other) for pcl in experiments if is_pcl(pcl) for other in experiments
              if EXPERIMENTS[other] == EXPERIMENTS[pcl] and not is_pcl(other)
              and not is_uniform(other)]
    if rivals:
        lines += ["", "| task | PCL experiment | vs | up to step | P(PCL > other curriculum) "
                  "[95% CI]: final coverage | mean coverage over all evaluations |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [compare.row(pcl, other) for pcl, other in rivals]
    for group in dict.fromkeys(EXPERIMENTS[name] for name in experiments):
        task = [name for name in experiments if EXPERIMENTS[name] == group]
        if len(task) >= 2:
            lines += ["", *ranking(task, compare)]
    return lines


def stability_table(experiments: dict[str, Pooled], reps: int,
                    after: int = STABLE_AFTER) -> list[str]:
    """Markdown: how far each experiment's evaluations can be trusted
    (`benchmarks.stability`): the mean over seeds, with its 95% interval, of the mean
    |change| of coverage between consecutive evaluations after `after`, best minus
    final, final coverage, in-loop training success after `after`, and the held-out
    goals' final success and mean after `after` where recorded."""
    from benchmarks.stability import run_numbers
    from pcljax import stats

    rows = {name: run_numbers(e.steps, e.coverage, e.heldout, e.training, after)
            for name, e in experiments.items()
            if e.training is not None and (e.steps > after).sum() >= 2}
    if not rows:
        return []
    names = list(dict.fromkeys(n for numbers in rows.values() for n in numbers))
    lines = [f"Stability after {after // 1000}k env steps (mean over seeds [95% CI]):", "",
             "| experiment | seeds | " + " | ".join(names) + " |",
             "| --- | --- |" + " --- |" * len(names)]
    for name, numbers in rows.items():
        cells = [str(stats.aggregate(numbers[n], "mean", reps)) if n in numbers else "-"
                 for n in names]
        lines.append(f"| {name} | {experiments[name].coverage.shape[1]} | "
                     + " | ".join(cells) + " |")
    return lines


def window_table(experiments: dict[str, Pooled], start: int, reps: int) -> list[str]:
    """Markdown: each experiment's mean coverage over its evaluations from env step
    `start` on (the window a comparison was registered on), per seed and over seeds with
    its 95% interval; then P(X > its task's uniform curriculum) on it, over the
    evaluations from `start` that both reached."""
    from pcljax import stats

    since = f"{start / 1000:g}k"
    lines = [f"Mean coverage over the evaluations from {since} env steps on:", "",
             "| task | experiment | evaluations | up to step | per seed | mean [95% CI] |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, experiment in experiments.items():
        inside = experiment.steps >= start
        if not inside.any():
            lines.append(f"| {EXPERIMENTS[name]} | {name} | 0 | - | not reached | - |")
            continue
        means = experiment.coverage[inside].mean(axis=0)
        lines.append(f"| {EXPERIMENTS[name]} | {name} | {int(inside.sum())} | "
                     f"{int(experiment.steps[-1]) // 1000}k | "
                     f"{' / '.join(f'{m:.3f}' for m in means)} | "
                     f"{stats.aggregate(means, 'mean', reps)} |")
    rows = []
    for name in experiments:
        if is_uniform(name) or uniform_of(name) not in experiments:
            continue
        baseline = uniform_of(name)
        step, (x, y) = common_span(experiments[name], experiments[baseline])
        inside = experiments[name].steps[:len(x)] >= start
        estimate = (stats.probability_of_improvement(x[inside].mean(axis=0),
                                                     y[inside].mean(axis=0), reps)
                    if inside.any() else "not reached")
        rows.append(f"| {EXPERIMENTS[name]} | {name} | {baseline} | {int(inside.sum())} | "
                    f"{step // 1000}k | {estimate} |")
    if rows:
        lines += ["", "| task | experiment | vs | evaluations | up to step | P(experiment > "
                  f"uniform) [95% CI] on the mean coverage from {since} |",
                  "| --- | --- | --- | --- | --- | --- |", *rows]
    else:
        lines += ["", "No P(X > uniform): no experiment here has its task's uniform "
                  "curriculum beside it with 2 or more seeds."]
    return lines


def median_step(summary: CurveSummary) -> str:
    """The median first step at the summary's level, as `50k` or `never`."""
    median = summary.median_reach
    return "never" if np.isinf(median) else f"{int(median) // 1000}k"


def ranking(task: list[str], compare: Comparisons) -> list[str]:
    """Markdown: one task's experiments ranked by the point estimate of their mean
    coverage over the evaluations all of them reached, with the final coverage, the
    median first step at `REACH_LEVEL`, P(X > uniform) and P(each PCL experiment > X);
    then, plainly, which of those comparisons' 95% intervals exclude 0.5."""
    step, curves = common_span(*(compare.experiments[name] for name in task))
    length = len(curves[0])
    summaries = {name: compare.summary(name, length) for name in task}
    order = sorted(task, key=lambda name: -summaries[name].area_mean.value)
    uniform = uniform_of(task[0])
    # (the other side of each column's comparison, whether the row's experiment is X)
    columns = [(uniform, True, "X > uniform")] if uniform in task else []
    columns += [(pcl, False, f"{pcl} > X") for pcl in task if is_pcl(pcl)]
    lines = [f"{EXPERIMENTS[task[0]]}, ranked by the point estimate of the mean coverage "
             f"over the evaluations up to {step // 1000}k (the order alone is no finding):",
             "", "| rank | experiment | mean coverage over evaluations [95% CI] | final "
             f"coverage [95% CI] | first step >= {REACH_LEVEL}, median | "
             + " | ".join(f"P({label}): mean coverage / final" for *_, label in columns) + " |",
             "| --- " * (5 + len(columns)) + "|"]
    tested, supported, too_few = set(), [], set()
    for rank, name in enumerate(order, 1):
        cells = []
        for other, row_is_x, _ in columns:
            if other == name:
                cells.append("-")
                continue
            x, y = (name, other) if row_is_x else (other, name)
            _, final, area = compare(x, y, length)
            cells.append(f"{area} / {final}")
            few = min(compare.experiments[n].coverage.shape[1] for n in (x, y)) < VERDICT_SEEDS
            for measure, estimate in (("mean coverage", area), ("final coverage", final)):
                if {(x, y, measure), (y, x, measure)} & tested:
                    continue
                tested.add((x, y, measure))
                if few:
                    too_few.add(frozenset((x, y)))
                elif not estimate.low <= 0.5 <= estimate.high:
                    supported.append(f"P({x} > {y}) on {measure} {estimate}")
        summary = summaries[name]
        lines.append(f"| {rank} | {name} | {summary.area_mean} | {summary.final_mean} | "
                     f"{median_step(summary)} | " + " | ".join(cells) + " |")
    skipped = (f" ({2 * len(too_few)} of them not judged: fewer than {VERDICT_SEEDS} seeds "
               "a side)") if too_few else ""
    return lines + ["", f"Of these {len(tested)} comparisons{skipped}, the intervals that "
                    "exclude 0.5 (at 95% each, about one in twenty does by chance): "
                    + ("; ".join(supported) if supported else "none") + "."]


def signal_table(experiments: dict[str, Pooled]) -> list[str]:
    """Markdown: how well PCL's score told success from failure (`stats.signal_report`)."""
    from pcljax import stats

    reports = {name: stats.signal_report([runs for folder in experiment.folders
                                          for runs in stats.goal_outcomes(folder)])
               for name, experiment in experiments.items() if is_pcl(name)}
    reports = {name: r for name, r in reports.items() if r["episodes"]}
    if not reports:
        return []
    bins = next(iter(reports.values()))["by_quantile"]
    lines = ["| experiment | scored episodes | success rate | AUC of score, mean over seeds "
             "[95% CI] | AUC of quantile | Spearman (pooled) | success by quantile: "
             + " / ".join(f"{b['low']:.1f}-{b['high']:.1f}" for b in bins)
             + " | AUC by third of training |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def rate(row):
        return "-" if not row["episodes"] else f"{row['success_rate']:.2f} ({row['episodes']})"

    for name, r in reports.items():
        aucs = [f"{r[key]} ({r[key + '_runs']} seeds)" if r[key] is not None else "-"
                for key in ("auc_score", "auc_quantile")]
        stages = " / ".join(f"{s['auc_score']:.2f}" for s in r["stages"])
        lines.append(f"| {name} | {r['episodes']} | {r['success_rate']:.3f} | {aucs[0]} | "
                     f"{aucs[1]} | {r['rank_correlation']:.3f} | "
                     f"{' / '.join(rate(b) for b in r['by_quantile'])} | {stages} |")
    return lines


def experiments_of(out: Path, setting: str) -> dict[str, Pooled]:
    """The experiments trained under `setting` in `out`: OUT/<setting>/<name>, pooled
    with OUT/<setting>-<anything>/<name> (further seeds of it)."""
    parents = sorted(p for p in out.iterdir() if p.is_dir()
                     and (p.name == setting or p.name.startswith(f"{setting}-")))
    found = {}
    for name in EXPERIMENTS:
        folders = [p / name for p in parents if (p / name / "metrics.jsonl").exists()]
        if folders:
            found[name] = pool(folders)
    return found


def report(out: Path, figures: Path | None, intervals: bool = True,
           reps: int | None = None, window: int | None = None) -> str:
    """Markdown tables (one set per setting) of the experiments under `out`, beside the
    paper's numbers: per seed, then (`intervals`, the stats extra) over seeds with 95%
    intervals, P(improvement), the mean coverage from env step `window` on
    (`window_table`; None: none) and PCL's difficulty signal; coverage figures per task
    group into `figures` (with `intervals`, IQM curves with bands too); `reps`
    bootstrap resamples per interval (None: `stats.REPS`)."""
    from pcljax import plots, stats

    lines = []
    for setting in SETTINGS:
        experiments = experiments_of(out, setting)
        if not experiments:
            continue
        lines += [f"### Setting: {setting}", "",
                  "| task | experiment | paper | ours: final coverage per seed | mean +- sd "
                  "| best evaluation per seed | first step >= 0.9 per seed | steps | wall s "
                  "| device |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, experiment in experiments.items():
            row = summarise(experiment)
            reach = " / ".join("-" if s is None else f"{s // 1000}k" for s in row["reach_0.9"])
            wall = "" if row["wall_s"] is None else f"{row['wall_s']:.0f}"
            lines.append(
                f"| {EXPERIMENTS[name]} | {name} | {PAPER[name]} | "
                f"{' / '.join(f'{c:.2f}' for c in row['final'])} | {row['mean']:.3f} +- "
                f"{row['std']:.3f} | {' / '.join(f'{c:.2f}' for c in row['best'])} | "
                f"{reach} | {row['steps'] // 1000}k | {wall} | "
                f"{row['device'] or ''} |")
        lines.append("")
        several = {n: e for n, e in experiments.items() if len(e.seeds) >= 2}
        if intervals and several:
            lines += [*statistics_tables(several, reps or stats.REPS), ""]
            if window is not None:
                lines += [*window_table(several, window, reps or stats.REPS), ""]
            stability = stability_table(several, reps or stats.REPS)
            if stability:
                lines += [*stability, ""]
            signal = signal_table(several)
            if signal:
                lines += ["PCL's difficulty signal (each scored episode's goal score and "
                          "its quantile among the candidates, against the episode's "
                          "outcome):", "", *signal, ""]
        if figures is not None:
            for group in dict.fromkeys(EXPERIMENTS.values()):
                names = [n for n in experiments if EXPERIMENTS[n] == group]
                if not names:
                    continue
                target = figures / f"{setting}-{group.lower().replace(' ', '-')}"
                target.mkdir(parents=True, exist_ok=True)
                plots.plot_coverage([f for n in names for f in experiments[n].folders],
                                    target, per_seed=False)
                if intervals and all(n in several for n in names):
                    plots.plot_interval_curves(
                        [(n, experiments[n].steps, experiments[n].coverage) for n in names],
                        target)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser("run", help="train the experiments")
    train.add_argument("--out", type=Path, required=True, help="folder of the run folders")
    train.add_argument("--only", nargs="+", choices=list(EXPERIMENTS),
                       default=list(EXPERIMENTS), help="experiments (default: all)")
    train.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    train.add_argument("--seeds", type=int, default=3, help="seeds per experiment")
    train.add_argument("--first-seed", type=int, default=0,
                       help="seed of the first run (further seeds of an experiment go "
                       "into OUT/<setting>-<anything>/, which `report` pools)")
    train.add_argument("--steps", type=int, help="env steps per run (default: 150k, the "
                       "paper's)")
    train.add_argument("--parallel", action="store_true", help="one process per experiment, "
                       "all side by side (a GPU's small-batch work leaves it mostly idle)")
    show = commands.add_parser("report", help="markdown tables and figures")
    show.add_argument("folder", type=Path, help="the --out folder of `run`")
    show.add_argument("--figures", type=Path, help="folder for the coverage figures")
    show.add_argument("--no-intervals", dest="intervals", action="store_false",
                      help="per-seed tables only (no rliable statistics)")
    show.add_argument("--window", type=int, metavar="STEP",
                      help="also the mean coverage over the evaluations from env step STEP "
                      "on, and P(X > uniform) on it (a registered window)")
    args = parser.parse_args()
    if args.command == "report" and args.window is not None:
        if args.window < 0:
            show.error(f"--window must be an env step >= 0, got {args.window}")
        if not args.intervals:
            show.error("--window is a table of intervals: drop --no-intervals")
    if args.command == "run" and args.parallel:
        run_parallel(args)
    elif args.command == "run":
        run_experiments(args.out, args.only, args.settings, args.seeds, args.steps,
                        args.first_seed)
    else:
        from pcljax.io import RunDirError

        try:
            print(report(args.folder, args.figures, args.intervals, window=args.window))
        except RunDirError as error:  # a malformed metrics line, named with its file
            parser.exit(2, f"experiments report: error: {error}\n")


if __name__ == "__main__":
    main()
