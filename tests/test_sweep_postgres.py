"""`pcljax sweep` workers sharing a study on a real PostgreSQL server, as workers on
several machines do: the tests start a server of their own (Debian's `postgresql`
package; `.ci/run` installs it) in a temporary folder on a free port, and skip where it
is not installed or does not start."""

import glob
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from pcljax import studies, sweep
from pcljax.config_files import resolve

pytest.importorskip("psycopg", reason="needs the postgres extra: pip install 'pcljax[postgres]'")

#: 5 evaluations per trial (the program of tests/test_sweep.py's trials): a trial trains
#: long enough to be killed between two
STEPS = 2000


def server_binaries() -> Path | None:
    """The folder of PostgreSQL's `initdb` and `pg_ctl` (Debian keeps them off PATH)."""
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).resolve().parent
    folders = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    return Path(folders[-1]).parent if folders else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def postgres_url():
    """A URL of an empty database on a PostgreSQL server started for these tests (the
    server runs as a non-root user: as root, as `postgres` or `nobody`)."""
    bin_dir = server_binaries()
    if bin_dir is None:
        pytest.skip("no PostgreSQL server installed (apt-get install postgresql)")
    user = {}
    folder = Path(tempfile.mkdtemp(prefix="pcljax-postgres-"))
    if os.geteuid() == 0:  # initdb refuses to run as root
        for name in ("postgres", "nobody"):
            try:
                owner = pwd.getpwnam(name)
            except KeyError:
                continue
            user = {"user": owner.pw_uid, "group": owner.pw_gid}
            os.chown(folder, owner.pw_uid, owner.pw_gid)
            break
        else:
            pytest.skip("running as root, and neither a postgres nor a nobody user exists")
    data, port = folder / "data", free_port()

    def server(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(bin_dir / args[0]), *args[1:]], capture_output=True,
                              text=True, timeout=60, **user)

    steps = [("initdb", "-D", str(data), "-U", "pcljax", "--auth=trust", "--no-sync",
              "--locale=C", "--encoding=UTF8"),
             ("pg_ctl", "-D", str(data), "-l", str(folder / "server.log"), "-w", "-t", "30",
              "-o", f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off",
              "start"),
             ("createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "pcljax", "sweeps")]
    try:
        for args in steps:
            done = server(*args)
            if done.returncode:
                log = folder / "server.log"
                detail = (done.stderr.strip() or done.stdout.strip()).splitlines()
                tail = log.read_text().strip().splitlines()[-1:] if log.exists() else []
                pytest.skip(f"PostgreSQL did not start: {args[0]}: "
                            f"{' | '.join(detail[-1:] + tail)}")
        yield f"postgresql+psycopg://pcljax@127.0.0.1:{port}/sweeps"
    finally:
        if (data / "postmaster.pid").exists():
            server("pg_ctl", "-D", str(data), "-m", "immediate", "stop")
        shutil.rmtree(folder, ignore_errors=True)


def worker(url: str, overrides: list[str], trials: int, stale_after: float,
           out: Path) -> subprocess.Popen:
    """A `pcljax sweep` process on study "s" of `url`, its output into `out`."""
    args = [sys.executable, "-m", "pcljax", "sweep", "--storage", url, "--study", "s",
            "--trials", str(trials), "--batch", "1", "--space", "traced", "--no-prune",
            "--steps", str(STEPS), "--seeds", "2", "--stale-after", str(stale_after),
            *[item for o in overrides for item in ("--set", o)]]
    return subprocess.Popen(args, stdout=out.open("w"), stderr=subprocess.STDOUT)


def wait_for(condition, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def test_two_workers_on_postgres_one_killed_mid_trial(postgres_url, tiny_overrides, tmp_path):
    """Two worker processes start together on a new database. The first whose trial
    reports an evaluation is killed (SIGKILL); its trial, left running, is failed and
    queued again with its values by the other once its heartbeat is stale (the other
    waits for it once the remaining trials are done), and the other finishes the study:
    3 finished trials, none counted twice, each with the coverage a sqlite sweep of the
    same values gets."""
    trials, stale_after = 3, 3.0
    logs = [tmp_path / "0.log", tmp_path / "1.log"]
    workers = [worker(postgres_url, tiny_overrides, trials, stale_after, log) for log in logs]
    try:
        study, killed_worker = None, None

        def one_reported() -> bool:
            """Whether a worker's trial has reported an evaluation (it is then killed)."""
            nonlocal study, killed_worker
            for n, (process, log) in enumerate(zip(workers, logs, strict=True)):
                assert process.poll() is None, log.read_text()
                training = re.search(r"training trial\(s\) (\d+) ", log.read_text())
                if training is None:  # the study exists once a trial is asked
                    continue
                study = study or optuna.load_study(study_name="s",
                                                   storage=studies.open_storage(postgres_url))
                trial = study.get_trials(deepcopy=False)[int(training[1])]
                if trial.intermediate_values:
                    os.kill(process.pid, signal.SIGKILL)
                    killed_worker = n
                    return True
            return False

        wait_for(one_reported, 300, "a worker's first evaluation")
        workers[killed_worker].wait(timeout=10)
        other = workers[1 - killed_worker]
        other.wait(timeout=300)
    finally:
        for process in workers:
            if process.poll() is None:
                process.kill()
                process.wait()
    output = logs[1 - killed_worker].read_text()
    assert other.returncode == 0, output
    assert "1 abandoned trial(s) queued again" in output
    study = optuna.load_study(study_name="s", storage=studies.open_storage(postgres_url))
    by_state = {s: [t for t in study.get_trials() if t.state == s] for s in TrialState}
    (killed,), (retry,) = by_state[TrialState.FAIL], [
        t for t in by_state[TrialState.COMPLETE] if "retry_of" in t.user_attrs]
    assert killed.intermediate_values and "coverage" not in killed.user_attrs
    assert retry.user_attrs["retry_of"] == killed.number and retry.params == killed.params
    assert len(by_state[TrialState.COMPLETE]) == trials
    assert not by_state[TrialState.RUNNING] and not by_state[TrialState.WAITING]
    assert studies.finished_trials(study) == trials

    # the same values trained by one process on sqlite
    base = resolve(overrides=tiny_overrides, steps=STEPS, seeds=2)
    local = studies.open_study("s", f"sqlite:///{tmp_path / 'sweep.db'}", base, "traced",
                             pruning=False)
    for trial in by_state[TrialState.COMPLETE]:
        local.enqueue_trial(trial.params)
    sweep.sweep(base, local, trials=trials, batch=1, space="traced", log=lambda _: None)

    def results(trials):
        return sorted((t.params["sac.learning_rate"], t.value, t.user_attrs["coverage"])
                      for t in trials if t.state == TrialState.COMPLETE)

    assert results(local.get_trials()) == results(by_state[TrialState.COMPLETE])
