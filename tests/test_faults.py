"""Fault injection on real processes and file systems: a torn metrics line, a metrics
log that ends before the newest checkpoint, a full disk, a read-only file system, an
immutable folder, a name too long, a kill -9 in the middle of a checkpoint, a corrupt
newest checkpoint, two processes on one run folder, a checkpoint rotated away under a
reader, symbolic links and the working folder as `--out`, and two sweep workers
creating one new storage at once. Each asserts the exit status, the one error line,
and that no record, checkpoint or user file was lost.

Everything shares one finished tiny run (`finished`), copied per test; tests that
need root (tmpfs mounts, chattr) skip without it."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from benchmarks.experiments import pool
from pcljax import checkpoints as ckpt
from pcljax import io, stats
from pcljax import runner as host
from pcljax.cli import app
from pcljax.trainer import make_train

#: metric fields that are timings, not results
TIMINGS = ("env_steps_per_s", "chunk_seconds")


@pytest.fixture(scope="module")
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def finished(runner, tiny_overrides, tmp_path_factory):
    """A finished 1200-step run, evaluated every 400 steps, checkpoints 800 and 1200."""
    out = tmp_path_factory.mktemp("faults") / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    result = runner.invoke(app, ["train", "--steps", "1200", "--out", str(out),
                                 "--no-progress", "--no-tensorboard",
                                 "--set", "checkpoint_every=400", *sets])
    assert result.exit_code == 0, result.output
    assert checkpoints(out) == ["1200", "800"]
    return out


def results(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in io.read_metrics(out)]


def checkpoints(out: Path) -> list[str]:
    return sorted(p.name for p in (out / io.CHECKPOINT_DIR).iterdir())


def unfinished(finished: Path, where: Path) -> Path:
    """A copy of the finished run as if killed after its record 1200 but before its
    checkpoint 1200."""
    out = where / "run"
    shutil.copytree(finished, out)
    shutil.rmtree(out / io.CHECKPOINT_DIR / "1200")
    return out


def error_line(stderr: str) -> str:
    """The one error line of a command that failed, after asserting there is one and
    no traceback."""
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("pcljax: error:")]
    assert len(errors) == 1, stderr
    return errors[0]


def resume(runner, out: Path):
    return runner.invoke(app, ["train", "--resume", str(out), "--no-progress",
                               "--no-tensorboard"])


def pcljax(*args: str, **kwargs) -> subprocess.CompletedProcess:
    """`python -m pcljax ARGS` in a process of its own."""
    return subprocess.run([sys.executable, "-m", "pcljax", *args], capture_output=True,
                          text=True, timeout=300, **kwargs)


def cut_inside_last_record(out: Path, keep: int) -> None:
    """Keep the first `keep` records of the log and part of the next one."""
    lines = (out / io.METRICS_FILE).read_text().splitlines(keepends=True)
    (out / io.METRICS_FILE).write_text("".join(lines[:keep]) + lines[keep][:25])


@contextlib.contextmanager
def tmpfs(folder: Path, size: str = "3m") -> Iterator[Path]:
    """A small tmpfs mounted at `folder` (skips the test where mounting is refused)."""
    folder.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(folder)], capture_output=True)
    if mounted.returncode:
        pytest.skip(f"mount refused: {mounted.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=True)


# ------------------------------------------------------------------ metrics log
def test_a_torn_line_and_a_corrupt_newest_checkpoint(runner, finished, tmp_path):
    """A log that ends in a partial line, and a newest checkpoint the disk damaged:
    the resume cuts the partial line, skips the corrupt checkpoint but keeps its files,
    says both, and ends with the records of the uninterrupted run (before, it refused
    the folder; or, with checkpoint 800 the newest, appended onto the partial line,
    leaving two records unreadable)."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    lines = (out / io.METRICS_FILE).read_text().splitlines(keepends=True)
    (out / io.METRICS_FILE).write_text("".join(lines) + lines[2][:25])
    newest = out / io.CHECKPOINT_DIR / "1200"
    damaged = zero_checkpoint_files(newest)
    result = resume(runner, out)
    assert result.exit_code == 0, result.output
    assert f"{out / io.METRICS_FILE} line 4 was cut short" in result.stderr
    assert (f"skipped checkpoint 1200 in {out} is unreadable or corrupt" in result.stderr
            and "resuming from checkpoint 800" in result.stderr), result.stderr
    assert results(out) == results(finished)
    assert checkpoints(out) == ["1200", "1200.corrupt", "800"]
    assert all((out / io.CHECKPOINT_DIR / "1200.corrupt" / f.relative_to(newest)).exists()
               for f in damaged)


