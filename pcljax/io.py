"""Host-side run folders: resolved config, metrics log, checkpoints.

A run folder is never silently overwritten: `prepare_run_dir` refuses an existing
non-empty folder unless asked to replace it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from pcljax.config import TrainConfig, to_dict

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_FILE = "checkpoint.msgpack"
#: one entry per run: its index, seed and values of the varied hyperparameters
RUNS_FILE = "runs.json"


class RunDirError(ValueError):
    """A run folder that cannot be used as asked."""


def prepare_run_dir(path: str | Path, overwrite: bool = False) -> Path:
    """Check that `path` may receive a new run (call before writing anything)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunDirError(f"run folder {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise RunDirError(f"run folder {path} is not empty (pass --overwrite to replace it)")
    return path


def create_run_dir(path: Path, config: TrainConfig, overwrite: bool = False,
                   runs: list[dict] | None = None) -> None:
    """Create the folder (emptying it if `overwrite`), write the resolved config and
    the table of runs."""
    if overwrite and path.is_dir():
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_FILE).write_text(json.dumps(to_dict(config), indent=2) + "\n")
    if runs is not None:
        (path / RUNS_FILE).write_text(json.dumps(runs, indent=2) + "\n")


def read_runs(path: str | Path) -> list[dict] | None:
    """The table of runs of a run folder (None for a folder written without one)."""
    file = Path(path) / RUNS_FILE
    return json.loads(file.read_text()) if file.exists() else None


def to_jsonable(value: Any) -> Any:
    """Arrays to (nested) lists of Python floats; NaN becomes None."""
    array = np.asarray(value)
    if array.dtype == bool:
        return array.tolist()
    array = array.astype(float)
    return np.where(np.isfinite(array), array, None).tolist() if array.ndim else (
        float(array) if np.isfinite(array) else None)


def append_metrics(path: Path, record: dict) -> None:
    with open(path / METRICS_FILE, "a") as f:
        f.write(json.dumps(record) + "\n")


def read_metrics(path: str | Path) -> list[dict]:
    with open(Path(path) / METRICS_FILE) as f:
        return [json.loads(line) for line in f if line.strip()]


def _is_key(leaf: Any) -> bool:
    return isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def save_checkpoint(path: Path, state: Any) -> None:
    """Write the full training state (atomically: temp file, then rename).

    Stored as the flat list of leaves (typed PRNG keys as their raw data), so any
    pytree — brax/MJX states included — round-trips into a template of its structure.
    """
    leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(state)]
    payload = {"leaves": {str(i): np.asarray(x) for i, x in enumerate(jax.device_get(leaves))}}
    tmp = path / (CHECKPOINT_FILE + ".tmp")
    tmp.write_bytes(flax.serialization.msgpack_serialize(payload))
    tmp.replace(path / CHECKPOINT_FILE)


def load_checkpoint(path: Path, template: Any) -> Any:
    """Restore a state saved by `save_checkpoint` into the structure of `template`."""
    payload = flax.serialization.msgpack_restore((path / CHECKPOINT_FILE).read_bytes())
    leaves, treedef = jax.tree.flatten(template)
    restored = [payload["leaves"].get(str(i)) for i in range(len(leaves))]
    shapes = [np.shape(jax.random.key_data(t) if _is_key(t) else t) for t in leaves]
    if len(payload["leaves"]) != len(leaves) or any(
            r is None or r.shape != shape for r, shape in zip(restored, shapes, strict=True)):
        raise RunDirError(f"checkpoint in {path} does not match this configuration")
    restored = [jax.random.wrap_key_data(r) if _is_key(t) else r
                for t, r in zip(leaves, restored, strict=True)]
    return jax.tree.unflatten(treedef, restored)
