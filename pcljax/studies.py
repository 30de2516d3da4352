"""Where sweeps live: Optuna storages (an RDB URL such as `sqlite:///pcljax-sweep.db` or
`postgresql+psycopg://...`, or `journal:PATH`) and the studies in them, opened by several
workers at once, and the trials a dead worker left running, queued again."""

from __future__ import annotations

import time

import numpy as np
import optuna

from pcljax.config import TrainConfig
from pcljax.config_fields import ConfigError
from pcljax.config_files import to_dict

#: the default age (seconds) of its last heartbeat at which a running trial counts as
#: abandoned (its process died) and is retried; a running trial beats every tenth of it
STALE_SECONDS = 300.0
#: tries at opening a storage and its study while other workers create them, and the
#: longest pause (seconds, drawn at random) between two tries
OPEN_ATTEMPTS = 8
OPEN_PAUSE = 0.5



def shown(url: str) -> str:
    """A storage URL as printed: an RDB URL's password hidden."""
    if url.startswith("journal:") or "://" not in url:
        return url
    import sqlalchemy

    try:
        return sqlalchemy.engine.make_url(url).render_as_string(hide_password=True)
    except sqlalchemy.exc.ArgumentError:  # not a URL SQLAlchemy reads: nothing to hide
        return url


def open_storage(url: str):
    """An Optuna storage: an RDB URL (`sqlite:///sweep.db`, `postgresql+psycopg://...`)
    or `journal:PATH` (a journal file, for file systems several machines share)."""
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        try:
            return optuna.storages.JournalStorage(
                JournalFileBackend(url.removeprefix("journal:")))
        except OSError as error:
            raise ConfigError(f"cannot open storage {url}: {error}") from None
    if "://" not in url:
        raise ConfigError(f"storage {url!r} is neither an RDB URL (sqlite:///sweep.db, "
                          "postgresql+psycopg://...) nor journal:PATH")
    try:
        return optuna.storages.RDBStorage(url)
    except ImportError:  # the URL's database driver
        raise ConfigError(f"cannot open storage {shown(url)}: its database driver is not "
                          "installed (PostgreSQL: pip install 'pcljax[postgres]' and a "
                          "postgresql+psycopg:// URL)") from None
    except Exception as error:  # noqa: BLE001 - SQLAlchemy's many errors: report, refuse
        first = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
        raise ConfigError(f"cannot open storage {shown(url)}: {first}") from error


def _created_meanwhile(error: BaseException) -> bool:
    """Whether opening a storage or study failed because another worker was creating
    the same tables, version row or study at that moment (SQLAlchemy's "already
    exists", "UNIQUE constraint", "database is locked"; Optuna's duplicated study)."""
    import sqlalchemy.exc

    cause = error.__cause__ if isinstance(error, ConfigError) else error
    return isinstance(cause, sqlalchemy.exc.OperationalError | sqlalchemy.exc.IntegrityError
                      | optuna.exceptions.DuplicatedStudyError)


class TrialSeededTPE(optuna.samplers.BaseSampler):
    """TPE (with a constant liar) whose random draws for a trial come from the sampler
    seed and the trial's number. Trial numbers are unique within a study (the storage
    hands them out), so workers given the same seed on one study ask distinct trials, and
    one worker on a new study asks the same trials again; a single seeded TPE would hand
    every such worker the same draws."""

    def __init__(self, seed: int):
        self._seed = seed
        self._per_trial: dict[int, optuna.samplers.TPESampler] = {}

    def _for(self, trial) -> optuna.samplers.TPESampler:
        if trial.number not in self._per_trial:
            seed = np.random.SeedSequence([self._seed, trial.number]).generate_state(1)[0]
            self._per_trial[trial.number] = optuna.samplers.TPESampler(
                seed=int(seed), constant_liar=True)
        return self._per_trial[trial.number]

    def infer_relative_search_space(self, study, trial) -> dict:
        return self._for(trial).infer_relative_search_space(study, trial)

    def sample_relative(self, study, trial, search_space) -> dict:
        return self._for(trial).sample_relative(study, trial, search_space)

    def sample_independent(self, study, trial, param_name, param_distribution):
        return self._for(trial).sample_independent(study, trial, param_name,
                                                    param_distribution)

    def after_trial(self, study, trial, state, values) -> None:
        sampler = self._per_trial.pop(trial.number, None)
        if sampler is not None:
            sampler.after_trial(study, trial, state, values)


def open_study(name: str, storage_url: str, base: TrainConfig, space: str, pruning: bool,
               sampler_seed: int | None = None):
    """Create study `name` or load it; a loaded study must have the same base config and
    space. TPE with a constant liar (trials asked together get distinct suggestions);
    median pruning once 5 trials have finished, from a quarter of the run on (early
    coverage is near zero and says little). Several workers may call it at once on a
    new storage: a creation that another one won is tried again (`OPEN_ATTEMPTS`)."""
    import random

    sampler = (optuna.samplers.TPESampler(constant_liar=True) if sampler_seed is None
               else TrialSeededTPE(sampler_seed))
    pruner = (optuna.pruners.MedianPruner(n_startup_trials=5,
                                             n_warmup_steps=base.steps // 4)
              if pruning else optuna.pruners.NopPruner())
    for attempt in range(OPEN_ATTEMPTS):
        try:
            study = optuna.create_study(study_name=name, storage=open_storage(storage_url),
                                        sampler=sampler, pruner=pruner, direction="maximize",
                                        load_if_exists=True)
            break
        except Exception as error:
            if attempt == OPEN_ATTEMPTS - 1 or not _created_meanwhile(error):
                if isinstance(error, ConfigError):
                    raise
                raise ConfigError(f"cannot open study {name!r} in {shown(storage_url)}: "
                                  f"{str(error).splitlines()[0]}") from None
            time.sleep(random.uniform(0, OPEN_PAUSE))
    setup = {"base_config": to_dict(base), "space": space}
    for key, value in setup.items():
        stored = study.user_attrs.get(key)
        if stored is None:
            study.set_user_attr(key, value)
        elif stored != value:
            raise ConfigError(f"study {name!r} in {shown(storage_url)} was made with another "
                              f"{key.replace('_', ' ')}; give another --study name")
    return study


def retry_abandoned(study, now: float | None = None,
                    stale_after: float = STALE_SECONDS) -> int:
    """Fail the running trials whose heartbeat is older than `stale_after` seconds (their
    process died) and queue their values again; return how many. A trial another
    worker retries at the same moment is left to it."""
    from optuna.trial import TrialState

    now = time.time() if now is None else now
    retried = 0
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = trial.user_attrs.get("heartbeat", trial.datetime_start.timestamp())
        if now - beat > stale_after:
            try:
                study.tell(trial.number, state=TrialState.FAIL)
            except (ValueError, RuntimeError):  # finished meanwhile, by its owner or a peer
                continue
            study.enqueue_trial(trial.params, user_attrs={"retry_of": trial.number})
            retried += 1
    return retried


def finished_trials(study) -> int:
    """Trials that count towards `trials`: complete or pruned."""
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False,
                                states=(TrialState.COMPLETE, TrialState.PRUNED)))
