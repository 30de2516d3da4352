"""Checkpoints of a run folder: the full training state at an env step under
`checkpoints/<env step>/` (orbax, the newest two kept), restored into the structure of
a template; the newest that restores is found past corrupt ones and past a writer
rotating them away.

A write the file system refuses (full, read-only, permission) raises `io.WriteError`
naming the folder and the OS error, with no partial checkpoint left behind and the
previous one intact.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import os
import re
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pcljax.io import CHECKPOINT_DIR, RunDirError, WriteError, package_version

#: checkpoints kept: the newest and the one before it
CHECKPOINTS_KEPT = 2
#: what orbax names a checkpoint folder while it is being written
PARTIAL_CHECKPOINT = ".orbax-checkpoint-tmp"
#: how long the reads and writes still in flight after a failed one are waited for
PARTIAL_SETTLE_SECONDS = 0.5


def _is_key(leaf: Any) -> bool:
    """A typed PRNG key (array or abstract `ShapeDtypeStruct`)."""
    dtype = getattr(leaf, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _manager(path: Path):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        max_to_keep=CHECKPOINTS_KEPT, enable_async_checkpointing=False, create=True)
    return ocp.CheckpointManager((path / CHECKPOINT_DIR).absolute(), options=options)


@contextlib.contextmanager
def _orbax_quiet() -> Iterator[None]:
    """Orbax logs each failure of its writer threads with a traceback before raising it,
    the writes still in flight then report to the event loop it has closed (an
    unraisable `RuntimeError: Event loop is closed` each), and asyncio logs the failed
    write tasks it collects ("Task exception was never retrieved"); the caller reports
    the failure once, so all are held back meanwhile."""
    loggers = [logging.getLogger(name) for name in ("absl", "asyncio")]
    levels, hook = [logger.level for logger in loggers], sys.unraisablehook

    def unraisable(report) -> None:
        if not (isinstance(report.exc_value, RuntimeError)
                and str(report.exc_value) == "Event loop is closed"):
            hook(report)

    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)
        sys.unraisablehook = hook


def _os_reason(error: BaseException) -> str | None:
    """The OS error behind a failed orbax write, in the system's words (None if the
    failure was not the file system's): an OSError, or tensorstore's message with its
    `os_error_code`."""
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    code = re.search(r"os_error_code='?(\d+)", str(error))
    return os.strerror(int(code.group(1))) if code else None


def remove_partial_checkpoints(path: Path) -> list[str]:
    """Remove the checkpoint folders orbax had not finished writing (a kill or a full
    disk mid-write); return their names."""
    folder = path / CHECKPOINT_DIR
    partial = sorted(folder.glob(f"*{PARTIAL_CHECKPOINT}*")) if folder.is_dir() else []
    for tmp in partial:
        shutil.rmtree(tmp, ignore_errors=True)
    return [tmp.name for tmp in partial]


def _end_failed_io(partial_of: Path | None = None) -> None:
    """After a failed orbax read or write, inside `_orbax_quiet`: wait while the reads
    and writes still in flight end (removing the partial checkpoints of run folder
    `partial_of`, which the writes may create again), then collect their tasks, whose
    collection asyncio logs. The failure's traceback holds those tasks: call this once
    it is gone (outside its `except` block, the error not kept)."""
    deadline = time.monotonic() + PARTIAL_SETTLE_SECONDS
    while time.monotonic() < deadline:
        if partial_of is not None:
            remove_partial_checkpoints(partial_of)
        time.sleep(0.05)
    gc.collect()


def save_checkpoint(path: Path, state: Any, step: int) -> None:
    """Write the full training state at env step `step` under `path/checkpoints/<step>`.

    Stored as the flat list of leaves (typed PRNG keys as their raw data), so any
    pytree — brax/MJX states included — restores into a template of its structure.
    orbax writes into a temporary folder and renames it when complete, so a kill
    mid-write leaves the previous checkpoint as the newest valid one; a write the file
    system refuses (full, read-only, permission) removes that folder and raises
    WriteError naming the folder and the OS error.
    """
    import orbax.checkpoint as ocp

    leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(state)]
    leaves = [np.asarray(x) for x in jax.device_get(leaves)]
    # orbax stores no zero-size arrays (MJX data has some); their shapes are in the meta
    tree = {str(i): x for i, x in enumerate(leaves) if x.size}
    with _orbax_quiet():
        try:
            with _manager(path) as manager:
                manager.save(step, args=ocp.args.Composite(
                    state=ocp.args.StandardSave(tree),
                    meta=ocp.args.JsonSave({"step": step, "pcljax": package_version(),
                                            "shapes": [list(x.shape) for x in leaves]})),
                    force=True)
            return
        except Exception as error:
            reason = _os_reason(error)
            if reason is None:  # not the file system's: shown whole, no partial kept
                remove_partial_checkpoints(path)
                raise
        _end_failed_io(partial_of=path)
    raise WriteError(f"cannot write checkpoint {step} in {path / CHECKPOINT_DIR}: "
                     f"{reason}")


def latest_checkpoint(path: Path) -> int | None:
    """The env step of the newest complete checkpoint, or None."""
    if not (path / CHECKPOINT_DIR).is_dir():
        return None
    with _manager(path) as manager:
        return manager.latest_step()


def load_checkpoint(path: Path, template: Any, step: int | None = None) -> tuple[Any, int]:
    """(state, env step) of the newest (or the given) checkpoint, restored into the
    structure of `template`; raises RunDirError when it is missing, unreadable or of
    another configuration."""
    import orbax.checkpoint as ocp

    step = latest_checkpoint(path) if step is None else step
    if step is None:
        raise RunDirError(f"{path} has no checkpoint")
    leaves, treedef = jax.tree.flatten(template)
    raw = [jax.eval_shape(jax.random.key_data, t) if _is_key(t) else t for t in leaves]
    target = {str(i): jax.ShapeDtypeStruct(np.shape(t), t.dtype) for i, t in enumerate(raw)
              if math.prod(np.shape(t))}
    mismatch = RunDirError(f"checkpoint {step} in {path} does not match this configuration")
    unreadable = None  # the name of the error a damaged checkpoint raised
    with _orbax_quiet():
        try:
            with _manager(path) as manager:
                meta = manager.restore(step, args=ocp.args.Composite(
                    meta=ocp.args.JsonRestore())).meta
                if meta.get("shapes") != [list(np.shape(t)) for t in raw]:
                    raise mismatch
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(target))).state
        except RunDirError:
            raise
        except Exception as error:  # orbax/tensorstore raise many kinds on damaged files
            unreadable = type(error).__name__
        if unreadable is not None:
            _end_failed_io()
            raise RunDirError(f"checkpoint {step} in {path} is unreadable or corrupt "
                              f"({unreadable})")
    arrays = [restored[str(i)] if str(i) in target else np.zeros(np.shape(t), t.dtype)
              for i, t in enumerate(raw)]
    if any(np.shape(a) != np.shape(t) for a, t in zip(arrays, raw, strict=True)):
        raise mismatch
    arrays = [jax.random.wrap_key_data(a) if _is_key(t) else a
              for t, a in zip(leaves, arrays, strict=True)]
    return jax.tree.unflatten(treedef, arrays), step


def checkpoint_steps(path: Path) -> list[int]:
    """The env steps of the complete checkpoints of run folder `path`, newest first."""
    if not (path / CHECKPOINT_DIR).is_dir():
        return []
    with _manager(path) as manager:
        return sorted(manager.all_steps(), reverse=True)


#: how often a reader lists the checkpoints again when a writer rotates away those it chose
ROTATION_RETRIES = 3


def load_newest_checkpoint(path: Path, template: Any, at_most: int | None = None
                           ) -> tuple[Any, int, list[tuple[int, str]]]:
    """(state, env step, skipped) of the newest checkpoint that restores, of those at
    env step `at_most` or before where there are any; `skipped` lists (step, why) of
    the newer ones that did not. A checkpoint that a running writer rotates away
    meanwhile is no fault: the checkpoints are listed again. Raises the newest one's
    RunDirError when none restores."""
    for _ in range(ROTATION_RETRIES):
        steps = checkpoint_steps(path)
        if not steps:
            raise RunDirError(f"{path} has no checkpoint")
        steps = [s for s in steps if at_most is None or s <= at_most] or steps
        skipped: list[tuple[int, str]] = []
        rotated = False
        for step in steps:
            try:
                state, step = load_checkpoint(path, template, step)
            except RunDirError as error:
                if (path / CHECKPOINT_DIR / str(step)).is_dir():
                    skipped.append((step, str(error)))
                else:
                    rotated = True
                continue
            return state, step, skipped
        if not rotated:
            break
    if not skipped:
        raise RunDirError(f"the checkpoints of {path} were rotated away while they were "
                          f"read, {ROTATION_RETRIES} times: try again")
    raise RunDirError(skipped[0][1] + (f" (and the {len(steps) - 1} older one(s) too)"
                                        if len(steps) > 1 else ""))


def set_aside(path: Path, step: int, why: str = "corrupt") -> Path:
    """Rename checkpoint `step` out of orbax's sight (`<step>.<why>`), so that a resumed
    run can write that step again and the files are kept for a look."""
    folder = path / CHECKPOINT_DIR
    target = folder / f"{step}.{why}"
    count = 1
    while target.exists():
        count += 1
        target = folder / f"{step}.{why}-{count}"
    os.rename(folder / str(step), target)
    return target