def zero_checkpoint_files(checkpoint: Path) -> list[Path]:
    """Overwrite the data files of one checkpoint folder with zeros; return them."""
    damaged = [f for f in checkpoint.rglob("*") if f.is_file() and "ocdbt" in str(f)
               and f.stat().st_size > 64]
    for file in damaged:
        file.write_bytes(b"\0" * file.stat().st_size)
    return damaged


def test_no_checkpoint_restores_one_line(finished, tmp_path):
    """In a process of its own: one line, and none of the `Event loop is closed`
    tracebacks that orbax's reader threads print when their loop has gone (before,
    several, around the line)."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    config = json.loads((out / io.CONFIG_FILE).read_text())
    (out / io.CONFIG_FILE).write_text(json.dumps({**config, "steps": 1600}))
    for step in checkpoints(out):
        zero_checkpoint_files(out / io.CHECKPOINT_DIR / step)
    result = pcljax("train", "--resume", str(out), "--no-progress", "--no-tensorboard")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == error_line(result.stderr), result.stderr
    assert error_line(result.stderr).startswith(
        f"pcljax: error: checkpoint 1200 in {out} is unreadable or corrupt"), result.stderr


def test_readers_report_a_torn_line_and_refuse_a_malformed_one(runner, finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    metrics = out / io.METRICS_FILE
    lines = metrics.read_text().splitlines(keepends=True)
    metrics.write_text("".join(lines) + lines[0][:30])
    drawn = runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "figures")])
    assert drawn.exit_code == 0, drawn.output
    assert drawn.stderr.strip().splitlines() == [
        f"pcljax: warning: {metrics} line 4 is cut short (a kill or a full disk during "
        "its write): left out"]
    with pytest.warns(io.TornMetricsWarning, match="line 4 is cut short"):
        assert [r["step"] for r in io.read_metrics(out)] == [400, 800, 1200]
    # what the old resume left: a record appended onto a partial line
    metrics.write_text(lines[0] + lines[1][:30] + lines[2])
    refused = runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "again")])
    assert refused.exit_code == 2
    assert error_line(refused.stderr).startswith(
        f"pcljax: error: {metrics} line 2 is not a metrics record: ")
    assert not (tmp_path / "again").exists()
    for reader in (stats.goal_outcomes, lambda folder: pool([folder])):
        with pytest.raises(io.RunDirError, match="line 2 is not a metrics record"):
            reader(out)
    shutil.rmtree(out / io.CHECKPOINT_DIR / "1200")  # resumable
    resumed = resume(runner, out)
    assert resumed.exit_code == 2 and "line 2 is not a metrics record" in resumed.stderr
    assert metrics.read_text() == lines[0] + lines[1][:30] + lines[2]  # left as it was


def test_a_log_that_ends_before_the_newest_checkpoint(runner, finished, tmp_path):
    """A power cut keeps checkpoint 1200 and loses the end of record 1200: the resume
    starts from checkpoint 800, the newest at or before the last whole record, and
    ends with the uninterrupted run's records (before, it called the run complete and
    left record 1200 missing)."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    cut_inside_last_record(out, 2)
    result = resume(runner, out)
    assert result.exit_code == 0, result.output
    assert (f"checkpoint 1200 is past the end of {io.METRICS_FILE} (step 800); kept as "
            f"{out / io.CHECKPOINT_DIR / '1200.unlogged'}, resuming from checkpoint 800"
            ) in result.stderr, result.stderr
    assert results(out) == results(finished)
    assert checkpoints(out) == ["1200", "1200.unlogged", "800"]


