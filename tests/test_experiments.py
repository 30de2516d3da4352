"""The paper-experiment runner (benchmarks/experiments.py): what each setting keeps of a
packaged config, the first-reach statistic, and SIGTERM reaching every child."""

import argparse
import json
import os
import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest

from benchmarks import experiments
from pcljax.config import TrainConfig

CONFIGS = Path(__file__).parent.parent / "pcljax" / "configs"


def test_the_paper_setting_keeps_the_packaged_hyperparameters_and_defaults_drops_them():
    name = "square21-pcl-weighted-adaptive"
    packaged = tomllib.loads((CONFIGS / f"{name}.toml").read_text())
    paper = experiments.experiment_config(name, "paper", seeds=2)
    defaults = experiments.experiment_config(name, "defaults", seeds=2, steps=1000)
    default = TrainConfig()
    assert list(paper.sac.hidden) == packaged["sac"]["hidden"]
    assert paper.pcl.mdn.optimizer == packaged["pcl"]["mdn"]["optimizer"]
    assert tuple(defaults.sac.hidden) == tuple(default.sac.hidden)
    assert defaults.sac.batch_size == default.sac.batch_size
    assert defaults.pcl.mdn.optimizer == default.pcl.mdn.optimizer
    for config in (paper, defaults):  # what defines the experiment stays
        assert config.env == packaged["env"] and config.curriculum == "pcl"
        assert config.pcl.strategy == "weighted" and config.pcl.adaptive_quantiles
        assert config.seeds == 2
    assert paper.steps == packaged["steps"] and defaults.steps == 1000
    with pytest.raises(ValueError, match="unknown setting"):
        experiments.experiment_config(name, "tuned", seeds=1)


@pytest.mark.parametrize("name", experiments.AUTHORS)
def test_the_authors_setting_is_the_paper_setting_plus_the_authors_setup(name):
    """Every experiment has a packaged `<name>-authors` config: the paper's exp_1 values
    laid over the authors' setup (gSDE SAC, no HER, their env, their evaluator)."""
    paper = experiments.experiment_config(name, "paper", seeds=1)
    authors = experiments.experiment_config(name, "authors", seeds=1)
    assert (authors.env, authors.curriculum, authors.sac.hidden, authors.sac.batch_size,
            authors.sac.train_every, authors.pcl) == (
        paper.env, paper.curriculum, paper.sac.hidden, paper.sac.batch_size,
        paper.sac.train_every, paper.pcl)
    assert authors.sac.exploration == "gsde" and authors.replay.her_ratio == 0
    assert (authors.sac.gamma, authors.sac.init_temperature, authors.replay.capacity,
            authors.sac.warmup_steps, authors.sac.warmup_action_repeat) == (
        0.98, 1.0, 30000, 10000, 1)
    assert authors.eval_policy == "exploring" and authors.env_options["eval_attempts"] == 1
    if name.startswith("dc_motor"):
        assert authors.env_options["dynamics"] == "gym_dcmotor"
        assert authors.env_options["success_tolerance"] == 0.025
        assert authors.sac.target_entropy == -1.0
    else:
        assert authors.env_options["goal_noise"] == 0.25
        assert authors.sac.target_entropy == -2.0


def test_first_reach_is_the_first_evaluation_at_the_level_per_seed():
    steps = np.array([5000, 10000, 15000])
    coverage = np.array([[0.1, 0.9, 0.0], [0.95, 0.2, 0.0], [0.3, 1.0, 0.89]])
    assert experiments.first_reach(steps, coverage, 0.9) == [10000, 5000, None]


class FakeChild:
    """A stand-in for a child process: records signals; the first wait raises SIGTERM
    in this process, as `kill PARENT` would."""

    def __init__(self, *args, **kwargs):
        self.signals = []
        FakeChild.made.append(self)

    def send_signal(self, signum):
        self.signals.append(signum)

    def wait(self):
        if not any(child.signals for child in FakeChild.made):
            os.kill(os.getpid(), signal.SIGTERM)
        return 0


def test_run_parallel_passes_sigterm_on_to_every_child(tmp_path, monkeypatch):
    FakeChild.made = []
    monkeypatch.setattr(experiments.subprocess, "Popen", FakeChild)
    before = signal.getsignal(signal.SIGTERM)
    args = argparse.Namespace(out=tmp_path, settings=["defaults"], seeds=1, steps=1000,
                              first_seed=0, only=["dc_motor-uniform", "dc_motor-pcl"])
    experiments.run_parallel(args)
    assert [child.signals for child in FakeChild.made] == [[signal.SIGTERM]] * 2
    assert (tmp_path / "defaults" / "dc_motor-pcl.log").exists()
    assert signal.getsignal(signal.SIGTERM) is before


#: bootstrap resamples of the report tests' intervals (their checks hold at any count)
REPS = 500


