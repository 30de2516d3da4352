"""Chunk summaries: what one compiled chunk reports per run (reduced from its
per-iteration trace inside the program), and the JSON record the host writes of it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcljax import io
from pcljax.evaluate import Episodes

#: decimals of the closest holds in `metrics.jsonl` (tolerances are 1e-3 and above)
_CLOSEST_DIGITS = 6


def all_finite(tree: Any) -> jax.Array:
    """Per run (leading axis), whether every float in `tree` is finite."""
    leaves = jax.tree.leaves(tree)
    flags = [jnp.all(jnp.isfinite(leaf.reshape(leaf.shape[0], -1)), axis=1)
             for leaf in leaves if jnp.issubdtype(leaf.dtype, jnp.floating)]
    return jnp.all(jnp.stack(flags), axis=0) if flags else jnp.ones(leaves[0].shape[0], bool)


def summarise(trace: dict, evaluations: dict[str, Episodes], curriculum: str,
              runs: int) -> dict:
    """Per-run summaries of a chunk's trace and evaluations: arrays with leading axis K
    (`runs`). The trace has the episode records of every iteration ("episode",
    [I, K, E, ...]) and, per update group, every scheduled call's metrics (NaN where it
    did not run), env step and whether it ran ("calls"). Metrics are named
    "<group>/<metric>" (`sac/critic_loss`, `pcl/mdn_loss`), the diagnostics of the goals
    `curriculum` chose "<curriculum>/<name>" (`pcl/band_size`). `evaluations`: the
    coverage evaluation's episodes [K, N] under "coverage" (absent: not evaluated, NaN
    coverage) and the held-out goals' under "heldout" (their success rate
    "heldout_success")."""
    episode = trace["episode"]
    done = episode["done"].astype(jnp.float32)  # [I, K, E]
    episodes = jnp.sum(done, axis=(0, 2))
    evaluation = evaluations.get("coverage")
    summary = {
        "coverage": (jnp.full(runs, jnp.nan) if evaluation is None
                     else jnp.mean(evaluation.success, axis=-1)),
        "episodes": episodes,
        "train_success_rate": jnp.sum(done * episode["success"], axis=(0, 2))
        / jnp.maximum(episodes, 1),
        "train_return": jnp.sum(done * episode["return"], axis=(0, 2)) / jnp.maximum(episodes, 1),
    }
    # the env step of each loss's first non-finite value (0: none), per run
    summary["first_nonfinite"] = {}
    never = jnp.iinfo(jnp.int32).max
    for group, calls in trace["calls"].items():  # one entry per scheduled call
        for name, values in calls["metrics"].items():
            summary[f"{group}/{name}"] = jnp.nanmean(values, axis=0)
            bad = calls["ran"][:, None] & ~jnp.isfinite(values)  # [C, K]
            first = jnp.min(jnp.where(bad, calls["env_steps"][:, None], never), axis=0)
            summary["first_nonfinite"][f"{group} {name}"] = jnp.where(first == never, 0, first)
    for name, values in episode["curriculum"].items():
        counted = (done > 0) & jnp.isfinite(values)
        summary[f"{curriculum}/{name}"] = jnp.sum(jnp.where(counted, values, 0.0),
                                                  axis=(0, 2)) / jnp.sum(counted, axis=(0, 2))
    if "heldout" in evaluations:
        summary["heldout_success"] = jnp.mean(evaluations["heldout"].success, axis=-1)
    if evaluation is not None:  # per episode (goal-major), for the per-goal reports
        summary["evaluation"] = {"success": evaluation.success,
                                 "closest": evaluation.closest}
    # the goals of the episodes that ended, beside their success: [I, K, E, G] where done
    summary["chosen_goals"] = episode["goal"]
    summary["chosen_mask"] = episode["done"]
    # each finished episode's outcome beside the diagnostics its goal was chosen with
    summary["ended_goal"] = episode["ended_goal"]  # {name: [I, K, E]}, valid where done
    summary["ended_success"] = episode["success"]
    return summary


def _per_run(values: Any, mask: Any) -> list[np.ndarray]:
    """Per run k, the entries of `values` [I, K, E, ...] where `mask` [I, K, E] holds,
    iteration-major then env: the order of every per-episode list of a record."""
    values, mask = np.asarray(values), np.asarray(mask)
    return [values[:, k][mask[:, k]] for k in range(mask.shape[1])]


def chosen_goals(summary: dict) -> list[list]:
    """Per run, the goals of the episodes that ended during the chunk (each chosen at
    its episode's start), in the order of `chosen_success` (`goal_outcomes` keeps those
    of them whose goal a model chose, in the same order)."""
    return [goals.round(5).tolist()
            for goals in _per_run(summary["chosen_goals"], summary["chosen_mask"])]


def chosen_success(summary: dict) -> list[list[int]]:
    """Per run, whether the episode of each of its `chosen_goals` succeeded (1) or not
    (0), in their order: how far a curriculum's reached goals lie, for any curriculum."""
    return [success.astype(int).tolist()
            for success in _per_run(summary["ended_success"], summary["chosen_mask"])]


