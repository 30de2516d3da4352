"""Hyperparameter search as the paper did it: Optuna's TPE over its bounds table, the
objective being a trial's final coverage (mean over its seeds).

Trials are asked `batch` at a time (ask/tell). Those that differ only in traced
hyperparameters (`config.TRACED`) share one compiled program and train as one vmapped
batch; a trial that changes a shape (layer widths, mixtures, batch sizes, ...) gets a
program of its own. After every evaluation each trial reports its coverage, and the
pruner stops hopeless ones: their runs leave the batch, which goes on without them.

The study lives in an Optuna storage (an RDB URL such as `sqlite:///sweep.db`, the
default, or `journal:PATH`, a journal file), so several processes or machines can work
on one study and a stopped sweep continues where it was. A trial that was running when
its process died is retried once its heartbeat is stale.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pcljax.config import (
    TRACED,
    ConfigError,
    TrainConfig,
    apply_overrides,
    from_dict,
    hyperparameters,
    to_dict,
    validate,
)
from pcljax.trainer import make_train, run_keys

#: seconds between a running trial's heartbeats, and the age at which a running trial
#: counts as abandoned (its process died) and is retried
HEARTBEAT_SECONDS = 30.0
STALE_SECONDS = 300.0


@dataclass(frozen=True)
class Param:
    """One searched hyperparameter: a dotted config name and its bounds. `layers`: the
    name is a list of layer widths, its length one of `layers`, each width in bounds."""

    name: str
    low: float
    high: float
    integer: bool = False
    log: bool = False
    layers: tuple[int, ...] = ()

    def acts_in(self, config: TrainConfig) -> bool:
        """Whether the value changes anything under `config`'s static choices."""
        if self.name.startswith("pcl.beta"):
            return config.curriculum == "pcl" and config.pcl.strategy == "multiweighted"
        return not self.name.startswith("pcl.") or config.curriculum == "pcl"

    @property
    def traced(self) -> bool:
        return self.name in TRACED

    def suggest(self, trial):
        """The trial's value (layer widths: a list)."""
        if self.layers:
            count = trial.suggest_categorical(f"{self.name}.layers", list(self.layers))
            return [trial.suggest_int(f"{self.name}.{i}", int(self.low), int(self.high))
                    for i in range(count)]
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)


#: the paper's appendix "Hyperparameter Bounds"
PAPER_SPACE = (
    Param("pcl.mdn.train_every", 2, 10, integer=True),
    Param("pcl.mdn.num_mixtures", 6, 12, integer=True),
    Param("pcl.mdn.hidden", 64, 1024, layers=(3, 4)),
    Param("pcl.mdn.learning_rate", 1e-4, 1.0, log=True),
    Param("pcl.mdn.lambda1", 0.85, 2.0),
    Param("pcl.mdn.lambda2", 0.1, 0.5),
    Param("pcl.mdn.lambda3", 0.85, 2.0),
    Param("pcl.beta1", 0.0, 2.0),
    Param("pcl.beta2", 0.0, 2.0),
    Param("pcl.beta3", 0.0, 2.0),
    Param("pcl.num_samples", 800, 1200, integer=True),
    Param("pcl.q_lower", 0.01, 0.6),
    Param("pcl.q_upper", 0.61, 1.0),
    Param("pcl.mdn.batch_size", 128, 1024, integer=True),
    Param("sac.train_every", 6, 16, integer=True),
    Param("sac.batch_size", 700, 1000, integer=True),
    Param("sac.hidden", 100, 800, layers=(3, 4)),
    Param("sac.learning_rate", 4e-6, 1e-3, log=True),
)
#: "paper": the whole table; "traced": only its traced values, so that every trial of a
#: batch shares one compiled program (shapes stay those of the base config)
SPACES = ("paper", "traced")


def search_space(config: TrainConfig, space: str = "paper") -> list[Param]:
    """The parameters of `space` that act under the base `config`."""
    if space not in SPACES:
        raise ConfigError(f"unknown search space {space!r}; choose from {', '.join(SPACES)}")
    return [p for p in PAPER_SPACE if p.acts_in(config) and (space == "paper" or p.traced)]


def trial_config(base: TrainConfig, values: dict) -> TrainConfig:
    """`base` with a trial's values (dotted names) set, validated."""
    data = apply_overrides(to_dict(base), [f"{k}={json.dumps(v)}" for k, v in values.items()])
    return validate(from_dict(data))


def shape_key(config: TrainConfig) -> str:
    """What a compiled program depends on: the config without its traced values."""
    data = to_dict(config)
    for name in TRACED:
        *sections, key = name.split(".")
        node = data
        for section in sections:
            node = node[section]
        node.pop(key)
    return json.dumps(data, sort_keys=True)