def test_records_no_checkpoint_can_recompute_are_named(runner, finished, tmp_path):
    """The log ends at 400 and the only checkpoint is 800: record 800 is lost for good,
    which the resume says in one line (before, it left the gap silently)."""
    out = unfinished(finished, tmp_path)
    cut_inside_last_record(out, 1)
    result = resume(runner, out)
    assert result.exit_code == 0, result.output
    assert (f"the records of env steps 800 are missing from {out / io.METRICS_FILE} and "
            "cannot be recomputed (no checkpoint at or before step 400 is kept)"
            ) in result.stderr, result.stderr
    assert results(out) == [results(finished)[0], results(finished)[2]]


def test_readers_refuse_steps_that_do_not_increase(runner, finished, tmp_path):
    """Two processes appended to one log (`...,800,400,1200`): plot and resume refuse
    it naming the line (before, plot drew it)."""
    out = unfinished(finished, tmp_path)
    metrics = out / io.METRICS_FILE
    lines = metrics.read_text().splitlines(keepends=True)
    metrics.write_text(lines[1] + lines[0] + lines[2])
    for result in (runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "f")]),
                   resume(runner, out)):
        assert result.exit_code == 2, result.output
        assert error_line(result.stderr) == (
            f"pcljax: error: {metrics} line 2: step 400 after step 800 (the steps must "
            "increase: did two processes write it?)")
    assert not (tmp_path / "f").exists()


# ------------------------------------------------------------------ run folders
def test_two_processes_on_one_run_folder(runner, tiny_overrides, tmp_path):
    """While a real `train` writes a folder, a second `train --out` (with or without
    --overwrite) and a `--resume` are refused, naming its pid, and change nothing
    (before, --overwrite deleted its checkpoints and metrics under it); once it is
    killed, its lock is taken over."""
    out = tmp_path / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    first = subprocess.Popen(
        [sys.executable, "-m", "pcljax", "train", "--out", str(out), "--steps", "400000",
         "--no-progress", "--no-tensorboard", "--set", "checkpoint_every=400", *sets],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / io.CHECKPOINT_DIR / "400").is_dir():
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.05)
        lock = out / "pcljax.lock"
        busy = (f"pcljax: error: run folder {out} is in use by process {first.pid} "
                f"({lock}); wait for it to end or stop it")
        for command in (["train", "--out", str(out), "--overwrite", "--steps", "400", *sets],
                        ["train", "--out", str(out), "--steps", "400", *sets],
                        ["train", "--resume", str(out)]):
            result = runner.invoke(app, command)
            assert result.exit_code == 2, (command, result.output)
            assert error_line(result.stderr) == busy, command
        assert first.poll() is None and io.read_metrics(out)[0]["step"] == 400
        assert lock.read_text() == f"{first.pid}\n"
    finally:
        first.kill()
        first.wait()
    assert lock.read_text() == f"{first.pid}\n"  # left by the dead process
    result = runner.invoke(app, ["train", "--out", str(out), "--overwrite", "--steps", "400",
                                 "--no-progress", "--no-tensorboard", *sets])
    assert result.exit_code == 0, result.output
    assert [r["step"] for r in io.read_metrics(out)] == [400]
    assert not lock.exists()


