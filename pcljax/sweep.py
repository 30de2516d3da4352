"""Hyperparameter search as the paper did it: Optuna's TPE over its bounds table, the
objective being a trial's final coverage (mean over its seeds).

Trials are asked `batch` at a time (ask/tell). Those that differ only in traced
hyperparameters (`config.TRACED`) share one compiled program and train as one vmapped
batch; a trial that changes a shape (layer widths, mixtures, batch sizes, ...) gets a
program of its own. After every evaluation each trial reports its coverage, and the
pruner stops hopeless ones: their runs leave the batch, which goes on without them.

The study lives in an Optuna storage (an RDB URL such as `sqlite:///pcljax-sweep.db`, the
CLI's default, or `journal:PATH`, a journal file), so several processes or machines can work
on one study and a stopped sweep continues where it was; workers started together on a
new storage create it and the study once (`studies.open_study` retries a creation another
worker won). A worker returns when the study has its trials, waiting for those that
run in other workers. A trial that was running when its process died is queued again
(by any worker, before it asks for more trials) once its heartbeat is `stale_after`
seconds old (`STALE_SECONDS` by default; heartbeats come every tenth of it).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pcljax.agent import acts_randomly, averages_actor
from pcljax.config import TrainConfig
from pcljax.config_fields import ConfigError
from pcljax.config_files import apply_overrides, from_dict, to_dict, validate
from pcljax.loop import ChunkResult, Program, drive
from pcljax.runs import shard_runs, trial_batch, trial_runs
from pcljax.studies import STALE_SECONDS, finished_trials, retry_abandoned
from pcljax.summary import divergence
from pcljax.traced import TRACED, inactive_reason
from pcljax.trainer import make_train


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
        """Whether the value changes anything under `config`'s static choices (the
        conditions its config field declares)."""
        return inactive_reason(config, self.name) is None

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


#: the paper's appendix "Hyperparameter Bounds" (its SAC rows as "agent.": the section
#: of the agent in use)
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
    Param("agent.train_every", 6, 16, integer=True),
    Param("agent.batch_size", 700, 1000, integer=True),
    Param("agent.hidden", 100, 800, layers=(3, 4)),
    Param("agent.learning_rate", 4e-6, 1e-3, log=True),
)
#: "paper": the whole table; "traced": only its traced values, so that every trial of a
#: batch shares one compiled program (shapes stay those of the base config)
SPACES = ("paper", "traced")


def search_space(config: TrainConfig, space: str = "paper") -> list[Param]:
    """The parameters of `space` that act under the base `config` ("agent." names: the
    section of the agent in use)."""
    if space not in SPACES:
        raise ConfigError(f"unknown search space {space!r}; choose from {', '.join(SPACES)}")
    params = [dataclasses.replace(p, name=p.name.replace("agent.", f"{config.agent}.", 1))
              for p in PAPER_SPACE]
    return [p for p in params if p.acts_in(config) and (space == "paper" or p.traced)]


def trial_config(base: TrainConfig, values: dict) -> TrainConfig:
    """`base` with a trial's values (dotted names) set, validated."""
    data = apply_overrides(to_dict(base), [f"{k}={json.dumps(v)}" for k, v in values.items()])
    return validate(from_dict(data))


def shape_key(config: TrainConfig) -> str:
    """What a compiled program depends on: the config without its traced values, but
    with the static choices that traced values make (an actor average kept, random
    actions drawn)."""
    data = to_dict(config)
    data["static choices"] = [averages_actor(config), acts_randomly(config)]
    for name in TRACED:
        *sections, key = name.split(".")
        node = data
        for section in sections:
            node = node[section]
        node.pop(key)
    return json.dumps(data, sort_keys=True)


class AskedTrials:
    """The trials one worker asked for: heartbeats on those not yet told (a thread,
    every `heartbeat` seconds), one `tell` each, and on leaving, the untold ones failed
    and queued again with their values (they were stopped or broke off)."""

    def __init__(self, study, trials: list, heartbeat: float = STALE_SECONDS / 10):
        self.study, self.trials, self.heartbeat = study, trials, heartbeat
        self.told: set[int] = set()
        self.counted = 0  # complete or pruned, told by this worker
        self.lock = threading.Lock()
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while True:
            for trial in self.trials:
                with self.lock:
                    if trial.number in self.told:
                        continue
                    try:
                        trial.set_user_attr("heartbeat", time.time())
                    except (ValueError, RuntimeError):  # finished by a peer's retry
                        self.told.add(trial.number)
            if self.stopped.wait(self.heartbeat):
                return

    def tell(self, trial, **outcome) -> None:
        from optuna.trial import TrialState

        with self.lock:
            self.told.add(trial.number)
            self.study.tell(trial, **outcome)
        if outcome.get("state", TrialState.COMPLETE) in (TrialState.COMPLETE,
                                                         TrialState.PRUNED):
            self.counted += 1

    def __enter__(self) -> AskedTrials:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        from optuna.trial import TrialState

        self.stopped.set()
        self.thread.join()
        for trial in self.trials:
            if trial.number not in self.told:
                self.told.add(trial.number)
                self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
                self.study.enqueue_trial(trial.params, user_attrs={"retry_of": trial.number})


