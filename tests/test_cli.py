"""`pcljax train`: refusals (exit 2, one line, nothing written) and a short real run."""

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from pcljax.cli import app


@pytest.fixture(scope="module")
def runner():
    return CliRunner()


def refuse(runner, tmp_path, *args, match):
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0], result.stderr
    assert not out.exists()


@pytest.mark.parametrize("args, match", [
    (["--env", "moon_lander"], "unknown environment 'moon_lander'"),
    (["--curriculum", "magic"], "unknown curriculum 'magic'"),
    (["--steps", "0"], "steps must be > 0"),
    (["--steps", "-5"], "steps must be > 0"),
    (["--seeds", "0"], "seeds must be > 0"),
    (["--set", "sac.learning_rat=0.1"], "unknown config key 'sac.learning_rat'"),
    (["--set", "nonsense"], "not of the form key=value"),
    (["--set", "sac.batch_size=abc"], "sac.batch_size: expected an integer"),
    (["--set", "env_options.warp_drive=1"], "bad option for environment"),
    (["--set", "sac.gamma=1.5"], "sac.gamma must be in [0, 1)"),
    (["--set", "sac.learning_rate=-0.001"], "sac.learning_rate must be > 0"),
    (["--set", "pcl.mdn.learning_rate=0"], "pcl.mdn.learning_rate must be > 0"),
    (["--set", "sac.tau=-1"], "sac.tau must be in (0, 1]"),
    (["--set", "sac.actor_ema_rate=0"], "sac.actor_ema_rate must be in (0, 1]"),
    (["--set", "sac.lr_schedule=step"], "sac.lr_schedule must be constant, cosine or linear"),
    (["--set", "sac.lr_schedule=cosine"], "sac.lr_schedule cosine needs sac.lr_floor"),
    (["--agent", "td3", "--set", "td3.lr_schedule=linear"],
     "td3.lr_schedule linear needs td3.lr_floor"),
    (["--set", "sac.lr_schedule=linear", "--set", "sac.lr_floor=1.5"],
     "sac.lr_floor must be in [0, 1]"),
    (["--vary", "sac.lr_floor=0.1,0.2"], "sac.lr_floor has no effect without lr_schedule"),
    (["--set", "sac.actor_ema_rate=1.5"], "sac.actor_ema_rate must be in (0, 1]"),
    (["--set", "sac.random_action_prob=1.5"], "sac.random_action_prob must be in [0, 1]"),
    (["--agent", "td3", "--set", "td3.go_explore_prob=-0.1"],
     "td3.go_explore_prob must be >= 0"),
    (["--set", "env_options.end_at_success=2"], "end_at_success must be true or false"),
    (["--set", "sac.go_explore_prob=0.1"],
     "sac.go_explore_prob has no effect while episodes end at success"),
    (["--agent", "td3", "--vary", "td3.actor_ema_rate=0.01,-1"],
     "vary combination td3.actor_ema_rate=-1.0: td3.actor_ema_rate must be in (0, 1]"),
    (["--set", "env_options.episode_length=5"], "shorter than the success hold"),
    (["--set", "checkpoint_every=0"], "checkpoint_every must be > 0"),
    (["--set", "env_options.dynamics=rk4"], "unknown dynamics 'rk4'"),
    (["--env", "toy_maze", "--set", "env_options.layout=spiral"],
     "unknown toy maze layout 'spiral'"),
    (["--env", "toy_maze", "--set", "env_options.desired_cells=[[12, 3]]"],
     "desired cell (12, 3) is not a free cell of the toy maze square_large"),
    (["--env", "point_maze/u", "--set", "env_options.desired_cells=[[0, 0]]"],
     "desired_cells: cell (0, 0) is not a free cell of maze u"),
    (["--set", "env_options.reward=shaped"], "unknown reward 'shaped'"),
    (["--set", "env_options.success_hold=201"], "shorter than the success hold"),
    (["--set", "sac.exploration=ou"], "sac.exploration must be gaussian or gsde"),
    (["--set", "sac.gsde_redraw_every=0"], "sac.gsde_redraw_every must be >= 1"),
    (["--set", "sac.gsde_resample_every=3"], "no longer read: it counted steps of each env"),
    (["--set", "eval_policy=noisy"], "eval_policy must be deterministic or exploring"),
    (["--set", "sac.hidden=64"], "sac.hidden: expected a list of integers"),
    (["--set", "pcl.adaptive_quantiles=3"], "expected true or false"),
    (["--set", "pcl.q_lower=0.5", "--set", "pcl.q_upper=0.5"], "must be below pcl.q_upper"),
    (["--set", "pcl.mdn.batch_size=9999999"], "pcl.mdn.batch_size must be in"),
    (["--curriculum", "pcl", "--strategy", "greedy"], "pcl.strategy must be"),
    (["--set", "pcl.q_lower=0.9", "--set", "pcl.q_upper=0.5"], "must be below pcl.q_upper"),
    (["--set", "sac.batch_size=9999999"], "larger than replay.capacity"),
    (["--vary", "sac.batch_size=1,2"], "not a traced hyperparameter"),
    (["--vary", "sac.gamma=0.9,1.5"], "sac.gamma must be in [0, 1)"),
    (["--vary", "sac.tau=fast"], "expected NAME=V1,V2,... with numbers"),
    (["--vary", "sac.tau=0.01,0.01"], "values repeat"),
    (["--vary", "sac.tau=0.01", "--vary", "sac.tau=0.02"], "given twice"),
    (["--vary", "sac.learning_rate=1e-3,inf"], "vary.sac.learning_rate: expected a finite"),
    (["--set", "sac.learning_rate=Infinity"], "expected a finite number"),
    (["--set", "sac.learning_rate=nan"], "sac.learning_rate: expected a finite number"),
    (["--set", "env_options.episode_length=1e309"],
     "env_options.episode_length: expected a finite number, got inf"),
    (["--set", "env_options.episode_length=nan"],
     "env_options.episode_length: expected a finite number, got nan"),
    (["--set", "env_options.episode_length=4294967296"], "out of range (JAX's integers"),
    (["--seed", str(2**64)], f"seed: {2**64} is out of range (JAX's integers are 32-bit"),
    (["--seed", str(2**32)], "seed: 4294967296 is out of range"),
    (["--steps", str(2**31)], "steps: 2147483648 is out of range"),
    (["--set", "sac.hidden=[64, 3000000000]"], "sac.hidden: 3000000000 is out of range"),
    (["--set", "sac=5"], "'sac' is a section; set one of its keys"),
    (["--vary", "pcl.q_lower=0.1,0.2"], "has no effect without curriculum pcl"),
    (["--curriculum", "pcl", "--vary", "pcl.beta1=1,2"], "without pcl.strategy multiweighted"),
    (["--curriculum", "pcl", "--vary", "pcl.q_upper=0.5,0.95", "--set", "pcl.q_lower=0.6"],
     "vary combination pcl.q_upper=0.5: pcl.q_lower (0.6) must be below"),
    (["--agent", "ddpg"], "agent must be one of sac, td3, got 'ddpg'"),
    (["--curriculum", "vds", "--set", "vds.ensemble_size=1"], "vds.ensemble_size must be >= 2"),
    (["--curriculum", "vds", "--set", "vds.num_candidates=0"], "vds.num_candidates must be > 0"),
    (["--curriculum", "mega", "--set", "mega.bandwidth=0"], "mega.bandwidth must be > 0"),
    (["--curriculum", "mega", "--set", "mega.bandwidth=-0.1"], "mega.bandwidth must be > 0"),
    (["--curriculum", "mega", "--set", "mega.num_candidates=0"],
     "mega.num_candidates must be > 0"),
    (["--curriculum", "pcl", "--set", "mega.bandwidth=0.2"],
     "mega.bandwidth has no effect without curriculum mega"),
    (["--curriculum", "mega", "--set", "vds.ensemble_size=5"],
     "vds.ensemble_size has no effect without curriculum vds"),
    (["--curriculum", "vds", "--set", "pcl.q_lower=0.1"],
     "pcl.q_lower has no effect without curriculum pcl"),
    (["--curriculum", "pcl", "--vary", "vds.learning_rate=1e-3,3e-4"],
     "has no effect without curriculum vds"),
    (["--curriculum", "mega", "--set", "env_options.reward=dense"],
     "mega.use_cutoff reads the agent's value"),
    (["--curriculum", "mega", "--set", "mega.omega=true", "--set", "mega.omega_samples=0"],
     "mega.omega_samples must be > 0"),
    (["--curriculum", "mega", "--set", "mega.omega_every=100"],
     "mega.omega_every has no effect without mega.omega=true"),
    (["--curriculum", "mega", "--vary", "mega.omega_beta=-3,-1"],
     "mega.omega_beta has no effect without mega.omega"),
    (["--vary", "td3.action_noise=0.1,0.2"], "has no effect without agent td3"),
    (["--agent", "td3", "--vary", "sac.tau=0.01,0.02"], "has no effect without agent sac"),
    (["--agent", "td3", "--set", "td3.policy_delay=0"], "td3.policy_delay must be >= 1"),
    (["--agent", "td3", "--set", "td3.batch_size=9999999"], "larger than replay.capacity"),
    (["--cpu-devices", "0"], "the CPU device count must be >= 1, got 0"),
    (["--seeds", "4", "--cpu-devices", "3"], "3 CPU devices do not divide the 4 runs"),
    # this process's JAX started with one CPU device (conftest)
    (["--seeds", "2", "--cpu-devices", "2"], "2 CPU devices asked for after JAX started with 1"),
])
def test_refusals(runner, tmp_path, args, match):
    refuse(runner, tmp_path, *args, match=match)


