"""Host-side run folders: resolved config, metrics log, orbax checkpoints.

A run folder holds `config.json` (the resolved config), `runs.json` (seed and varied
values of each run), `pcljax.json` (the version that wrote it), `metrics.jsonl` (one
record per evaluation), `checkpoints/<env step>/` (orbax, the newest two kept) and
figures. It is never silently overwritten: `prepare_run_dir` refuses an existing
non-empty folder unless asked to replace it, and replaces only a pcljax run folder.
One process at a time writes a folder (`owned`: `pcljax.lock` holds the owner's pid).

Faults of the disk (full, read-only, permission, name too long) surface as `OSError`
naming the path (`WriteError` where orbax reports them in its own words), with no
partial checkpoint left behind and the previous one intact.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import json
import logging
import math
import os
import re
import shutil
import sys
import time
import warnings
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import jax
import numpy as np

from pcljax.config import ConfigError, TrainConfig
from pcljax.config_files import from_dict, to_dict, validate

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
#: one entry per run: its index, seed and values of the varied hyperparameters
RUNS_FILE = "runs.json"
#: the package version and folder format that wrote the run
VERSION_FILE = "pcljax.json"
#: layout of run folders and checkpoints; a folder of another format is refused
FOLDER_FORMAT = 7
#: earlier formats whose config and metrics this version still reads (plots, reports);
#: their checkpoints it cannot restore (format 5 added PCLState.model_changed, format 6
#: the learning rates inside the optimiser states, format 7 named metrics by update
#: group and counted sac.gsde_redraw_every in env steps per run)
METRICS_FORMATS = (4, 5, 6, FOLDER_FORMAT)
#: checkpoints kept: the newest and the one before it
CHECKPOINTS_KEPT = 2
#: what orbax names a checkpoint folder while it is being written
PARTIAL_CHECKPOINT = ".orbax-checkpoint-tmp"
#: how long a failed checkpoint write's leftovers are removed for (writes in flight end)
PARTIAL_SETTLE_SECONDS = 0.5
#: held (flock) by the process that writes the folder, with its pid inside
LOCK_FILE = "pcljax.lock"


def package_version() -> str:
    """The installed pcljax version ("unknown" from an uninstalled source tree)."""
    try:
        return version("pcljax")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "unknown"


class RunDirError(ValueError):
    """A run folder that cannot be used as asked."""


class WriteError(OSError):
    """A file or folder that could not be written; the message names it and the OS
    error (no space left on device, read-only file system, ...)."""


class TornMetricsWarning(UserWarning):
    """The metrics log ends in a record cut short (a kill or a full disk during its
    write); readers leave it out."""


def _named(error: OSError, path: Path) -> OSError:
    """`error` with `path` as its file name where the OS left it without one (a failed
    write or flush)."""
    return error if error.filename is not None else OSError(error.errno, error.strerror,
                                                             str(path))


def fault_message(error: OSError) -> str:
    """One line for an OS error: the path and the system's words for it."""
    if isinstance(error, WriteError) or error.strerror is None:
        return str(error)
    where = error.filename if error.filename is not None else "a file"
    also = f" -> {error.filename2}" if error.filename2 is not None else ""
    return f"{where}{also}: {error.strerror}"


def prepare_run_dir(path: str | Path, overwrite: bool = False) -> Path:
    """Check that `path` may receive a new run (call before writing anything):
    `overwrite` replaces only an empty folder or a pcljax run folder (one with
    `pcljax.json`), never a folder of other files, nor one another process writes."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise RunDirError(f"run folder {path} is a symbolic link to {os.readlink(path)}, "
                          "which does not exist")
    if path.exists() and not path.is_dir():
        raise RunDirError(f"run folder {path} exists and is not a folder")
    if (path / LOCK_FILE).exists():
        os.close(_lock(path / LOCK_FILE))  # refuses a folder another process writes
    return check_replaceable(path, overwrite)


def check_replaceable(path: Path, overwrite: bool) -> Path:
    """`prepare_run_dir`'s check of what the folder holds (by its owner, `owned`)."""
    if path.is_dir() and any(p.name != LOCK_FILE for p in path.iterdir()):
        if not overwrite:
            raise RunDirError(f"run folder {path} is not empty (pass --overwrite to replace "
                              "it)")
        if not (path / VERSION_FILE).is_file():
            raise RunDirError(f"{path} is not a pcljax run folder (no {VERSION_FILE}): "
                              "--overwrite replaces only run folders; choose another --out")
    return path


