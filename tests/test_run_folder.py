"""Run folders through the CLI: stop and resume, divergence, eval, plot, configs, and
the refusal of every bad input (exit 2, one line, nothing written)."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pcljax import checkpoints, io
from pcljax.cli import app
from pcljax.config_fields import ConfigError
from pcljax.config_files import packaged_configs, resolve, to_dict, to_toml

#: metric fields that are timings, not results
TIMINGS = ("env_steps_per_s", "chunk_seconds")


@pytest.fixture(scope="module")
def runner():
    return CliRunner()


@pytest.fixture(scope="module")
def sets(tiny_overrides):
    return [a for o in tiny_overrides for a in ("--set", o)]


@pytest.fixture(scope="module")
def finished_run(runner, sets, tmp_path_factory):
    """A finished 2-seed tiny run folder (read-only for the tests: copy to change it)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    result = runner.invoke(app, ["train", "--steps", "800", "--seeds", "2", "--out", str(out),
                                 "--no-progress", "--set", "checkpoint_every=400", *sets])
    assert result.exit_code == 0, result.output
    return out


def results(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in io.read_metrics(out)]


def snapshot(folder: Path) -> dict:
    """Every file of a folder with its size and modification time."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def refused(result, match: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], result.stderr


def test_ctrl_c_then_resume_equals_an_uninterrupted_run(runner, sets, tmp_path):
    """A real SIGINT stops the run after its chunk with a checkpoint and the metrics so
    far (exit 130); `--resume` finishes it with the metrics of a run never stopped."""
    steps = ["--steps", "16000", "--no-progress", "--set", "checkpoint_every=2000", *sets]
    stopped = tmp_path / "stopped"
    process = subprocess.Popen(
        [sys.executable, "-m", "pcljax", "train", "--out", str(stopped), *steps],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = stopped / io.METRICS_FILE
    deadline = time.monotonic() + 300
    while not (metrics.exists() and metrics.read_text().count("\n") >= 1):
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.01)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr
    assert "continue with: pcljax train --resume" in stderr
    partial = io.read_metrics(stopped)
    step = partial[-1]["step"]
    assert 400 <= step < 16000, "the run ended before the stop request landed"
    assert [r["step"] for r in partial] == list(range(400, step + 1, 400))
    assert checkpoints.latest_checkpoint(stopped) == step  # the stop saved the chunk it ended

    resumed = runner.invoke(app, ["train", "--resume", str(stopped), "--no-progress"])
    assert resumed.exit_code == 0, resumed.output
    straight = tmp_path / "straight"
    result = runner.invoke(app, ["train", "--out", str(straight), *steps])
    assert result.exit_code == 0, result.output
    assert results(stopped) == results(straight)
    refused(runner.invoke(app, ["train", "--resume", str(stopped)]), "is complete")


def test_resume_after_a_kill_recomputes_records_past_the_checkpoint(runner, finished_run,
                                                                    tmp_path):
    """A killed run may have logged evaluations after its newest checkpoint, and a torn
    last line: resume drops them and recomputes the same values."""
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    full = results(out)
    assert sorted(int(p.name) for p in (out / io.CHECKPOINT_DIR).iterdir()) == [400, 800]
    shutil.rmtree(out / io.CHECKPOINT_DIR / "800")  # killed before its last checkpoint
    with open(out / io.METRICS_FILE, "a") as f:
        f.write('{"step": 12')  # and in the middle of a line
    resumed = runner.invoke(app, ["train", "--resume", str(out), "--no-progress"])
    assert resumed.exit_code == 0, resumed.output
    assert "1 later record(s) are recomputed" in resumed.stderr
    assert results(out) == full
    shutil.rmtree(out / io.CHECKPOINT_DIR)
    refused(runner.invoke(app, ["train", "--resume", str(out)]), "has no checkpoint")


def test_divergence_stops_with_the_last_good_checkpoint(runner, sets, tmp_path):
    out = tmp_path / "run"
    # learning starts at env step 500: the first chunk (400 steps) is sound and
    # checkpointed, then the huge learning rate turns the networks non-finite
    result = runner.invoke(app, ["train", "--steps", "1600", "--out", str(out), "--no-progress",
                                 *sets, "--set", "sac.warmup_steps=500",
                                 "--set", "sac.learning_rate=1e30",
                                 "--set", "checkpoint_every=400"])
    assert result.exit_code == 1, result.output
    message = result.stderr.strip().splitlines()[-1]
    assert "non-finite sac" in message and "at env step 5" in message, message
    # a resume would diverge again: the line says what to change instead
    assert message.endswith("stopped, checkpoint 400 is intact, but --resume would diverge "
                            "at the same step (same config and seeds): train again with "
                            "a lower learning rate, e.g. --set sac.learning_rate=1e+29")
    assert checkpoints.latest_checkpoint(out) == 400
    assert [r["step"] for r in io.read_metrics(out)] == [400]


def test_eval_reports_coverage_per_goal(runner, finished_run):
    before = snapshot(finished_run)
    result = runner.invoke(app, ["eval", str(finished_run), "--goals", "0.5", "--goals", "-0.25",
                                 "--attempts", "3", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["step"] == 800 and report["attempts"] == 3
    assert report["goals"] == [[0.5], [-0.25]]
    per_goal = np.array(report["coverage_per_goal"])
    # [runs, goals]: the share of 3 attempts that succeeded, a multiple of 1/3
    assert per_goal.shape == (2, 2)
    np.testing.assert_allclose(per_goal * 3, np.round(per_goal * 3), atol=1e-5)
    assert np.all((per_goal >= 0) & (per_goal <= 1))
    np.testing.assert_allclose(report["coverage"], per_goal.mean(axis=1))
    # by default the env's evaluation goals, 4 attempts each (as in training)
    table = runner.invoke(app, ["eval", str(finished_run), "--json"])
    assert table.exit_code == 0, table.output
    default = json.loads(table.stdout)
    assert len(default["goals"]) == 10 and default["attempts"] == 4
    assert len(default["coverage"]) == 2
    assert snapshot(finished_run) == before  # eval writes nothing unless asked


def test_resume_of_pcl_equals_the_uninterrupted_run(runner, sets, tmp_path):
    """The PCL state (MDN and its optimiser, previous MDN, recent goals, outcome ring,
    adaptive quantiles) survives a checkpoint: resuming from step 800 recomputes
    exactly what the run had logged after it, and TensorBoard keeps step 800's point."""
    out = tmp_path / "run"
    pcl = ["--curriculum", "pcl", "--strategy", "multiweighted", "--adaptive-quantiles",
           "--set", "pcl.mdn.hidden=[16]", "--set", "pcl.num_samples=64",
           "--set", "pcl.warmup_episodes=2", "--set", "pcl.mdn.batch_size=32"]
    result = runner.invoke(app, ["train", "--steps", "1200", "--out", str(out), "--no-progress",
                                 "--set", "checkpoint_every=800", *sets, *pcl])
    assert result.exit_code == 0, result.output
    full = results(out)
    assert np.isfinite(full[-1]["pcl/mdn_loss"]).all() and full[-1]["pcl/q_lower"] is not None
    shutil.rmtree(out / io.CHECKPOINT_DIR / "1200")  # as if killed before the last one
    assert checkpoints.latest_checkpoint(out) == 800
    resumed = runner.invoke(app, ["train", "--resume", str(out), "--no-progress"])
    assert resumed.exit_code == 0, resumed.output
    assert results(out) == full
    events = scalar_events(out / "tensorboard")
    assert sorted(set(events["coverage/mean"])) == [400, 800, 1200]


