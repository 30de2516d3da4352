"""`pcljax sweep`: Optuna studies in a storage, batched trials, pruning, resuming."""

import importlib.util
import json
import threading
import time
import types

import jax
import numpy as np
import optuna
import pytest
from optuna.trial import TrialState
from typer.testing import CliRunner

from pcljax import studies, sweep
from pcljax.cli import app
from pcljax.config_fields import ConfigError
from pcljax.config_files import resolve
from pcljax.runs import run_keys, stack_hyperparameters, trial_batch
from pcljax.traced import hyperparameters

# 2 evaluations per trial (at 400 and 800 env steps)
STEPS = 800


@pytest.fixture(scope="module")
def base(tiny_overrides):
    return resolve(overrides=tiny_overrides, steps=STEPS, seeds=2)


def storage_url(tmp_path):
    return f"sqlite:///{tmp_path / 'sweep.db'}"


def states(study):
    return [t.state for t in study.get_trials(deepcopy=False)]


def test_sweep_runs_resumes_and_stops_at_its_trial_count(base, tmp_path):
    """2 trials, one finished per call: the second call reopens the study from its
    SQLite file and adds one; a third call has nothing left to do."""
    url = storage_url(tmp_path)
    study = studies.open_study("s", url, base, "traced", pruning=True, sampler_seed=0)
    assert sweep.sweep(base, study, trials=1, batch=2, space="traced", log=lambda _: None) == 1
    reopened = studies.open_study("s", url, base, "traced", pruning=True)
    assert sweep.sweep(base, reopened, trials=2, batch=2, space="traced",
                       log=lambda _: None) == 1
    assert sweep.sweep(base, reopened, trials=2, batch=2, space="traced",
                       log=lambda _: None) == 0
    trials = reopened.get_trials()
    assert states(reopened) == [TrialState.COMPLETE] * 2
    for trial in trials:
        curve = trial.user_attrs["coverage"]
        assert [step for step, _ in curve] == [400, 800]
        assert trial.value == curve[-1][1] and 0 <= trial.value <= 1
        # every traced value of the uniform curriculum's space, within its bounds
        assert set(trial.params) == {"sac.learning_rate"}
        assert 4e-6 <= trial.params["sac.learning_rate"] <= 1e-3
    assert trials[0].params != trials[1].params


def test_stopped_trials_are_queued_again_with_their_values(base, tmp_path):
    study = studies.open_study("s", storage_url(tmp_path), base, "traced", pruning=False,
                             sampler_seed=1)
    stop = threading.Event()
    sweep.sweep(base, study, trials=2, batch=2, space="traced",
                log=lambda line: stop.set(), stop=stop)  # stops before the first chunk
    stopped = study.get_trials()
    assert states(study) == [TrialState.FAIL, TrialState.FAIL, TrialState.WAITING,
                             TrialState.WAITING]
    assert sweep.sweep(base, study, trials=2, batch=2, space="traced", log=lambda _: None) == 2
    retried = [t for t in study.get_trials() if t.state == TrialState.COMPLETE]
    assert [t.params for t in retried] == [t.params for t in stopped[:2]]
    assert [t.user_attrs["retry_of"] for t in retried] == [0, 1]


def test_abandoned_trials_are_retried_once_their_heartbeat_is_stale(base, tmp_path):
    study = studies.open_study("s", storage_url(tmp_path), base, "traced", pruning=False)
    dead, alive = study.ask(), study.ask()
    for trial, beat in ((dead, time.time() - studies.STALE_SECONDS - 5), (alive, time.time())):
        trial.suggest_float("sac.learning_rate", 4e-6, 1e-3, log=True)
        trial.set_user_attr("heartbeat", beat)
    assert studies.retry_abandoned(study) == 1
    assert states(study) == [TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING]
    retry = study.ask()  # the queued trial, suggesting the dead one's value
    assert retry.suggest_float("sac.learning_rate", 4e-6, 1e-3, log=True) == \
        dead.params["sac.learning_rate"]
    assert retry.user_attrs["retry_of"] == dead.number


class PruneNumber(optuna.pruners.BasePruner):
    """Prunes trial `number` at its first report, nothing else."""

    def __init__(self, number):
        self.number = number

    def prune(self, study, trial):
        return trial.number == self.number


def fake_program(diverging_run=None):
    """A stand-in training program whose coverage of each run is its SAC learning rate x
    1000 (so a curve tells which trial's runs it came from); `diverging_run` turns
    non-finite in the first chunk."""

    def chunk(state, hp):
        runs = state["runs"]
        bad = np.zeros(len(runs), int)
        if diverging_run is not None and state["chunks"] == 0:
            bad[list(runs).index(diverging_run)] = 7
        summary = {"coverage": np.asarray(hp["sac"]["learning_rate"]) * 1000,
                   "first_nonfinite": {"sac actor_loss": bad}}
        return {"runs": runs, "chunks": state["chunks"] + 1}, summary

    trainer = types.SimpleNamespace(chunk_sizes=lambda: [200] * 4,
                                    config=types.SimpleNamespace(num_envs=1))
    return types.SimpleNamespace(
        trainer=trainer, init=lambda keys, hp: {"runs": np.arange(len(keys)), "chunks": 0},
        compiled=lambda state, hp, iterations, evaluate=True: chunk)