@contextlib.contextmanager
def owned(path: Path) -> Iterator[None]:
    """Hold run folder `path` (created if missing) for this process meanwhile: an flock
    on `path/pcljax.lock`, which holds this pid and is removed at the end. Raises
    RunDirError naming the owner while another process holds it; a lock left by a
    process that died is free, so it is taken over."""
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK_FILE
    fd = _lock(lock)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        with contextlib.suppress(OSError):
            lock.unlink()
        os.close(fd)


def _lock(lock: Path) -> int:
    """An open descriptor of `lock` holding its flock; RunDirError naming the pid the
    file holds while another process holds the flock."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunDirError(f"run folder {lock.parent} is in use by process {owner} "
                              f"({lock}); wait for it to end or stop it") from None
        with contextlib.suppress(FileNotFoundError):
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                return fd
        os.close(fd)  # the owner removed the file as we opened it: take the new one


def _empty(path: Path) -> None:
    """Remove what `path` holds (not the folder itself: it may be the working folder,
    or a symbolic link's target), but the lock of its owner."""
    for entry in path.iterdir():
        if entry.name == LOCK_FILE:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _sync_folder(path: Path) -> None:
    """Flush `path`'s entries (new and renamed files) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def create_run_dir(path: Path, config: TrainConfig, overwrite: bool = False,
                   runs: list[dict] | None = None) -> None:
    """Create the folder (emptying it if `overwrite`), write the resolved config, the
    table of runs and the version stamp."""
    if overwrite and path.is_dir():
        _empty(path)
    path.mkdir(parents=True, exist_ok=True)
    # the stamp first: a folder left by a fault right after it is still ours to replace
    stamp = {"pcljax": package_version(), "format": FOLDER_FORMAT}
    write_atomic(path / VERSION_FILE, json.dumps(stamp, indent=2) + "\n")
    write_atomic(path / CONFIG_FILE, json.dumps(to_dict(config), indent=2) + "\n")
    if runs is not None:
        write_atomic(path / RUNS_FILE, json.dumps(runs, indent=2) + "\n")
    (path / METRICS_FILE).touch()
    _sync_folder(path)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write `data` to a temporary file, then rename it over `path` (on failure the
    temporary file is removed and `path` left as it was)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _sync_folder(path.parent)
    except OSError as error:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise _named(error, tmp) from None


def check_writable(paths: list[Path]) -> None:
    """Raise the OSError that writing each of `paths` would meet (read-only file
    system, permission, name too long, missing folder), before the work that produces
    them; an existing file is opened for appending, so it is left unchanged."""
    for path in paths:
        if path.exists():
            open(path, "ab").close()
        else:
            open(path, "xb").close()
            path.unlink()


def open_run(path: str | Path, checkpoints: bool = True) -> TrainConfig:
    """The config of an existing run folder, after checking that this version of pcljax
    wrote it (`checkpoints=False`: that it reads its metrics, for what needs no
    checkpoint); raises RunDirError naming what is wrong."""
    path = Path(path)
    if not path.is_dir():
        raise RunDirError(f"{path} is not a folder")
    if not (path / CONFIG_FILE).is_file() or not (path / METRICS_FILE).is_file():
        raise RunDirError(f"{path} is not a run folder (no {CONFIG_FILE} or {METRICS_FILE})")
    try:
        stamp = json.loads((path / VERSION_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        raise RunDirError(f"{path} has no readable {VERSION_FILE}: written by another "
                          "version of pcljax") from None
    ours = package_version()
    formats = (FOLDER_FORMAT,) if checkpoints else METRICS_FORMATS
    if stamp.get("format") not in formats or stamp.get("pcljax") != ours:
        raise RunDirError(f"{path} was written by pcljax {stamp.get('pcljax')} (folder format "
                          f"{stamp.get('format')}); this is pcljax {ours} (format "
                          f"{FOLDER_FORMAT})")
    try:
        return validate(from_dict(config_data(path, stamp["format"])))
    except (json.JSONDecodeError, ConfigError) as error:
        raise RunDirError(f"{path / CONFIG_FILE} is not a valid config: {error}") from None


def folder_format(path: str | Path) -> int:
    """The folder format a run folder's stamp names (today's for an unstamped one)."""
    stamp = Path(path) / VERSION_FILE
    return json.loads(stamp.read_text()).get("format", FOLDER_FORMAT) if stamp.is_file() \
        else FOLDER_FORMAT


def config_data(path: str | Path, folder_format: int) -> dict:
    """The config of a run folder of `folder_format` as a dict of today's fields (before
    format 7, gSDE's redraw period counted steps of each env)."""
    data = json.loads((Path(path) / CONFIG_FILE).read_text())
    if folder_format < 7 and isinstance(data.get("sac"), dict) and \
            "gsde_resample_every" in data["sac"]:
        every = data["sac"].pop("gsde_resample_every")
        if every is not None:
            every *= data.get("num_envs", 1)
        data["sac"]["gsde_redraw_every"] = every
    return data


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
    """Append one record to the metrics log and flush it to disk; a write that fails
    (full disk) is cut back, so the log keeps only whole records."""
    with open(path / METRICS_FILE, "ab") as f:
        end = f.tell()
        try:
            f.write((json.dumps(record) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())
        except OSError as error:
            with contextlib.suppress(OSError):
                f.truncate(end)
            raise _named(error, path / METRICS_FILE) from None


def _record(line: bytes) -> dict | None:
    """The metrics record on one line, or None if it is not one."""
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and "step" in record else None


def read_metrics(path: str | Path) -> list[dict]:
    """The metric records of a run folder. A last line cut short (no newline: a kill or
    a full disk during its write) is left out with a `TornMetricsWarning`; any other
    line that is not a record, or a record whose step does not follow the one before,
    raises RunDirError naming the file and the line."""
    file = Path(path) / METRICS_FILE
    *lines, last = file.read_bytes().split(b"\n")
    records = []
    for number, line in enumerate(lines, 1):
        record = _record(line)
        if record is None:
            raise RunDirError(f"{file} line {number} is not a metrics record: "
                              f"{line[:60].decode(errors='replace')!r}")
        records.append(_in_order(record, records, file, number))
    if last:
        record = _record(last)
        if record is None:
            warnings.warn(f"{file} line {len(lines) + 1} is cut short (a kill or a full "
                          "disk during its write): left out", TornMetricsWarning, stacklevel=2)
        else:
            records.append(_in_order(record, records, file, len(lines) + 1))
    return records


def _in_order(record: dict, before: list[dict], file: Path, number: int) -> dict:
    """`record`, refused unless its step comes after the last of `before`."""
    if before and not record["step"] > before[-1]["step"]:
        raise RunDirError(f"{file} line {number}: step {record['step']} after step "
                          f"{before[-1]['step']} (the steps must increase: did two "
                          "processes write it?)")
    return record


def repair_metrics(path: Path) -> str | None:
    """Cut a last line that was cut short off the metrics log (so that the next record
    starts a line of its own); return the one line that reports it, or None when the
    log ends in a whole record. A whole last record without its newline gets one."""
    file = path / METRICS_FILE
    data = file.read_bytes()
    if not data or data.endswith(b"\n"):
        return None
    start = data.rfind(b"\n") + 1
    number = data.count(b"\n") + 1
    with open(file, "r+b") as f:
        if _record(data[start:]) is not None:
            f.seek(len(data))
            f.write(b"\n")
            report = None
        else:
            f.truncate(start)
            report = (f"{file} line {number} was cut short (a kill or a "
                      f"full disk during its write): its {len(data) - start} byte(s) "
                      "removed")
        f.flush()
        os.fsync(f.fileno())
    return report


def keep_metrics_until(path: Path, step: int) -> None:
    """Drop the records after env step `step` (a resumed run recomputes them from the
    checkpoint of that step)."""
    kept = [r for r in read_metrics(path) if r["step"] <= step]
    write_atomic(path / METRICS_FILE, "".join(json.dumps(r) + "\n" for r in kept))


# ------------------------------------------------------------------ checkpoints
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
            failure = error
            # the writes still in flight may create files again: remove until they end
            deadline = time.monotonic() + PARTIAL_SETTLE_SECONDS
            while time.monotonic() < deadline:
                remove_partial_checkpoints(path)
                time.sleep(0.05)
            gc.collect()  # the failed write tasks, whose collection asyncio logs
    reason = _os_reason(failure)
    if reason is None:
        raise failure
    raise WriteError(f"cannot write checkpoint {step} in {path / CHECKPOINT_DIR}: "
                     f"{reason}") from None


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
        raise RunDirError(f"checkpoint {step} in {path} is unreadable or corrupt "
                          f"({type(error).__name__})") from None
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
                with _orbax_quiet():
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