# ---------------------------------------------------------------------- training
def train_group(asked: AskedTrials, program: Program, trials: list,
                configs: list[TrainConfig], log: Callable[[str], None],
                stop: threading.Event) -> None:
    """Train trials that share `program` as one vmapped batch (each with the base
    config's seeds; the runs split over the local devices as `train` splits seeds),
    report coverage after every evaluation and tell each trial's end: pruned, failed
    (non-finite) or its final coverage. Trials still running when `stop` ends the batch
    early are left untold."""
    from optuna.trial import TrialState

    config = configs[0]
    seeds = config.seeds
    keys, hp = trial_batch(configs)
    runs = len(configs) * seeds
    state = program.init(shard_runs(keys, runs), shard_runs(hp, runs))
    alive = list(range(len(trials)))  # trial indices still in the batch, in run order
    curves: dict[int, list] = {i: [] for i in alive}

    def end(i: int, **outcome) -> None:
        trials[i].set_user_attr("coverage", curves[i])
        asked.tell(trials[i], **outcome)

    def judge(chunk: ChunkResult) -> np.ndarray | None:
        """Report each trial's coverage; the runs of the trials that stay (pruner)."""
        step, summary = chunk.step, chunk.summary
        coverage = np.asarray(summary["coverage"]).reshape(len(alive), seeds)
        leaving = []
        for row, i in enumerate(alive):
            own = trial_runs([row], seeds)
            bad = divergence({"first_nonfinite": {
                name: np.atleast_1d(v)[own]
                for name, v in summary["first_nonfinite"].items()}})
            value = float(coverage[row].mean())
            curves[i].append([step, value])
            if bad is not None:
                trials[i].set_user_attr("diverged", bad.replace(" of run ", " of seed "))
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
        if not leaving:
            return None
        keep_rows = [r for r in range(len(alive)) if r not in leaving]
        alive[:] = [alive[r] for r in keep_rows]
        return trial_runs(keep_rows, seeds)

    sizes = program.trainer.chunk_sizes()
    _, _, step = drive(program, state, hp, sizes, 0, [judge], stop)
    if step < sum(sizes) * config.num_envs:  # stopped early
        return
    for i in alive:
        end(i, values=curves[i][-1][1])
        log(f"trial {trials[i].number}: coverage {curves[i][-1][1]:.3f}")


def check_base(base: TrainConfig, trials: int, batch: int, space: str,
               stale_after: float = STALE_SECONDS) -> None:
    """Refuse a sweep that cannot run (ConfigError)."""
    if base.vary:
        raise ConfigError("a sweep chooses the hyperparameters itself: drop vary")
    if trials < 1 or batch < 1:
        raise ConfigError(f"trials and batch must be >= 1, got {trials} and {batch}")
    if not 0 < stale_after < float("inf"):
        raise ConfigError(f"stale-after must be a positive number of seconds, got "
                          f"{stale_after}")
    if not search_space(base, space):
        raise ConfigError(f"the {space} space has nothing that acts in this config")


def sweep(base: TrainConfig, study, trials: int, batch: int = 4, space: str = "paper",
          log: Callable[[str], None] = print, stop: threading.Event | None = None,
          stale_after: float = STALE_SECONDS) -> int:
    """Ask and train trials `batch` at a time until the study's finished (complete or
    pruned) trials reach `trials` (or `stop` is set; the interrupted trials are queued
    again with their values). No more are asked than `trials` less those finished and
    those running in other workers; while only those are left, it waits for them. A
    running trial whose heartbeat is `stale_after` seconds old (its worker died) is
    queued again (`retry_abandoned`). Returns the number of trials this call finished."""
    from optuna.trial import TrialState

    check_base(base, trials, batch, space, stale_after)
    stop = stop or threading.Event()
    params = search_space(base, space)
    programs: dict[str, Program] = {}
    counted, waiting = 0, False
    while not stop.is_set():
        retried = retry_abandoned(study, stale_after=stale_after)
        if retried:
            log(f"{retried} abandoned trial(s) queued again")
        running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
        finished = finished_trials(study)
        wanted = min(batch, trials - finished - running)
        if finished >= trials:
            break
        if wanted <= 0:  # the rest run in other workers: wait until they end or go stale
            if not waiting:
                log(f"waiting for {running} trial(s) running in other workers")
            waiting = True
            stop.wait(stale_after / 10)
            continue
        waiting = False
        with AskedTrials(study, [study.ask() for _ in range(wanted)],
                         stale_after / 10) as asked:
            groups: dict[str, list] = {}
            for trial in asked.trials:
                try:  # a combination the bounds allow but this config cannot run
                    config = trial_config(base, {p.name: p.suggest(trial) for p in params})
                    key = shape_key(config)
                    if key not in programs:
                        programs[key] = Program(make_train(config))
                except ConfigError as error:
                    trial.set_user_attr("invalid", str(error))
                    asked.tell(trial, state=TrialState.FAIL)
                    log(f"trial {trial.number}: {error}; failed")
                    continue
                groups.setdefault(key, []).append((trial, config))
            for key, members in groups.items():
                if stop.is_set():
                    break
                ours, configs = zip(*members, strict=True)
                log(f"training trial(s) {', '.join(str(t.number) for t in ours)} as one "
                    f"batch of {len(ours) * base.seeds} run(s)")
                train_group(asked, programs[key], list(ours), list(configs), log, stop)
        counted += asked.counted
    return counted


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