@pytest.mark.parametrize("pruned, diverging_run", [(1, None), (None, 0), (2, 3)])
def test_batch_compaction_keeps_each_trial_on_its_own_runs(base, pruned, diverging_run):
    """Trials leave a batch (pruned, or a run non-finite); each remaining trial's
    reports still come from its own runs (2 seeds each)."""
    import dataclasses

    config = dataclasses.replace(base, steps=800)
    study = optuna.create_study(direction="maximize", pruner=PruneNumber(pruned))
    rates = [1e-4, 2e-4, 3e-4]
    configs = [sweep.trial_config(config, {"sac.learning_rate": r}) for r in rates]
    with sweep.AskedTrials(study, [study.ask() for _ in rates]) as asked:
        sweep.train_group(asked, fake_program(diverging_run), asked.trials, configs,
                          lambda _: None, threading.Event())
    gone = {pruned, None if diverging_run is None else diverging_run // 2} - {None}
    for trial, rate in zip(study.get_trials(), rates, strict=True):
        own = pytest.approx(rate * 1000, rel=1e-5)
        if trial.number in gone:
            assert trial.state in (TrialState.PRUNED, TrialState.FAIL)
            assert [v for _, v in trial.user_attrs["coverage"]] == [own]
        else:
            assert trial.state == TrialState.COMPLETE and trial.value == own
            assert list(trial.intermediate_values.values()) == [own] * 4
    if diverging_run is not None:
        assert "of seed" in study.get_trials()[diverging_run // 2].user_attrs["diverged"]


def test_diverged_trial_fails_and_leaves_the_batch(base, tmp_path):
    study = optuna.create_study(storage=storage_url(tmp_path), direction="maximize")
    study.enqueue_trial({"sac.learning_rate": 1e30})  # outside the bounds, as asked
    study.enqueue_trial({"sac.learning_rate": 1e-3})
    with pytest.warns(UserWarning, match="out of range"):
        sweep.sweep(base, study, trials=2, batch=2, space="traced", log=lambda _: None)
    diverged, sound, third = study.get_trials()  # a failure does not count: a third ran
    assert diverged.state == TrialState.FAIL
    assert diverged.user_attrs["diverged"].startswith("sac ")
    assert sound.state == third.state == TrialState.COMPLETE
    assert len(sound.user_attrs["coverage"]) == 2


def test_a_batch_of_trials_is_laid_out_like_vary(base, tiny_overrides):
    """Run r of a batch: trial r // seeds, seed r % seeds, as `vary` lays out its runs
    (whose runs train like separate ones, tests/test_pcl.py)."""
    rates = [3e-4, 1e-3, 2e-3]
    configs = [sweep.trial_config(base, {"sac.learning_rate": r}) for r in rates]
    keys, hp = trial_batch(configs)
    varied = resolve(overrides=[*tiny_overrides, f"vary.sac.learning_rate={json.dumps(rates)}"],
                     steps=STEPS, seeds=2)
    expected = stack_hyperparameters(varied)
    assert jax.tree.structure(hp) == jax.tree.structure(expected)
    # an unset floor (constant learning rate) is NaN in both
    assert all(np.array_equal(a, b, equal_nan=True)
               for a, b in zip(jax.tree.leaves(hp), jax.tree.leaves(expected), strict=True))
    assert (jax.random.key_data(keys) == jax.random.key_data(run_keys(varied))).all()


def test_search_space_follows_the_paper_table_and_the_config():
    uniform = resolve(curriculum="uniform")
    names = [p.name for p in sweep.search_space(uniform)]
    assert names == ["sac.train_every", "sac.batch_size", "sac.hidden", "sac.learning_rate"]
    multi = resolve(curriculum="pcl", overrides=["pcl.strategy=multiweighted"])
    paper = {p.name for p in sweep.search_space(multi)}
    assert len(paper) == 18 and {"pcl.beta1", "pcl.mdn.hidden", "pcl.q_upper"} <= paper
    assert "pcl.beta1" not in {p.name for p in sweep.search_space(resolve(curriculum="pcl"))}
    traced = sweep.search_space(multi, "traced")
    assert all(p.traced for p in traced) and len(traced) == 10
    with pytest.raises(ConfigError, match="unknown search space"):
        sweep.search_space(multi, "all")


def test_shape_key_separates_programs_and_best_overrides_reproduce_a_trial():
    pcl = resolve(curriculum="pcl")
    study = optuna.create_study(direction="maximize")
    trial = study.ask()
    values = {p.name: p.suggest(trial) for p in sweep.search_space(pcl)}
    config = sweep.trial_config(pcl, values)
    assert len(config.sac.hidden) in (3, 4) and all(100 <= w <= 800 for w in config.sac.hidden)
    assert 0.61 <= config.pcl.q_upper <= 1 and 6 <= config.pcl.mdn.num_mixtures <= 12
    study.tell(trial, 0.5)
    overrides = sweep.best_overrides(study)
    assert resolve(curriculum="pcl", overrides=overrides) == config
    traced_only = sweep.trial_config(pcl, {"sac.learning_rate": 1e-4, "pcl.q_lower": 0.3})
    assert sweep.shape_key(traced_only) == sweep.shape_key(pcl)
    assert hyperparameters(traced_only) != hyperparameters(pcl)
    assert sweep.shape_key(config) != sweep.shape_key(pcl)


def test_study_refuses_another_base_config_or_storage(base, tmp_path):
    url = storage_url(tmp_path)
    studies.open_study("s", url, base, "traced", pruning=True)
    other = resolve(overrides=["sac.tau=0.01"], steps=STEPS)
    with pytest.raises(ConfigError, match="another base config"):
        studies.open_study("s", url, other, "traced", pruning=True)
    with pytest.raises(ConfigError, match="another space"):
        studies.open_study("s", url, base, "paper", pruning=True)
    with pytest.raises(ConfigError, match="neither an RDB URL"):
        studies.open_storage(str(tmp_path / "sweep.db"))
    # a driver that is not installed (psycopg2: the postgres extra brings psycopg 3)
    if importlib.util.find_spec("psycopg2") is None:
        with pytest.raises(ConfigError, match=r"storage postgresql\+psycopg2://u:\*\*\*@h/db: "
                           r"its database driver is not installed \(PostgreSQL: pip install"):
            studies.open_storage("postgresql+psycopg2://u:secret@h/db")
    assert studies.shown("postgresql+psycopg://u:secret@h:5432/db") == \
        "postgresql+psycopg://u:***@h:5432/db"


def test_cli_sweep_on_a_journal_file(tmp_path, tiny_overrides):
    journal = tmp_path / "sweep.log"
    args = ["sweep", "--storage", f"journal:{journal}", "--trials", "2", "--space", "traced",
            "--steps", str(STEPS), "--seeds", "2", "--sampler-seed", "0",
            *[item for o in tiny_overrides for item in ("--set", o)]]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "best: trial" in result.output and "--set 'sac.learning_rate=" in result.output
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and "2 of 2 trials finished" in again.output
    study = optuna.load_study(study_name="pcljax", storage=studies.open_storage(
        f"journal:{journal}"))
    assert states(study) == [TrialState.COMPLETE] * 2
    assert json.loads(json.dumps(study.user_attrs["base_config"]))["steps"] == STEPS
    refused = CliRunner().invoke(app, ["sweep", "--storage", "nowhere", "--steps", "800"])
    assert refused.exit_code == 2 and "neither an RDB URL" in refused.output
    for stale in ("0", "-5", "inf"):
        refused = CliRunner().invoke(app, ["sweep", "--storage", f"journal:{journal}",
                                           "--stale-after", stale])
        assert refused.exit_code == 2, refused.output
        assert "stale-after must be a positive number of seconds" in refused.stderr


def test_traced_values_are_those_declared_on_their_fields():
    """`TRACED`, the `hp` tree, the `--vary` conditions and the sweep's acts-in rule all
    come from the `traced(...)` declarations of the config fields."""
    import dataclasses

    from pcljax import config_agents as agents
    from pcljax import config_curricula as curricula
    from pcljax import traced

    declared = []
    for section in (agents.SACConfig, agents.TD3Config, agents.ReplayConfig,
                    curricula.PCLConfig, curricula.MDNConfig, curricula.MEGAConfig,
                    curricula.VDSConfig):
        declared += [f.name for f in dataclasses.fields(section) if f.metadata.get("traced")]
    assert sorted(name.rsplit(".", 1)[1] for name in traced.TRACED) == sorted(declared)
    base = resolve(curriculum="pcl", overrides=['pcl.strategy="multiweighted"'])
    hp = traced.hyperparameters(base)
    assert sorted(f"{group}.{key}" for group, values in hp.items() for key in values) == \
        sorted(".".join(name.split(".")[-2:]) for name in traced.TRACED)
    assert float(hp["td3"]["target_noise"]) == pytest.approx(base.td3.target_noise)
    assert traced.inactive_reason(base, "pcl.beta1") is None
    assert traced.inactive_reason(base, "pcl.alpha") == "pcl.adaptive_quantiles"
    assert traced.inactive_reason(base, "td3.tau") == "agent td3"
    assert traced.inactive_reason(resolve(), "pcl.mdn.train_every") == "curriculum pcl"
    assert sweep.Param("pcl.mdn.train_every", 2, 10).acts_in(base)
    assert not sweep.Param("pcl.beta1", 0, 2).acts_in(resolve(curriculum="pcl"))
    noisier = dataclasses.replace(base, td3=dataclasses.replace(base.td3, action_noise=0.3))
    assert sweep.shape_key(noisier) == sweep.shape_key(base)