def test_eval_draws_trajectories(runner, finished_run, tmp_path):
    stem = tmp_path / "paths"
    result = runner.invoke(app, ["eval", str(finished_run), "--trajectories", str(stem),
                                 "--run", "1"])
    assert result.exit_code == 0, result.output
    assert "coverage" in result.stdout
    assert stem.with_suffix(".png").stat().st_size > 0 and stem.with_suffix(".pdf").exists()
    refused(runner.invoke(app, ["eval", str(finished_run), "--trajectories", str(stem)]),
            "exists")
    refused(runner.invoke(app, ["eval", str(finished_run), "--trajectories",
                                str(tmp_path / "absent" / "paths")]), "does not exist")


@pytest.mark.parametrize("args, match", [
    (["--goals", "2"], "outside the goal space"),
    (["--goals", "0.1,0.2"], "must have 1 coordinate"),
    (["--goals", "fast"], "expected numbers"),
    (["--attempts", "0"], "attempts must be >= 1"),
    (["--run", "5"], "the folder has runs 0..1"),
    (["--goals", "0.5", "--goals", "0.1,0.2"], "every goal must have the same number"),
    (["--seed", str(2**64)], f"--seed: {2**64} is out of range"),
])
def test_eval_refusals(runner, finished_run, args, match):
    refused(runner.invoke(app, ["eval", str(finished_run), *args]), match)