def test_malformed_and_unknown_config_files(runner, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = = 3\n")
    refuse(runner, tmp_path, "--config", str(bad), match="malformed config file")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[sac]\nwidth = 3\n")
    refuse(runner, tmp_path, "--config", str(unknown), match="unknown config key 'sac.width'")
    refuse(runner, tmp_path, "--config", str(tmp_path / "missing.toml"),
           match="cannot read config file")


@pytest.mark.parametrize("text, args, match", [
    ("[1, 2]", [], "expected a table of config values, got list [1, 2]"),
    ('"steps"', [], "expected a table of config values, got str"),
    ('{"sac": 5}', [], "sac: expected a table, got 5"),
    ('{"sac": 5}', ["--set", "sac.batch_size=64"], "sac: expected a table, got 5"),
    ('{"pcl": {"mdn": [3]}}', ["--set", "pcl.mdn.hidden=[8]"], "pcl.mdn: expected a table"),
    ('{"seed": 18446744073709551616}', [], "seed: 18446744073709551616 is out of range"),
    ('{"env_options": {"episode_length": NaN}}', [], "env_options.episode_length: expected a "
     "finite number"),
])
def test_config_files_of_the_wrong_shape(runner, tmp_path, text, args, match):
    """Refused with one line before the run folder exists, at any level."""
    file = tmp_path / "config.json"
    file.write_text(text)
    refuse(runner, tmp_path, "--config", str(file), *args, match=match)


def test_vary_in_a_config_file(runner, tmp_path):
    unquoted = tmp_path / "unquoted.toml"
    unquoted.write_text("[vary]\nsac.learning_rate = [1e-3, 3e-4]\n")
    refuse(runner, tmp_path, "--config", str(unquoted), match="quote dotted names in TOML")
    quoted = tmp_path / "quoted.toml"
    quoted.write_text('seeds = 2\ncurriculum = "pcl"\n[pcl]\nq_lower = 0.95\n'
                      '[vary]\n"pcl.q_upper" = [0.97, 0.99]\n"sac.tau" = [0.01, 0.02, 0.03]\n')
    from pcljax.config_files import resolve

    config = resolve(quoted)  # the base q_upper (0.9) is below q_lower, but no run uses it
    assert config.runs == 2 * 2 * 3


def test_non_empty_run_folder_is_kept(runner, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    result = runner.invoke(app, ["train", "--out", str(out)])
    assert result.exit_code == 2 and "not empty" in result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["precious.txt"]


def test_short_run_writes_config_metrics_checkpoint(runner, tmp_path, tiny_overrides):
    out = tmp_path / "run"
    config = tmp_path / "cfg.toml"
    config.write_text("seeds = 2\n[sac]\ngamma = 0.95\n")
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    result = runner.invoke(app, ["train", "--steps", "800", "--out", str(out), "--config",
                                 str(config), "--no-progress", "--vary", "sac.tau=0.005,0.02",
                                 *sets])
    assert result.exit_code == 0, result.output
    resolved = json.loads((out / "config.json").read_text())
    assert resolved["seeds"] == 2 and resolved["sac"]["gamma"] == 0.95
    assert resolved["sac"]["hidden"] == [32, 32]
    assert resolved["vary"] == {"sac.tau": [0.005, 0.02]}
    table = json.loads((out / "runs.json").read_text())
    assert [(r["seed"], r["vary"]["sac.tau"]) for r in table] == [
        (0, 0.005), (1, 0.005), (0, 0.02), (1, 0.02)]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [400, 800]
    for r in records:
        assert len(r["coverage"]) == 4 and r["env_steps_per_s"] > 0
        assert len(r["chosen_goals"]) == 4
        # one outcome per chosen goal, which the training success rate counts too
        assert [len(s) for s in r["chosen_success"]] == [len(g) for g in r["chosen_goals"]]
        assert [np.mean(s) for s in r["chosen_success"]] == pytest.approx(
            r["train_success_rate"])
    from pcljax.plots import coverage_groups

    groups = coverage_groups(out)
    assert [label.split(" ")[-1] for label, _, _ in groups] == ["sac.tau=0.005", "sac.tau=0.02"]
    coverage = [r["coverage"] for r in records]
    for index, (_, steps, values) in enumerate(groups):
        assert list(steps) == [400, 800]
        np.testing.assert_array_equal(values, np.array(coverage)[:, 2 * index:2 * index + 2])
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["800"]
    assert (out / "coverage.png").stat().st_size > 0 and (out / "goals.pdf").exists()
    figures = tmp_path / "figures"
    drawn = runner.invoke(app, ["plot", str(out), str(out), "--out", str(figures)])
    assert drawn.exit_code == 0, drawn.output
    assert (figures / "coverage.pdf").exists()
    # each variant has 2 seeds: IQM curves with bands
    intervals = runner.invoke(app, ["plot", str(out), "--out", str(figures), "--intervals"])
    assert intervals.exit_code == 0, intervals.output
    assert (figures / "coverage-iqm.png").stat().st_size > 0
    not_a_run = runner.invoke(app, ["plot", str(tmp_path)])
    assert not_a_run.exit_code == 2 and "not a run folder" in not_a_run.stderr
    again = runner.invoke(app, ["train", "--steps", "800", "--out", str(out), "--config",
                                str(config), "--no-progress", "--overwrite", *sets])
    assert again.exit_code == 0, again.output


def test_the_toy_maze_trains_and_evaluates_only_goals_in_its_goal_space(runner, tmp_path,
                                                                         tiny_overrides):
    """`pcljax train --env toy_maze` runs; `pcljax eval` measures its desired goals and
    refuses a goal outside the maze (exit 2, one line)."""
    out = tmp_path / "run"
    sets = [a for o in tiny_overrides for a in ("--set", o)]
    trained = runner.invoke(app, ["train", "--env", "toy_maze", "--steps", "400", "--out",
                                  str(out), "--no-progress", *sets])
    assert trained.exit_code == 0, trained.output
    report = runner.invoke(app, ["eval", str(out), "--json"])
    assert report.exit_code == 0, report.output
    goals = np.array(json.loads(report.stdout)["goals"])
    assert goals.shape == (9, 2) and np.all(np.abs(goals - 9) <= 0.25)
    outside = runner.invoke(app, ["eval", str(out), "--goals", "12,3"])
    lines = outside.stderr.strip().splitlines()
    assert outside.exit_code == 2 and len(lines) == 1 and "outside the goal space" in lines[0]


def test_the_config_options_are_the_same_for_train_sweep_and_config_show(runner):
    """Declared once (`cli_options.CONFIG_OPTIONS`): each command takes every one of them."""
    import typer.main

    from pcljax.cli_options import CONFIG_OPTIONS

    commands = typer.main.get_command(app).commands
    for command, skipped in ((commands["train"], set()), (commands["sweep"], {"vary"}),
                             (commands["config"].commands["show"], set())):
        assert set(CONFIG_OPTIONS) - skipped <= {p.name for p in command.params}, command.name
    assert "vary" not in {p.name for p in commands["sweep"].params}
    shown = runner.invoke(app, ["config", "show", "--json", "--agent", "td3", "--seeds", "2"])
    resolved = json.loads(shown.stdout)
    assert resolved["agent"] == "td3" and resolved["seeds"] == 2


@pytest.mark.parametrize("args, match", [
    (["train", "--bogus"], "No such option: --bogus"),
    (["train", "--steps", "abc"], "Invalid value for '--steps'"),
    (["train", "--curriculum"], "Option '--curriculum' requires an argument"),
    (["eval"], "Missing argument 'run'"),
    (["frobnicate"], "No such command 'frobnicate'"),
    (["config", "show", "--nope"], "No such option: --nope"),
])
def test_usage_errors_are_one_line(runner, args, match):
    """As every refusal: one line on stderr naming the help, exit 2."""
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0] and lines[0].endswith("--help"), result.stderr


def test_help_names_every_env_and_sweep_seeds_no_vary(runner):
    import typer.main

    import envs

    commands = typer.main.get_command(app).commands
    env_help = next(p.help for p in commands["train"].params if p.name == "env")
    words = set(re.findall(r"\w+", env_help))
    for name in envs.registered():
        assert name.split("/")[-1] in words, name
    seeds_help = next(p.help for p in commands["sweep"].params if p.name == "seeds")
    assert "--vary" not in seeds_help