# ----------------------------------------------------------------------- storage
def open_storage(url: str):
    """An Optuna storage: an RDB URL (`sqlite:///sweep.db`, `postgresql://...`) or
    `journal:PATH` (a journal file, for file systems several machines share)."""
    import optuna

    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(url.removeprefix("journal:")))
    if "://" not in url:
        raise ConfigError(f"storage {url!r} is neither an RDB URL (sqlite:///sweep.db, "
                          "postgresql://...) nor journal:PATH")
    try:
        return optuna.storages.RDBStorage(url)
    except Exception as error:  # noqa: BLE001 - SQLAlchemy's many errors: report, refuse
        raise ConfigError(f"cannot open storage {url}: {error}") from None


def open_study(name: str, storage_url: str, base: TrainConfig, space: str, pruning: bool,
               sampler_seed: int | None = None):
    """Create study `name` or load it; a loaded study must have the same base config and
    space. TPE with a constant liar (trials asked together get distinct suggestions);
    median pruning once 5 trials have finished, from a quarter of the run on (early
    coverage is near zero and says little)."""
    import optuna

    storage = open_storage(storage_url)
    sampler = optuna.samplers.TPESampler(seed=sampler_seed, constant_liar=True)
    pruner = (optuna.pruners.MedianPruner(n_startup_trials=5,
                                             n_warmup_steps=base.steps // 4)
              if pruning else optuna.pruners.NopPruner())
    study = optuna.create_study(study_name=name, storage=storage, sampler=sampler,
                                pruner=pruner, direction="maximize", load_if_exists=True)
    setup = {"base_config": to_dict(base), "space": space}
    for key, value in setup.items():
        stored = study.user_attrs.get(key)
        if stored is None:
            study.set_user_attr(key, value)
        elif stored != value:
            raise ConfigError(f"study {name!r} in {storage_url} was made with another "
                              f"{key.replace('_', ' ')}; give another --study name")
    return study


def retry_abandoned(study, now: float | None = None) -> int:
    """Fail the running trials whose heartbeat is older than `STALE_SECONDS` (their
    process died) and queue their values again; return how many."""
    from optuna.trial import TrialState

    now = time.time() if now is None else now
    retried = 0
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = trial.user_attrs.get("heartbeat", trial.datetime_start.timestamp())
        if now - beat > STALE_SECONDS:
            study.tell(trial.number, state=TrialState.FAIL)
            study.enqueue_trial(trial.params, user_attrs={"retry_of": trial.number})
            retried += 1
    return retried


@contextlib.contextmanager
def heartbeats(trials: list) -> Iterator[set[int]]:
    """Record a heartbeat on each of `trials` every `HEARTBEAT_SECONDS` meanwhile; yields
    the set of trial numbers already told (no more heartbeats for those)."""
    stop = threading.Event()

    def beat() -> None:
        while True:
            for trial in trials:
                if trial.number not in finished:
                    trial.set_user_attr("heartbeat", time.time())
            if stop.wait(HEARTBEAT_SECONDS):
                return

    finished: set[int] = set()
    beat_thread = threading.Thread(target=beat, daemon=True)
    beat_thread.start()
    try:
        yield finished
    finally:
        stop.set()
        beat_thread.join()


def finished_trials(study) -> int:
    """Trials that count towards `trials`: complete or pruned."""
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False,
                                states=(TrialState.COMPLETE, TrialState.PRUNED)))


# ---------------------------------------------------------------------- training
def take_runs(tree, runs: int, keep: np.ndarray):
    """The runs `keep` of a pytree whose leaves lead with the run axis."""
    return jax.tree.map(lambda x: x[keep] if getattr(x, "ndim", 0) and x.shape[0] == runs
                        else x, tree)


def batch_inputs(configs: list[TrainConfig]) -> tuple[jax.Array, dict]:
    """(PRNG keys, traced hyperparameters) of a batch of trials that share one program:
    `seeds` runs per trial, trial-major, every trial on the same seeds (as `vary`)."""
    seeds = configs[0].seeds
    hp = jax.tree.map(lambda *v: jnp.repeat(jnp.stack(v), seeds),
                      *[hyperparameters(c) for c in configs])
    return jnp.tile(run_keys(configs[0]), len(configs)), hp