def damage(folder: Path, how: str) -> None:
    if how == "corrupt":
        for file in (folder / io.CHECKPOINT_DIR).rglob("*"):
            if file.is_file() and file.stat().st_size > 64 and "ocdbt" in str(file):
                file.write_bytes(b"\0" * file.stat().st_size)
    elif how == "missing":
        shutil.rmtree(folder / io.CHECKPOINT_DIR)
    elif how == "version":
        (folder / io.VERSION_FILE).write_text('{"pcljax": "0.0.1", "format": 1}')
    elif how == "previous format":
        stamp = json.loads((folder / io.VERSION_FILE).read_text())
        (folder / io.VERSION_FILE).write_text(json.dumps({**stamp, "format": 4}))
    elif how == "unstamped":
        (folder / io.VERSION_FILE).unlink()
    elif how == "other config":
        config = json.loads((folder / io.CONFIG_FILE).read_text())
        config["sac"]["hidden"] = [48, 48]
        (folder / io.CONFIG_FILE).write_text(json.dumps(config))
    elif how == "bad config":
        (folder / io.CONFIG_FILE).write_text('{"sac": {"gamma": 7}}')


@pytest.mark.parametrize("how, match", [
    ("corrupt", "unreadable or corrupt"),
    ("missing", "has no checkpoint"),
    ("version", "written by pcljax 0.0.1"),
    ("previous format", "(folder format 4)"),
    ("unstamped", "written by another version"),
    ("other config", "does not match this configuration"),
    ("bad config", "sac.gamma must be in [0, 1)"),
])
def test_damaged_folders_are_refused(runner, finished_run, tmp_path, how, match):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    # an unfinished run: the resume would otherwise be refused for being complete
    config = json.loads((out / io.CONFIG_FILE).read_text())
    config["steps"] = 1200
    (out / io.CONFIG_FILE).write_text(json.dumps(config))
    damage(out, how)
    before = snapshot(out)
    commands = [["train", "--resume", str(out)], ["eval", str(out)]]
    if how in ("version", "unstamped", "bad config"):
        commands.append(["plot", str(out)])
    for command in commands:
        refused(runner.invoke(app, command), match)
    assert snapshot(out) == before
    if how == "previous format":  # its metrics are still read: plotting works
        result = runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "figures")])
        assert result.exit_code == 0, result.output


@pytest.mark.parametrize("args, match", [
    (["--steps", "5"], "drop --steps"),
    (["--set", "sac.tau=0.1"], "drop --set"),
    (["--overwrite"], "drop --overwrite"),
    (["--seed", "0"], "drop --seed"),
    (["--static-quantiles"], "drop --adaptive-quantiles"),
    (["--agent", "td3"], "drop --agent"),
])
def test_resume_takes_no_config_options(runner, finished_run, args, match):
    refused(runner.invoke(app, ["train", "--resume", str(finished_run), *args]), match)


def test_not_a_run_folder(runner, tmp_path):
    for command in (["eval", str(tmp_path)], ["train", "--resume", str(tmp_path)],
                    ["plot", str(tmp_path)], ["eval", str(tmp_path / "absent")]):
        result = runner.invoke(app, command)
        assert result.exit_code == 2 and "pcljax: error:" in result.stderr, command
    assert list(tmp_path.iterdir()) == []


