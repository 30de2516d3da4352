"""Host-side run folders: resolved config, metrics log (checkpoints: `checkpoints`).

A run folder holds `config.json` (the resolved config), `runs.json` (seed and varied
values of each run), `pcljax.json` (the version that wrote it), `metrics.jsonl` (one
record per evaluation), `checkpoints/<env step>/` (orbax, the newest two kept) and
figures. It is never silently overwritten: `prepare_run_dir` refuses an existing
non-empty folder unless asked to replace it, and replaces only a pcljax run folder.
One process at a time writes a folder (`owned`: `pcljax.lock` holds the owner's pid).

Faults of the disk (full, read-only, permission, name too long) surface as `OSError`
naming the path (`WriteError` where orbax reports them in its own words).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import warnings
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from pcljax.config import TrainConfig
from pcljax.config_fields import ConfigError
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
    format 7, gSDE's redraw period counted steps of each env; a SAC section without
    `actor_ema_rate` was written before SAC's default averaged the actor: 1, none)."""
    data = json.loads((Path(path) / CONFIG_FILE).read_text())
    if isinstance(data.get("sac"), dict):
        data["sac"].setdefault("actor_ema_rate", 1.0)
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