def train_group(study, trials: list, configs: list[TrainConfig],
                log: Callable[[str], None], stop: threading.Event) -> set[int]:
    """Train trials that share one compiled program as one vmapped batch (each with the
    base config's seeds), report coverage to the study after every evaluation and tell
    it each trial's end: pruned, failed (non-finite) or its final coverage. Returns the
    numbers of the trials told (all, unless `stop` ended the batch early)."""
    from optuna.trial import TrialState

    from pcljax.runner import divergence

    config = configs[0]
    seeds = config.seeds
    trainer = make_train(config)
    keys, hp = batch_inputs(configs)
    state = jax.jit(trainer.init)(keys, hp)
    chunk = jax.jit(trainer.chunk, static_argnums=2)
    alive = list(range(len(trials)))  # trial indices still in the batch, in run order
    curves: dict[int, list] = {i: [] for i in alive}
    step = 0
    with heartbeats(trials) as finished:

        def end(i: int, **outcome) -> None:
            trial = trials[i]
            trial.set_user_attr("coverage", curves[i])
            study.tell(trial, **outcome)
            finished.add(trial.number)

        for n in trainer.chunk_sizes():
            if stop.is_set():
                break
            state, summary = chunk(state, hp, n)
            summary = jax.device_get(summary)
            step += n * config.num_envs
            coverage = np.asarray(summary["coverage"]).reshape(len(alive), seeds)
            leaving = []
            for row, i in enumerate(alive):
                runs = slice(row * seeds, (row + 1) * seeds)
                bad = divergence({"first_nonfinite": {
                    name: np.atleast_1d(v)[runs]
                    for name, v in summary["first_nonfinite"].items()}})
                value = float(coverage[row].mean())
                curves[i].append([step, value])
                if bad is not None:
                    trials[i].set_user_attr("diverged", bad)
                    end(i, state=TrialState.FAIL)
                    log(f"trial {trials[i].number}: non-finite {bad}; failed")
                    leaving.append(row)
                    continue
                trials[i].report(value, step)
                if step < config.steps and trials[i].should_prune():
                    end(i, state=TrialState.PRUNED)
                    log(f"trial {trials[i].number}: pruned at env step {step} "
                        f"(coverage {value:.3f})")
                    leaving.append(row)
            if leaving:
                keep_rows = [r for r in range(len(alive)) if r not in leaving]
                keep = np.concatenate([np.arange(r * seeds, (r + 1) * seeds)
                                       for r in keep_rows]) if keep_rows else np.array([], int)
                total = len(alive) * seeds
                alive = [alive[r] for r in keep_rows]
                if not alive:
                    break
                state, hp = take_runs(state, total, keep), take_runs(hp, total, keep)
        for i in alive:
            if step >= config.steps:
                end(i, values=curves[i][-1][1])
                log(f"trial {trials[i].number}: coverage {curves[i][-1][1]:.3f}")
        return set(finished)


def sweep(base: TrainConfig, study, trials: int, batch: int = 4, space: str = "paper",
          log: Callable[[str], None] = print, stop: threading.Event | None = None) -> int:
    """Ask and train trials `batch` at a time until the study holds `trials` complete or
    pruned ones (or `stop` is set; the interrupted trials are queued again). Returns
    the number of trials this call finished."""
    from optuna.trial import TrialState

    if base.vary:
        raise ConfigError("a sweep chooses the hyperparameters itself: drop vary")
    if trials < 1 or batch < 1:
        raise ConfigError(f"trials and batch must be >= 1, got {trials} and {batch}")
    stop = stop or threading.Event()
    params = search_space(base, space)
    retried = retry_abandoned(study)
    if retried:
        log(f"{retried} abandoned trial(s) queued again")
    done_before = finished_trials(study)
    while not stop.is_set():
        running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
        wanted = min(batch, trials - finished_trials(study) - running)
        if wanted <= 0:
            break
        asked = [study.ask() for _ in range(wanted)]
        groups: dict[str, list] = {}
        for trial in asked:
            values = {p.name: p.suggest(trial) for p in params}
            try:
                config = trial_config(base, values)
            except ConfigError as error:  # a combination the bounds allow but cannot run
                trial.set_user_attr("invalid", str(error))
                study.tell(trial, state=TrialState.FAIL)
                log(f"trial {trial.number}: {error}; failed")
                continue
            groups.setdefault(shape_key(config), []).append((trial, config))
        for members in groups.values():
            ours, configs = zip(*members, strict=True)
            told: set[int] = set()
            try:
                if not stop.is_set():
                    log(f"training trial(s) {', '.join(str(t.number) for t in ours)} as "
                        f"one batch of {len(ours) * base.seeds} run(s)")
                    told = train_group(study, list(ours), list(configs), log, stop)
            finally:  # trials stopped before their end are queued again
                _requeue(study, [t for t in ours if t.number not in told])
    return finished_trials(study) - done_before


def _requeue(study, trials: list) -> None:
    """Fail the running `trials` (stopped before their end) and queue their values again."""
    from optuna.trial import TrialState

    for trial in trials:
        study.tell(trial, state=TrialState.FAIL)
        study.enqueue_trial(trial.params, user_attrs={"retry_of": trial.number})


def best_overrides(study) -> list[str]:
    """`--set` overrides that reproduce the best trial's values."""
    values: dict = {}
    params = study.best_trial.params
    for name, value in params.items():
        stem, _, index = name.rpartition(".")
        if index == "layers":
            values[stem] = [params[f"{stem}.{i}"] for i in range(value)]
        elif not (index.isdigit() and f"{stem}.layers" in params):
            values[name] = value
    return [f"{name}={json.dumps(v)}" for name, v in values.items()]

