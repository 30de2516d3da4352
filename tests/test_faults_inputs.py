"""Inputs a hostile user gives: config files that are not UTF-8, nest without end or
repeat a key, and sizes that cannot fit the devices' memory. Each is refused with one
line and exit 2 before anything is written or allocated; and a run of one evaluation
still draws its curve."""

import numpy as np
import pytest
from typer.testing import CliRunner

from pcljax import plots
from pcljax.cli import app


@pytest.fixture(scope="module")
def runner():
    return CliRunner()


def refused(result, line: str) -> None:
    """Exit 2 with `line` as the only line on stderr (no traceback)."""
    assert result.exit_code == 2, result.output
    assert result.stderr.splitlines() == [f"pcljax: error: {line}"], result.stderr


@pytest.mark.parametrize("name, data, line", [
    ("utf16.toml", "steps = 800\n".encode("utf-16"),
     "config file {} is not UTF-8 text (byte 0: b'\\xff')"),
    ("binary.json", b"{\"steps\": \x80\x81}",
     "config file {} is not UTF-8 text (byte 10: b'\\x80')"),
    ("deep.json", b"{\"env_options\": {\"a\": " + b"[" * 100000 + b"]" * 100000 + b"}}",
     "config file {} nests its values more than 64 deep"),
    ("deep.toml", b"[env_options]\na = " + b"[" * 100000 + b"]" * 100000 + b"\n",
     "config file {} nests its values more than 64 deep"),
    # parsed, but deep enough to exhaust the recursion of what reads it after
    ("nested.json", b"{\"env_options\": {\"a\": " + b"[" * 900 + b"]" * 900 + b"}}",
     "config file {} nests its values more than 64 deep"),
    ("twice.json", b"{\"steps\": 800, \"sac\": {\"tau\": 0.1, \"tau\": 0.2}}",
     "malformed config file {}: key 'tau' is given twice"),
])
def test_config_files_refused_in_one_line(runner, tmp_path, name, data, line):
    """Before: a 73-line UnicodeDecodeError, a RecursionError of 1109 lines, and a JSON
    key given twice silently resolved to its last value (TOML refuses it)."""
    path = tmp_path / name
    path.write_bytes(data)
    refused(runner.invoke(app, ["config", "show", "--config", str(path)]),
            line.format(path))


def test_sizes_beyond_the_device_are_refused_before_the_folder(runner, tmp_path):
    """A replay of terabytes is refused before the folder is written (before: the folder
    written, then a 165-line out-of-memory traceback)."""
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--out", str(out), "--seeds", "1000",
                                 "--set", "replay.capacity=2000000000"])
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.splitlines()
    assert line.startswith("pcljax: error: training 1000 run(s) (replay 81956.4 GiB) plans ")
    assert " GiB of device memory, more than the " in line
    assert line.endswith(": lower replay.capacity, num_envs or the runs (--seeds, --vary)")
    assert not out.exists()


def test_an_evaluation_beyond_the_device_is_refused(runner, tiny_overrides, tmp_path):
    """`eval --attempts 2000000000` is refused before its goals are laid out (before: an
    out-of-memory traceback)."""
    out = tmp_path / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    trained = runner.invoke(app, ["train", "--out", str(out), "--steps", "400",
                                  "--no-progress", "--no-tensorboard", *sets])
    assert trained.exit_code == 0, trained.output
    result = runner.invoke(app, ["eval", str(out), "--attempts", "2000000000"])
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.splitlines()
    assert line.startswith("pcljax: error: evaluating 20000000000 episode(s) of each of "
                           "1 run(s) plans "), line
    assert line.endswith(": lower --attempts or the --goals"), line


def test_a_run_of_one_evaluation_draws_a_point(tmp_path, monkeypatch):
    """A curve of one evaluation is a dot (before: a line of one point, drawn as
    nothing)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text('{"step": 400, "coverage": [0.5, 0.25]}\n')
    drawn = []
    monkeypatch.setattr(plots, "save", lambda fig, stem: drawn.append(fig) or [])
    plots.plot_coverage([run], tmp_path)
    lines = drawn[0].axes[0].get_lines()
    assert lines and all(line.get_marker() == "o" for line in lines)
    assert np.allclose(lines[0].get_ydata(), [0.375])