def fake_run(folder: Path, seeds: list[int], coverage: list[list[float]], **config) -> Path:
    """A run folder with a config, a run table and one record per evaluation (5k apart)."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"seed": seeds[0], "seeds": len(seeds),
                                                    **config}))
    (folder / "runs.json").write_text(json.dumps(
        [{"run": r, "seed": s, "vary": {}} for r, s in enumerate(seeds)]))
    (folder / "metrics.jsonl").write_text("".join(
        json.dumps({"step": 5000 * (i + 1), "coverage": c}) + "\n"
        for i, c in enumerate(coverage)))
    return folder


def test_report_pools_further_seeds_and_gives_intervals(tmp_path):
    pytest.importorskip("rliable")
    fake_run(tmp_path / "defaults" / "dc_motor-uniform", [0, 1], [[0.1, 0.2], [0.3, 0.4]])
    fake_run(tmp_path / "defaults-more" / "dc_motor-uniform", [2, 3, 4],
             [[0.0, 0.1, 0.2], [0.5, 0.6, 0.75], [0.9, 0.9, 0.9]])
    fake_run(tmp_path / "defaults" / "dc_motor-pcl", [0, 1, 2], [[0.0] * 3, [0.9, 0.8, 1.0]])
    found = experiments.experiments_of(tmp_path, "defaults")
    uniform = found["dc_motor-uniform"]
    # pooled up to the evaluations every folder reached (the first has two)
    assert uniform.seeds == [0, 1, 2, 3, 4] and uniform.steps.tolist() == [5000, 10000]
    np.testing.assert_allclose(uniform.coverage[-1], [0.3, 0.4, 0.5, 0.6, 0.75])
    text = experiments.report(tmp_path, None, reps=REPS)
    assert "| DC motor | dc_motor-uniform | 5 | 10k | 0.510 [" in text
    # final: every PCL seed (0.8-1.0) beats every uniform seed (0.3-0.75); mean over the
    # curve: PCL's 0.45, 0.40, 0.50 against uniform's 0.2, 0.3, 0.25, 0.35, 0.475 wins
    # 4 + 4 + 5 of the 15 pairs
    assert ("| DC motor | dc_motor-pcl | dc_motor-uniform | 10k | 1.000 [1.000, 1.000] | "
            f"{13 / 15:.3f} [") in text


def test_report_compares_every_curriculum_with_uniform_and_pcl_with_the_others(tmp_path):
    pytest.importorskip("rliable")
    fake_run(tmp_path / "defaults" / "dc_motor-uniform", [0, 1], [[0.1, 0.2], [0.3, 0.4]])
    fake_run(tmp_path / "defaults" / "dc_motor-pcl", [0, 1], [[0.0, 0.6], [0.5, 0.9]])
    fake_run(tmp_path / "defaults" / "dc_motor-mega", [0, 1], [[0.4, 0.1], [0.5, 0.2]],
             curriculum="mega")
    text = experiments.report(tmp_path, None, reps=REPS)
    # MEGA: final 0.5 and 0.2 against uniform's 0.3 and 0.4 -> 2 of 4 pairs won
    assert "| DC motor | dc_motor-mega | dc_motor-uniform | 10k | 0.500 [" in text
    # PCL against MEGA: final 0.5, 0.9 against 0.5, 0.2 -> (0.5 + 1 + 1 + 1) / 4; mean
    # coverage 0.25, 0.75 against 0.45, 0.15 -> 3 of 4 pairs won
    assert ("| DC motor | dc_motor-pcl | dc_motor-mega | 10k | 0.875 [" in text
            and f"| {3 / 4:.3f} [" in text.split("dc_motor-pcl | dc_motor-mega")[1])
    # MEGA's mean coverage over evaluations: 0.45 and 0.15, mean 0.300; first step at
    # 0.5: 10k and never
    row = next(line for line in text.splitlines()
               if line.startswith("| DC motor | dc_motor-mega | 2 |"))
    assert "| 0.300 [" in row and "| 10k / - (never) |" in row


def test_pcl_with_uniform_selection_is_compared_with_its_tasks_uniform_baseline():
    """`toy_maze-pcl-uniform` (PCL, uniform selection) ends in "-uniform" but is no
    baseline: it was left out of P(X > uniform) and of PCL's comparisons."""
    assert experiments.uniform_of("toy_maze-pcl-uniform") == "toy_maze-uniform"
    assert not experiments.is_uniform("toy_maze-pcl-uniform")
    assert all(experiments.is_uniform(experiments.uniform_of(name))
               for name in experiments.EXPERIMENTS)


def test_pooling_refuses_a_seed_twice_and_other_configs(tmp_path):
    a = fake_run(tmp_path / "a", [0, 1], [[0.1, 0.2]])
    with pytest.raises(ValueError, match="trained twice"):
        experiments.pool([a, fake_run(tmp_path / "b", [1, 2], [[0.1, 0.2]])])
    with pytest.raises(ValueError, match="more than their seeds"):
        experiments.pool([a, fake_run(tmp_path / "c", [5, 6], [[0.1, 0.2]], steps=9000)])
    # a field the older folder lacks counts as its default
    experiments.pool([a, fake_run(tmp_path / "d", [7], [[0.1]], eval_policy="deterministic")])