def test_plot_overlays_runs(runner, finished_run, tmp_path):
    before = snapshot(finished_run)
    result = runner.invoke(app, ["plot", str(finished_run), str(finished_run),
                                 "--out", str(tmp_path / "figures")])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == [
        "0-run-goals.pdf", "0-run-goals.png", "1-run-goals.pdf", "1-run-goals.png",
        "coverage.pdf", "coverage.png", "heldout.pdf", "heldout.png"]
    assert snapshot(finished_run) == before  # with --out, the run folders are left alone
    empty = tmp_path / "empty"
    shutil.copytree(finished_run, empty)
    (empty / io.METRICS_FILE).write_text("")
    refused(runner.invoke(app, ["plot", str(empty)]), "has no evaluations yet")


def scalar_events(folder: Path) -> dict[str, list[int]]:
    """tag -> steps of the scalar events in a TensorBoard folder (TFRecord framing:
    length u64, its crc u32, the Event proto, its crc u32)."""
    import struct

    from tensorboardX.proto import event_pb2

    steps: dict[str, list[int]] = {}
    for file in sorted(folder.glob("events.out.tfevents.*")):
        data = file.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 16 + length
            for value in event.summary.value:
                steps.setdefault(value.tag, []).append(event.step)
    return steps


def test_tensorboard_events_beside_the_metrics(finished_run):
    steps = scalar_events(finished_run / "tensorboard")
    assert steps["coverage/mean"] == [400, 800]
    assert {"coverage/run0", "coverage/run1", "sac/critic_loss/mean"} <= set(steps)


@pytest.mark.parametrize("name", packaged_configs())
def test_packaged_configs_resolve_and_print_back(runner, name, tmp_path):
    config = resolve(name)
    # the paper's run length and seeds; the toy maze's are mrl's
    expected = {"toy_maze": (2_500_000, 5), "large_far": (1_000_000, 3)}.get(
        name.split("-")[0], (150_000, 3))
    assert (config.steps, config.seeds) == expected
    shown = runner.invoke(app, ["config", "show", "--config", name])
    assert shown.exit_code == 0, shown.output
    file = tmp_path / "shown.toml"
    file.write_text(shown.stdout)
    assert resolve(file) == config


def test_extends_lays_a_file_over_others_and_refuses_cycles(tmp_path):
    (tmp_path / "base.toml").write_text('steps = 2000\n[sac]\ntau = 0.02\nbatch_size = 64\n')
    (tmp_path / "top.toml").write_text('extends = ["base.toml", "dc_motor-uniform"]\n'
                                       '[sac]\nbatch_size = 32\n')
    config = resolve(tmp_path / "top.toml")
    # later bases and the file itself win, table by table
    assert (config.steps, config.sac.tau, config.sac.batch_size) == (150_000, 0.02, 32)
    assert config.sac.hidden == (388, 590, 628)  # from the packaged dc_motor-uniform
    (tmp_path / "loop.toml").write_text('extends = "loop.toml"\n')
    with pytest.raises(ConfigError, match="extends itself"):
        resolve(tmp_path / "loop.toml")
    (tmp_path / "bad.toml").write_text('extends = 3\n')
    with pytest.raises(ConfigError, match="extends must be"):
        resolve(tmp_path / "bad.toml")


def test_config_show_applies_options_and_refuses_bad_ones(runner):
    shown = runner.invoke(app, ["config", "show", "--curriculum", "pcl", "--json",
                                "--set", "sac.tau=0.02", "--vary", "pcl.q_lower=0.1,0.3"])
    assert shown.exit_code == 0, shown.output
    data = json.loads(shown.stdout)
    assert data["sac"]["tau"] == 0.02 and data["vary"] == {"pcl.q_lower": [0.1, 0.3]}
    assert data["pcl"]["mdn"]["num_mixtures"] == 8  # defaults filled in
    refused(runner.invoke(app, ["config", "show", "--set", "sac.nope=1"]),
            "unknown config key 'sac.nope'")
    refused(runner.invoke(app, ["config", "show", "--config", "no-such-experiment"]),
            "packaged configs: authors-dc_motor, authors-point_maze, bidirectional-pcl")
    refused(runner.invoke(app, ["config", "show", "--env", "moon_lander"]),
            "unknown environment 'moon_lander'")
    refused(runner.invoke(app, ["config", "show", "--num-envs", "3"]), "must be a multiple")