def test_overwrite_of_the_working_folder(runner, finished, tiny_overrides, tmp_path,
                                         monkeypatch):
    """`cd RUN && pcljax train --out . --overwrite` replaces the run (before, it
    deleted the run, then failed with `.: Invalid argument`)."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    monkeypatch.chdir(out)
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    result = runner.invoke(app, ["train", "--out", ".", "--overwrite", "--steps", "400",
                                 "--no-progress", "--no-tensorboard", *sets])
    assert result.exit_code == 0, result.output
    assert [r["step"] for r in io.read_metrics(out)] == [400]
    assert checkpoints(out) == ["400"]


def test_symbolic_links_as_the_run_folder(runner, finished, tiny_overrides, tmp_path):
    """A dangling link is refused naming its target (before: `File exists`); a link to
    a run folder is overwritten through (before: `Cannot call rmtree on a symbolic
    link`, without a path)."""
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "gone")
    result = runner.invoke(app, ["train", "--out", str(dangling), *sets])
    assert result.exit_code == 2, result.output
    assert error_line(result.stderr) == (f"pcljax: error: run folder {dangling} is a "
                                         f"symbolic link to {tmp_path / 'gone'}, which "
                                         "does not exist")
    assert not (tmp_path / "gone").exists()
    target, link = tmp_path / "target", tmp_path / "link"
    shutil.copytree(finished, target)
    link.symlink_to(target)
    result = runner.invoke(app, ["train", "--out", str(link), "--overwrite", "--steps",
                                 "400", "--no-progress", "--no-tensorboard", *sets])
    assert result.exit_code == 0, result.output
    assert link.is_symlink() and [r["step"] for r in io.read_metrics(target)] == [400]


def test_interrupted_before_the_first_checkpoint(runner, tiny_overrides, tmp_path,
                                                 monkeypatch):
    """A second Ctrl-C before any checkpoint says there is none (before: "the newest
    checkpoint stays valid")."""
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(host, "drive", interrupted)
    out = tmp_path / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    result = runner.invoke(app, ["train", "--out", str(out), "--no-progress",
                                 "--no-tensorboard", *sets])
    assert result.exit_code == 130, result.output
    assert error_line(result.stderr) == (f"pcljax: error: interrupted before the first "
                                         f"checkpoint: nothing to resume in {out}")


def test_a_signal_during_the_first_compile_ends_it_at_once(tiny_overrides, tmp_path):
    """SIGTERM while XLA compiles (before any chunk) ends the process at once (before,
    it waited for the whole compile)."""
    out = tmp_path / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    # an empty compilation cache: the compile takes its full time
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache")}
    process = subprocess.Popen(
        [sys.executable, "-m", "pcljax", "train", "--out", str(out), "--no-progress",
         "--no-tensorboard", *sets], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True, env=env)
    deadline = time.monotonic() + 300
    while not (out / io.METRICS_FILE).exists():
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.01)
    time.sleep(0.5)
    process.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    process.wait(timeout=300)
    assert process.returncode == -signal.SIGTERM
    assert time.monotonic() - sent < 3
    assert not (out / io.CHECKPOINT_DIR).exists()