def test_the_ranking_orders_a_task_by_mean_coverage_and_names_the_supported_differences(
        tmp_path):
    pytest.importorskip("rliable")
    seeds = [0, 1, 2, 3, 4]
    fake_run(tmp_path / "defaults" / "dc_motor-uniform", seeds, [[0.1, 0.1, 0.2, 0.2, 0.15]] * 2)
    fake_run(tmp_path / "defaults" / "dc_motor-pcl", seeds, [[0.8, 0.9, 0.8, 0.9, 0.85]] * 2)
    fake_run(tmp_path / "defaults" / "dc_motor-mega", seeds, [[0.1, 0.2, 0.2, 0.3, 0.2]] * 2,
             curriculum="mega")
    text = experiments.report(tmp_path, None, reps=REPS)
    table = text.split("ranked by")[1]
    rows = [line.split(" | ")[:2] for line in table.splitlines()
            if line[:3] in ("| 1", "| 2", "| 3")]
    assert rows == [["| 1", "dc_motor-pcl"], ["| 2", "dc_motor-mega"], ["| 3", "dc_motor-uniform"]]
    # MEGA (0.1, 0.2, 0.2, 0.3, 0.2) beats uniform (0.1, 0.1, 0.2, 0.2, 0.15) in 18 of
    # 25 pairs (ties count half): level at 5 seeds a side
    assert "| 2 | dc_motor-mega | 0.200 [" in table and f"| {18 / 25:.3f} [" in table
    verdict = table.split("Of these 6 comparisons")[1]
    for pair in ("dc_motor-pcl > dc_motor-uniform", "dc_motor-pcl > dc_motor-mega"):
        for measure in ("mean coverage", "final coverage"):
            assert f"P({pair}) on {measure} 1.000 [1.000, 1.000]" in verdict
    assert "dc_motor-mega > dc_motor-uniform" not in verdict
    # with fewer seeds than VERDICT_SEEDS a side, no difference is named
    fake_run(tmp_path / "few" / "defaults" / "dc_motor-uniform", [0, 1], [[0.1, 0.2]] * 2)
    fake_run(tmp_path / "few" / "defaults" / "dc_motor-pcl", [0, 1], [[0.8, 0.9]] * 2)
    few = experiments.report(tmp_path / "few", None, reps=REPS).split("ranked by")[1]
    assert "Of these 2 comparisons (2 of them not judged: fewer than 5 seeds a side)" in few
    assert few.rstrip().endswith("by chance): none.")


def test_the_window_table_means_each_seed_from_the_window_on_and_compares_them(tmp_path):
    pytest.importorskip("rliable")
    uniform = [[0.9, 0.9], [0.1, 0.2], [0.3, 0.2], [0.2, 0.4]]
    mega = [[0.0, 0.0], [0.5, 0.1], [0.7, 0.3]]  # one evaluation fewer than uniform
    fake_run(tmp_path / "defaults" / "dc_motor-uniform", [0, 1], uniform)
    fake_run(tmp_path / "defaults" / "dc_motor-mega", [0, 1], mega, curriculum="mega")
    text = experiments.report(tmp_path, None, reps=REPS, window=10000)
    table = text.split("from 10k env steps on")[1]
    # uniform from 10k (evaluations 2-4): 0.2 / 0.267; MEGA (2-3): 0.6 / 0.2
    assert "| dc_motor-uniform | 3 | 20k | 0.200 / 0.267 | 0.233 [" in table
    assert "| dc_motor-mega | 2 | 15k | 0.600 / 0.200 | 0.400 [" in table
    # the pair over the evaluations both reached (10k-15k): MEGA 0.6, 0.2 against
    # uniform 0.2, 0.2 -> 1 + 0.5 + 1 + 0.5 of 4 pairs
    assert "| dc_motor-mega | dc_motor-uniform | 2 | 15k | 0.750 [" in table
    late = experiments.report(tmp_path, None, reps=REPS, window=50000)
    assert "| dc_motor-mega | 0 | - | not reached | - |" in late
    assert "| dc_motor-mega | dc_motor-uniform | 0 | 15k | not reached |" in late
    alone = tmp_path / "alone"
    fake_run(alone / "defaults" / "dc_motor-mega", [0, 1], mega, curriculum="mega")
    text = experiments.report(alone, None, reps=REPS, window=7500)
    assert "from 7.5k env steps on" in text and "No P(X > uniform)" in text


@pytest.mark.parametrize("argv, message", [
    (["--window", "-1"], "--window must be an env step >= 0"),
    (["--window", "10000", "--no-intervals"], "drop --no-intervals")])
def test_the_window_is_refused_with_one_line(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setattr("sys.argv", ["experiments", "report", str(tmp_path), *argv])
    with pytest.raises(SystemExit) as stop:
        experiments.main()
    assert stop.value.code == 2 and message in capsys.readouterr().err