def test_to_toml_round_trips_every_field_type(tmp_path):
    config = resolve(overrides=["env_options.success_tolerance=0.02", "sac.target_entropy=-3",
                                "vary.sac.tau=[0.01, 0.02]", 'pcl.strategy="weighted"'])
    file = tmp_path / "c.toml"
    file.write_text(to_toml(config))
    assert resolve(file) == config


def test_each_section_refuses_its_own_values_alone():
    """A section's `check` needs only what it is given of the rest (the replay's
    capacity, the env count), and PCL's covers its MDN; defaults pass."""
    from pcljax.config import TrainConfig
    from pcljax.config_agents import ReplayConfig, SACConfig
    from pcljax.config_curricula import MDNConfig, PCLConfig

    cases = [
        (lambda: SACConfig(batch_size=64).check("sac", 32),
         "sac.batch_size (64) is larger than replay.capacity (32)"),
        (lambda: ReplayConfig(capacity=3).check(num_envs=4),
         "replay.capacity (3) is below num_envs (4)"),
        (lambda: MDNConfig(batch_size=64).check(capacity=32),
         "pcl.mdn.batch_size must be in (0, replay.capacity], got 64"),
        (lambda: PCLConfig(mdn=MDNConfig(kl_samples=0)).check(capacity=1000),
         "pcl.mdn.kl_samples must be > 0, got 0"),
        (lambda: TrainConfig(num_envs=300, replay=ReplayConfig(capacity=299)).check(),
         "replay.capacity (299) is below num_envs (300)"),
    ]
    for check, message in cases:
        with pytest.raises(ConfigError) as refused_:
            check()
        assert str(refused_.value) == message
    TrainConfig().check()
    PCLConfig().check(capacity=256)


@pytest.mark.parametrize("name", [None, *packaged_configs()])
def test_to_toml_writes_every_set_value_and_names_the_unset(name):
    """The TOML of the defaults and of each packaged config parses to its plain dict
    with the None values left out (TOML has no null), and those are named in the first
    line's comment."""
    import tomllib

    data = to_dict(resolve(name))
    unset = []

    def without_none(table, prefix):
        for key, value in list(table.items()):
            if value is None:
                unset.append(prefix + key)
                del table[key]
            elif isinstance(value, dict):
                without_none(value, f"{prefix}{key}.")

    text = to_toml(resolve(name))
    without_none(data, "")
    assert tomllib.loads(text) == data
    if name is None:
        assert unset == ["sac.lr_floor", "sac.target_entropy", "sac.gsde_redraw_every",
                         "td3.lr_floor", "pcl.box_half_width",
                         "mega.refit_every", "mega.omega_every", "vds.hidden",
                         "vds.train_every"]
    header = f"# unset, so the default applies: {', '.join(unset)}" if unset else "env = "
    assert text.startswith(header)


def test_stop_request_outside_the_main_thread_is_ignored():
    """Signals reach only the main thread; elsewhere the stop event is never set and no
    handler is installed."""
    import threading

    from rich.console import Console

    from pcljax.stops import stop_requests

    before = signal.getsignal(signal.SIGINT)
    seen = []

    def worker():
        with stop_requests(Console()) as stop:
            seen.append((stop.is_set(), signal.getsignal(signal.SIGINT)))

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen == [(False, before)]


@pytest.mark.parametrize("every, num_envs, expected", [(3, 2, 6), (None, 4, None)])
def test_configs_of_earlier_formats_read_in_todays_fields(tmp_path, every, num_envs, expected):
    """Before format 7, sac.gsde_resample_every counted steps of each env: read as
    sac.gsde_redraw_every in env steps per run; today's folders are read as written."""
    config = to_dict(resolve(overrides=[f"num_envs={num_envs}", "eval_every=1000"]))
    old = {**config, "sac": {k: v for k, v in config["sac"].items() if k != "gsde_redraw_every"}}
    old["sac"]["gsde_resample_every"] = every
    (tmp_path / io.CONFIG_FILE).write_text(json.dumps(old))
    assert io.config_data(tmp_path, 6)["sac"]["gsde_redraw_every"] == expected
    assert "gsde_resample_every" not in io.config_data(tmp_path, 6)["sac"]
    (tmp_path / io.CONFIG_FILE).write_text(json.dumps(config))
    assert io.config_data(tmp_path, io.FOLDER_FORMAT) == config