def goal_outcomes(summary: dict) -> list[list] | None:
    """Per run, [score, quantile, success] of every episode that ended in the chunk whose
    goal the curriculum's model chose (PCL after its warm-up; None for a curriculum
    without scores): the data of the difficulty-signal report."""
    ended = summary["ended_goal"]
    if "chosen_score" not in ended:
        return None
    score = np.asarray(ended["chosen_score"])  # [I, K, E]
    quantile = np.asarray(ended["chosen_quantile"])
    valid = np.asarray(summary["chosen_mask"]) & np.isfinite(score)
    return [np.stack([s.astype(float).round(7), q.astype(float).round(4),
                      ok.astype(float)], axis=1).tolist()
            for s, q, ok in zip(_per_run(score, valid), _per_run(quantile, valid),
                                _per_run(summary["ended_success"], valid), strict=True)]


def metrics_record(summary: dict, step: int, seconds: float, steps: int) -> dict:
    """The JSON record of one chunk's summaries (NaN as null, one value per run)."""
    record = {"step": step, "env_steps_per_s": steps / seconds, "chunk_seconds": seconds}
    for name, value in summary.items():
        if name in ("chosen_goals", "chosen_mask", "first_nonfinite", "ended_goal",
                    "ended_success", "evaluation"):
            continue
        record[name] = io.to_jsonable(value)
    if "evaluation" in summary:
        evaluation = summary["evaluation"]
        record["evaluation"] = {
            "success": np.asarray(evaluation["success"]).astype(int).tolist(),
            "closest": io.to_jsonable(np.asarray(evaluation["closest"]).astype(float)
                                      .round(_CLOSEST_DIGITS))}
    record["chosen_goals"] = chosen_goals(summary)
    record["chosen_success"] = chosen_success(summary)
    outcomes = goal_outcomes(summary)
    if outcomes is not None:
        record["goal_outcomes"] = outcomes
    return record


def divergence(summary: dict) -> str | None:
    """What became non-finite first in a chunk ("sac critic_loss at env step 1200 of
    run 0"), or None."""
    first = None
    for name, steps in summary["first_nonfinite"].items():
        for run, step in enumerate(np.atleast_1d(steps)):
            if step > 0 and (first is None or step < first[0]):
                first = (int(step), name, run)
    return None if first is None else f"{first[1]} at env step {first[0]} of run {first[2]}"


def scalars(record: dict) -> dict[str, float]:
    """A metrics record's scalars as TensorBoard and W&B show them: coverage and
    held-out success per run (`coverage/run<k>`, `heldout_success/run<k>`) and every
    other metric but the goal lists and per-goal evaluations as its mean over the finite
    values of its runs (`<metric>/mean` for per-run metrics); a metric with none in this
    chunk is left out."""
    out = {f"{name}/run{run}": value
           for name in ("coverage", "heldout_success") if name in record
           for run, value in enumerate(record[name]) if value is not None}
    for name, value in record.items():
        if name not in ("step", "chosen_goals", "chosen_success", "goal_outcomes",
                        "evaluation"):
            values = np.asarray(value if value is not None else np.nan, dtype=float)
            finite = values[np.isfinite(values)]
            if finite.size:
                out[name if values.ndim == 0 else f"{name}/mean"] = float(finite.mean())
    return out