def test_eval_while_training_rotates_its_checkpoints(runner, finished, tmp_path,
                                                     monkeypatch):
    """The checkpoints eval listed are rotated away by the training process before it
    reads them (checkpoint 1600 written, 800 and 1200 removed): eval lists them again
    and reports 1600, with no warning (before, it failed with "checkpoint 1200 is
    unreadable or corrupt")."""
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    load = ckpt.load_checkpoint

    def rotated(path, template, step=None):
        folder = path / io.CHECKPOINT_DIR
        if (folder / "800").exists():
            shutil.copytree(folder / "1200", folder / "1600")
            shutil.rmtree(folder / "800")
            shutil.rmtree(folder / "1200")
        return load(path, template, step)

    monkeypatch.setattr(ckpt, "load_checkpoint", rotated)
    result = runner.invoke(app, ["eval", str(out), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["step"] == 1600
    assert result.stderr == ""


# ------------------------------------------------------------------ checkpoints
KILL_IN_CHECKPOINT = """
import os, signal, sys
from orbax.checkpoint._src.path import async_path
rename, step = async_path.rename, sys.argv.pop(1)
async def killed(src, dst):
    if dst.name == step:
        os.kill(os.getpid(), signal.SIGKILL)
    return await rename(src, dst)
async_path.rename = killed
from pcljax.cli import main
main()
"""


def test_kill_9_in_the_middle_of_a_checkpoint(runner, finished, tmp_path):
    """A real process killed by SIGKILL after writing checkpoint 1200 into orbax's
    temporary folder, before its rename: checkpoint 800 stays the newest; the resume
    removes the partial folder and recomputes record 1200."""
    out = unfinished(finished, tmp_path)
    killed = subprocess.run(
        [sys.executable, "-c", KILL_IN_CHECKPOINT, "1200", "train", "--resume", str(out),
         "--no-progress", "--no-tensorboard"], capture_output=True, text=True, timeout=300)
    assert killed.returncode == -9, killed.stderr
    assert checkpoints(out) == ["1200.orbax-checkpoint-tmp", "800"]
    assert results(out) == results(finished)  # record 1200 was written before
    result = resume(runner, out)
    assert result.exit_code == 0, result.output
    assert f"removed {out / io.CHECKPOINT_DIR / '1200.orbax-checkpoint-tmp'}" in result.stderr
    assert "1 later record(s) are recomputed" in result.stderr
    assert results(out) == results(finished)
    assert checkpoints(out) == ["1200", "800"]


# ---------------------------------------------------------------- file systems
def test_a_full_disk_stops_with_one_line_and_the_checkpoint_intact(finished, tmp_path):
    """In a process of its own: one line, no `Event loop is closed` tracebacks after it
    (the writes orbax left in flight) and no partial checkpoint folder."""
    with tmpfs(tmp_path / "disk") as disk:
        out = unfinished(finished, disk)
        before = results(out)
        # leave room for the metrics record, not for the next checkpoint
        filler = disk / "filler"
        stat = os.statvfs(disk)
        filler.write_bytes(b"\0" * (stat.f_bavail * stat.f_frsize - 64 * 1024))
        result = pcljax("train", "--resume", str(out), "--no-progress", "--no-tensorboard")
        assert result.returncode == 1, result.stderr
        line = error_line(result.stderr)
        assert line.startswith(f"pcljax: error: cannot write checkpoint 1200 in "
                               f"{out / io.CHECKPOINT_DIR}: No space left on device; "
                               "checkpoint 800 is intact"), line
        assert checkpoints(out) == ["800"]  # no partial folder left on the full disk
        assert results(out)[:len(before)] == before
        _, step, skipped = host.restore(make_train(io.open_run(out)), out)
        assert (step, skipped) == (800, [])


def test_read_only_file_system(runner, finished, tmp_path, tiny_overrides):
    with tmpfs(tmp_path / "ro", size="1m") as ro:
        (ro / "keep.txt").write_text("mine")
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        sets = [a for o in tiny_overrides for a in ("--set", o)]
        commands = [
            (["train", "--out", str(ro / "run"), *sets], f"{ro / 'run'}: Read-only"),
            (["plot", str(finished), "--out", str(ro / "figures")], f"{ro / 'figures'}: "),
            (["eval", str(finished), "--trajectories", str(ro / "paths")],
             f"{ro / 'paths.png'}: Read-only file system"),
        ]
        for command, match in commands:
            result = runner.invoke(app, command)
            assert result.exit_code == 1, (command, result.output)
            assert error_line(result.stderr).startswith(f"pcljax: error: {match}"), command
        assert sorted(p.name for p in ro.iterdir()) == ["keep.txt"]


def chattr(flag: str, path: Path) -> None:
    """`chattr -R flag path`; skips the test without root or file-system support."""
    if os.geteuid() != 0 or subprocess.run(["chattr", "-R", flag, str(path)],
                                           capture_output=True).returncode:
        pytest.skip("chattr needs root and a file system that supports it")


def test_a_metrics_log_made_immutable_mid_run(runner, finished, tmp_path):
    """The record cannot be written: exit 1 with the path and the OS error, the newest
    checkpoint intact and the log as it was."""
    out = unfinished(finished, tmp_path)
    metrics = out / io.METRICS_FILE
    before = metrics.read_bytes()
    chattr("+i", metrics)
    try:
        result = resume(runner, out)
    finally:
        chattr("-i", metrics)
    assert result.exit_code == 1, result.output
    line = error_line(result.stderr)
    assert line.startswith("pcljax: error: ") and str(metrics) in line
    assert line.endswith(f": Operation not permitted; checkpoint 800 is intact; continue "
                         f"with: pcljax train --resume {out}"), line
    assert metrics.read_bytes() == before and checkpoints(out) == ["800"]


def test_an_immutable_run_folder_and_a_name_too_long(runner, finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    long = tmp_path / ("x" * 300)
    result = runner.invoke(app, ["train", "--out", str(long)])
    assert result.exit_code == 1
    assert error_line(result.stderr) == f"pcljax: error: {long}: File name too long"
    chattr("+i", out)
    try:
        drawn = runner.invoke(app, ["plot", str(out)])  # draws into the run folder
        eval_ = runner.invoke(app, ["eval", str(out), "--trajectories", str(out / "paths")])
    finally:
        chattr("-i", out)
    assert drawn.exit_code == 1 and eval_.exit_code == 1
    assert error_line(drawn.stderr) == (f"pcljax: error: {out / 'coverage.png'}: "
                                        "Operation not permitted")
    assert error_line(eval_.stderr) == (f"pcljax: error: {out / 'paths.png'}: "
                                        "Operation not permitted")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


# ------------------------------------------------------------------------ sweep
OPEN_STUDY = """
import sys, time
from pathlib import Path
from pcljax import studies
from pcljax.config_files import resolve
base = resolve(overrides=["steps=800"])
start = Path(sys.argv[1])
(start.parent / f"ready-{sys.argv[2]}").touch()
while not start.exists():
    time.sleep(0.001)
for storage in sys.argv[3:]:
    study = studies.open_study("s", storage, base, "paper", True)
    print(storage, study.user_attrs["space"])
"""


def test_two_sweep_workers_create_one_new_storage_at_once(tmp_path):
    """Two processes released at the same instant open one study on new sqlite and
    journal storages (before the retry, one failed with `table ... already exists`
    or a UNIQUE constraint on alembic_version)."""
    storages = [f"sqlite:///{tmp_path / 'sweep.db'}", f"journal:{tmp_path / 'sweep.log'}"]
    start = tmp_path / "start"
    workers = [subprocess.Popen([sys.executable, "-c", OPEN_STUDY, str(start), str(n),
                                 *storages], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True) for n in range(2)]
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"ready-{n}").exists() for n in range(2)):
        assert time.monotonic() < deadline and all(w.poll() is None for w in workers)
        time.sleep(0.01)
    start.touch()
    for worker in workers:
        stdout, stderr = worker.communicate(timeout=120)
        assert worker.returncode == 0, stderr
        assert stdout.split() == [storages[0], "paper", storages[1], "paper"]
    import optuna

    from pcljax.studies import open_storage

    for storage in storages:
        assert optuna.study.get_all_study_names(open_storage(storage)) == ["s"]


def first_asked(storage: str, seed: int) -> dict:
    """The values one worker's first trial would train: a study opened on `storage`
    with sampler seed `seed`, one trial asked and suggested from the paper's space."""
    from pcljax import studies, sweep
    from pcljax.config_files import resolve

    base = resolve(overrides=["steps=800"])
    study = studies.open_study("s", storage, base, "paper", True, sampler_seed=seed)
    trial = study.ask()
    return {p.name: p.suggest(trial) for p in sweep.search_space(base, "paper")}


def test_two_sweep_workers_with_one_sampler_seed_ask_distinct_trials(tmp_path):
    """Workers started with the same --sampler-seed on one study drew the same trials
    (one seeded TPE each), training every trial twice; now each trial's draws come from
    the seed and its trial number, so a lone worker on a new study still repeats itself."""
    shared = f"sqlite:///{tmp_path / 'shared.db'}"
    first, second = first_asked(shared, 0), first_asked(shared, 0)
    assert first != second
    assert first_asked(f"sqlite:///{tmp_path / 'fresh.db'}", 0) == first
    assert first_asked(f"sqlite:///{tmp_path / 'other-seed.db'}", 1) != first


def test_overwrite_replaces_only_a_run_folder(runner, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    result = runner.invoke(app, ["train", "--out", str(mine), "--overwrite"])
    assert result.exit_code == 2
    assert error_line(result.stderr) == (
        f"pcljax: error: {mine} is not a pcljax run folder (no {io.VERSION_FILE}): "
        "--overwrite replaces only run folders; choose another --out")
    assert [p.name for p in mine.iterdir()] == ["thesis.tex"]
    assert (mine / "thesis.tex").read_text() == "years of work"
