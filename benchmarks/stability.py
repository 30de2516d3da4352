"""How far a learner's evaluations can be trusted: per group of runs (a run folder, or
each `--vary` variant of one), the numbers a comparison of curricula needs to be stable,
each the mean over the group's seeds with its 95% stratified-bootstrap interval.

    python -m benchmarks.stability RUN [RUN ...] [--after 80000] [--markdown]
        [--compare [--baseline LABEL]]

    change      mean |coverage difference| between consecutive evaluations after --after
    best-final  each run's best evaluation minus its final one
    final       final coverage
    held-out    final success on the env's held-out goals (`GoalEnv.heldout_goals`), and
                its mean over the evaluations after --after (where recorded)
    training    in-loop training success after --after

`--compare` adds, for every other group, P(group > the baseline group) of each number
(the probability that a run of one scores above a run of the other, ties counting half)
with its 95% interval; for change and best-final lower is better, so there P > 0.5
means worse. The baseline is the group whose label contains `--baseline LABEL`
(default: the first group).

Defaults and options are chosen on the held-out columns only; coverage is reported.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pcljax import io, plots, stats


def run_numbers(steps: np.ndarray, coverage: np.ndarray, heldout: np.ndarray | None,
                training: np.ndarray, after: int) -> dict[str, np.ndarray]:
    """Per run, the module docstring's numbers from curves [evaluations, runs]."""
    late = steps > after
    if late.sum() < 2:
        raise ValueError(f"fewer than 2 evaluations after step {after}")
    numbers = {
        "change": np.abs(np.diff(coverage[late], axis=0)).mean(axis=0),
        "best-final": coverage.max(axis=0) - coverage[-1],
        "final": coverage[-1],
        "training": training[late].mean(axis=0),
    }
    if heldout is not None:
        numbers["held-out final"] = heldout[-1]
        numbers["held-out late mean"] = heldout[late].mean(axis=0)
    return numbers


def groups(run: Path) -> list[tuple[str, dict[str, np.ndarray]]]:
    """(label, {curve: [evaluations, seeds]}) for each variant of a run folder."""
    curves = {metric: plots.coverage_groups(run, metric)
              for metric in ("coverage", "heldout_success", "train_success_rate")
              if plots.has_curve([run], metric)}
    steps = plots.coverage_curves(run)[0]
    return [(label, {"steps": steps, **{m: g[i][2] for m, g in curves.items()}})
            for i, (label, _, _) in enumerate(curves["coverage"])]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, nargs="+")
    parser.add_argument("--after", type=int, default=80_000)
    parser.add_argument("--reps", type=int, default=stats.REPS)
    parser.add_argument("--markdown", action="store_true")
    parser.add_argument("--compare", action="store_true",
                        help="P(group > the baseline group) of each number")
    parser.add_argument("--baseline", default="", metavar="LABEL",
                        help="the baseline of --compare: the group whose label contains "
                             "LABEL (default: the first)")
    args = parser.parse_args(argv)
    labelled = []
    for run in args.runs:
        io.open_run(run, checkpoints=False)
        labelled += groups(run)
    baseline = 0
    if args.compare and args.baseline:
        matching = [i for i, (label, _) in enumerate(labelled) if args.baseline in label]
        if len(matching) != 1:
            parser.error(f"--baseline {args.baseline!r} matches {len(matching)} groups; "
                         "give a part of exactly one label")
        baseline = matching[0]
    rows, per_run = [], []
    for label, curves in labelled:
        numbers = run_numbers(curves["steps"], curves["coverage"],
                              curves.get("heldout_success"), curves["train_success_rate"],
                              args.after)
        seeds = curves["coverage"].shape[1]
        per_run.append((label, numbers))
        rows.append((label, seeds, {
            name: stats.aggregate(values, "mean", args.reps) if seeds >= 2 else
            stats.Estimate(float(values[0]), np.nan, np.nan)
            for name, values in numbers.items()}))
    names = list(dict.fromkeys(name for _, _, row in rows for name in row))
    if args.markdown:
        print("| runs | seeds | " + " | ".join(names) + " |")
        print("| --- | --- |" + " --- |" * len(names))
        for label, seeds, row in rows:
            print(f"| {label} | {seeds} | "
                  + " | ".join(str(row[n]) if n in row else "-" for n in names) + " |")
    else:
        for label, seeds, row in rows:
            print(f"{label} ({seeds} seeds)")
            for name, estimate in row.items():
                print(f"  {name:<20} {estimate}")
    if args.compare:
        per_run.insert(0, per_run.pop(baseline))
        print_comparisons(per_run, args.reps)


def print_comparisons(per_run: list[tuple[str, dict[str, np.ndarray]]], reps: int) -> None:
    """P(group > the first group) of each number both have, as a markdown table."""
    (first, base), *others = per_run
    print(f"\n| P(runs > {first}) | " + " | ".join(base) + " |")
    print("| --- |" + " --- |" * len(base))
    for label, numbers in others:
        print(f"| {label} | " + " | ".join(
            str(stats.probability_of_improvement(numbers[n], base[n], reps))
            if n in numbers and min(len(numbers[n]), len(base[n])) >= 2 else "-"
            for n in base) + " |")


if __name__ == "__main__":
    main()
