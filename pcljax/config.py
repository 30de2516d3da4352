"""Run configuration schema: the sections as nested frozen dataclasses, each refusing the
values that cannot run through its own `check()`.

Two kinds of values live here. *Static* ones (sizes, names, counts) shape the compiled
program. *Numeric hyperparameters*, declared with `traced`, are passed into it as traced
arrays, so runs that differ only in them can share one compiled program and be vmapped
together; a `Condition` says what static setting a value needs to act. `pcljax.traced`
reads these declarations; `pcljax.config_files` loads, writes and resolves configs.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple


class ConfigError(ValueError):
    """A configuration that cannot run; the message says which field and why."""


def require(condition: bool, message: str) -> None:
    """Raise ConfigError(`message`) unless `condition` holds (the sections' `check`)."""
    if not condition:
        raise ConfigError(message)


class Condition(NamedTuple):
    """When a config value acts: `holds(config)`, else it has no effect "without
    {needs}"."""

    holds: Callable[[Any], bool]
    needs: str


def traced(default: float | None, when: Condition | None = None) -> Any:
    """A numeric hyperparameter that enters the compiled program as a traced value (so
    runs that differ in it share one program: `vary`, sweeps); `when`: the static
    setting it needs to act, beyond its section's (an agent's section acts while that
    agent is in use, another section while its `WHEN` holds; read by `pcljax.traced`).
    A None default is unset: its section's `check` requires a value where it acts."""
    return field(default=default, metadata={"traced": True, "when": when})


#: the learning-rate schedules of the agents' optimisers (`optim.LearningRate`)
LR_SCHEDULES = ("constant", "cosine", "linear")
DECAYING = Condition(lambda c: getattr(c, c.agent).lr_schedule != "constant",
                     "lr_schedule cosine or linear")


@dataclass(frozen=True)
class AgentConfig:
    """What every agent's section holds: its networks and its update schedule."""

    hidden: tuple[int, ...] = (256, 256)
    batch_size: int = 256
    #: the paper's tuned SAC rates were 8e-4 to 1e-3
    learning_rate: float = traced(1e-3)
    gamma: float = traced(0.99)
    tau: float = traced(0.005)
    #: env steps (per env) of uniformly random actions before the policy acts and learns
    warmup_steps: int = 5000
    #: env steps each warm-up random action is held. 1 gives i.i.d. uniform actions (as
    #: SB3); they never hold the DC motor's speed for the 10 steps success needs, so no
    #: episode (even relabelled) succeeds and the agent learns nothing
    warmup_action_repeat: int = 50
    #: `gradient_steps` updates every `train_every` env steps (the paper tuned 6-16)
    train_every: int = 8
    gradient_steps: int = 1
    actor_ema_rate: float = traced(1.0)
    """Rate r of an exponential moving average of the actor's parameters, updated after
    every agent update (avg <- (1 - r) avg + r actor): coverage evaluations, `pcljax eval`
    and the checkpoints' policy use the average. 1: no average (none is kept, the state
    and the metrics are those of a run without it); any run of a batch below 1 keeps one
    for every run of it."""
    lr_schedule: str = "constant"
    """The learning rate of the agent's optimisers over the run's agent updates:
    "constant" (`learning_rate` throughout), or a decay from `learning_rate` to
    `lr_floor` x `learning_rate` at the run's last update, "cosine" or "linear" (optax's
    `cosine_decay_schedule`, `linear_schedule`)."""
    lr_floor: float | None = traced(None, DECAYING)
    """The fraction of `learning_rate` a decaying `lr_schedule` ends at, in [0, 1];
    required by one."""
    critic_layer_norm: bool = False
    """LayerNorm in the critics' hidden blocks: Dense -> LayerNorm -> ReLU (JaxGCRL's
    `use_ln`, BRO, SimBa)."""
    actor_layer_norm: bool = False
    """The same in the actor's hidden blocks."""

    def check(self, name: str, capacity: int) -> None:
        """Refuse values that cannot run (`name`: the section; `capacity`: the replay's);
        an agent's section extends this with its own values."""
        require(len(self.hidden) > 0 and all(w > 0 for w in self.hidden),
                f"{name}.hidden must be positive layer widths, got {list(self.hidden)}")
        require(self.batch_size > 0, f"{name}.batch_size must be > 0, got {self.batch_size}")
        require(self.learning_rate > 0,
                f"{name}.learning_rate must be > 0, got {self.learning_rate}")
        require(0 <= self.gamma < 1, f"{name}.gamma must be in [0, 1), got {self.gamma}")
        require(0 < self.tau <= 1, f"{name}.tau must be in (0, 1], got {self.tau}")
        require(self.warmup_steps >= 0,
                f"{name}.warmup_steps must be >= 0, got {self.warmup_steps}")
        require(self.warmup_action_repeat > 0,
                f"{name}.warmup_action_repeat must be > 0, got {self.warmup_action_repeat}")
        require(self.train_every > 0, f"{name}.train_every must be > 0, got {self.train_every}")
        require(self.gradient_steps > 0,
                f"{name}.gradient_steps must be > 0, got {self.gradient_steps}")
        require(0 < self.actor_ema_rate <= 1,
                f"{name}.actor_ema_rate must be in (0, 1] (1: no average), got "
                f"{self.actor_ema_rate}")
        require(self.lr_schedule in LR_SCHEDULES,
                f"{name}.lr_schedule must be {', '.join(LR_SCHEDULES[:-1])} or "
                f"{LR_SCHEDULES[-1]}, got {self.lr_schedule!r}")
        require(self.lr_schedule == "constant" or self.lr_floor is not None,
                f"{name}.lr_schedule {self.lr_schedule} needs {name}.lr_floor, the fraction "
                "of learning_rate it decays to")
        require(self.lr_floor is None or 0 <= self.lr_floor <= 1,
                f"{name}.lr_floor must be in [0, 1], got {self.lr_floor}")
        require(self.batch_size <= capacity,
                f"{name}.batch_size ({self.batch_size}) is larger than replay.capacity "
                f"({capacity})")


@dataclass(frozen=True)
class SACConfig(AgentConfig):
    """Soft actor-critic (`pcljax.sac`), the default agent."""

    #: 0.1 rather than 1: with ~10^4 updates in a 150k-step run, a temperature starting
    #: at 1 is still too high to let the policy become precise when the run ends
    init_temperature: float = traced(0.1)
    learn_temperature: bool = True
    #: None: the env's suggestion (-|A| for most; the DC motor asks for precise actions)
    target_entropy: float | None = None
    #: the behaviour policy's noise (`pcljax.exploration`): "gaussian" (i.i.d. per step)
    #: or "gsde" (SB3's generalised state-dependent exploration, as the authors ran)
    exploration: str = "gaussian"
    #: gSDE: env steps (per run, as every schedule) between redraws of every env's
    #: exploration matrix; unset: a redraw at every SAC update call (the authors' loop,
    #: which never runs SB3's rollout collection, so the matrix changes once per
    #: gradient step only)
    gsde_redraw_every: int | None = None
    #: gSDE: initial log-std of the exploration matrix and the clip of the pre-squash
    #: mean (SB3's `log_std_init` -3 and `clip_mean` 2 under `use_sde=True`)
    gsde_log_std_init: float = -3.0
    gsde_clip_mean: float = 2.0

    def check(self, name: str, capacity: int) -> None:
        super().check(name, capacity)
        require(self.init_temperature > 0,
                f"{name}.init_temperature must be > 0, got {self.init_temperature}")
        require(self.exploration in ("gaussian", "gsde"),
                f"{name}.exploration must be gaussian or gsde, got {self.exploration!r}")
        require(self.gsde_redraw_every is None or self.gsde_redraw_every >= 1,
                f"{name}.gsde_redraw_every must be >= 1 env step (unset: once per SAC "
                f"update), got {self.gsde_redraw_every}")
        require(self.gsde_clip_mean >= 0, f"{name}.gsde_clip_mean must be >= 0 (0: no clip), "
                f"got {self.gsde_clip_mean}")


@dataclass(frozen=True)
class TD3Config(AgentConfig):
    """Twin delayed DDPG (Fujimoto et al. 2018; `pcljax.td3`)."""

    #: std of the Gaussian noise added to the behaviour actions
    action_noise: float = traced(0.1)
    #: target policy smoothing: std of the noise on the target action, and its clip
    target_noise: float = traced(0.2)
    target_noise_clip: float = traced(0.5)
    #: critic updates per actor (and target network) update
    policy_delay: int = 2

    def check(self, name: str, capacity: int) -> None:
        super().check(name, capacity)
        for noise in ("action_noise", "target_noise", "target_noise_clip"):
            value = getattr(self, noise)
            require(value >= 0, f"{name}.{noise} must be >= 0, got {value}")
        require(self.policy_delay >= 1,
                f"{name}.policy_delay must be >= 1, got {self.policy_delay}")


@dataclass(frozen=True)
class ReplayConfig:
    #: transitions stored per run (over all its parallel envs)
    capacity: int = 1_000_000
    #: fraction of each agent minibatch relabelled with a future achieved goal (HER "future",
    #: k = 4). On by default: under sparse rewards and a held success rule SAC without
    #: it saw no reward in 150k DC-motor steps; set 0 for the paper's plain SAC
    her_ratio: float = traced(0.8)

    def check(self, num_envs: int) -> None:
        """Refuse values that cannot run (`num_envs`: the envs each run steps at once)."""
        require(0 <= self.her_ratio <= 1,
                f"replay.her_ratio must be in [0, 1], got {self.her_ratio}")
        require(self.capacity >= num_envs,
                f"replay.capacity ({self.capacity}) is below num_envs ({num_envs})")


@dataclass(frozen=True)
class MDNConfig:
    """The mixture density network p(future achieved goal | s, a) and its training."""

    hidden: tuple[int, ...] = (256, 256, 256)
    num_mixtures: int = 8
    #: nonlinearity of the hidden blocks: relu, tanh or gelu
    activation: str = "relu"
    dropout: float = 0.1
    #: floor added to the softplus scales
    min_scale: float = 1e-3
    #: sgd or adam
    optimizer: str = "adam"
    learning_rate: float = traced(1e-3)
    max_grad_norm: float = 10.0
    batch_size: int = 256
    #: env steps (per run) between MDN updates
    train_every: int = 4
    #: "future": f(s_{t+k}) of the same episode (eq. 3); "next": f(s_{t+1})
    target: str = "future"
    lambda1: float = traced(1.0)
    lambda2: float = traced(0.1)
    lambda3: float = traced(1.0)
    #: Monte-Carlo samples per input for the KL term
    kl_samples: int = 16

    def check(self, capacity: int) -> None:
        """Refuse values that cannot run (`capacity`: the replay's)."""
        require(len(self.hidden) > 0 and all(w > 0 for w in self.hidden),
                f"pcl.mdn.hidden must be positive layer widths, got {list(self.hidden)}")
        require(self.num_mixtures > 0,
                f"pcl.mdn.num_mixtures must be > 0, got {self.num_mixtures}")
        require(self.activation in ("relu", "tanh", "gelu"),
                f"pcl.mdn.activation must be relu, tanh or gelu, got {self.activation!r}")
        require(0 <= self.dropout < 1, f"pcl.mdn.dropout must be in [0, 1), got {self.dropout}")
        require(self.min_scale > 0, f"pcl.mdn.min_scale must be > 0, got {self.min_scale}")
        require(self.optimizer in ("sgd", "adam"),
                f"pcl.mdn.optimizer must be sgd or adam, got {self.optimizer!r}")
        require(self.learning_rate > 0,
                f"pcl.mdn.learning_rate must be > 0, got {self.learning_rate}")
        require(self.max_grad_norm > 0, "pcl.mdn.max_grad_norm must be > 0")
        require(0 < self.batch_size <= capacity,
                f"pcl.mdn.batch_size must be in (0, replay.capacity], got {self.batch_size}")
        require(self.train_every > 0, f"pcl.mdn.train_every must be > 0, got {self.train_every}")
        require(self.target in ("future", "next"),
                f"pcl.mdn.target must be future or next, got {self.target!r}")
        for name in ("lambda1", "lambda2", "lambda3"):
            require(getattr(self, name) >= 0, f"pcl.mdn.{name} must be >= 0")
        require(self.kl_samples > 0, f"pcl.mdn.kl_samples must be > 0, got {self.kl_samples}")


MULTIWEIGHTED = Condition(lambda c: c.pcl.strategy == "multiweighted",
                          "pcl.strategy multiweighted")
ADAPTIVE = Condition(lambda c: c.pcl.adaptive_quantiles, "pcl.adaptive_quantiles")


@dataclass(frozen=True)
class PCLConfig:
    """Goal proposal, filtering and selection (Algorithm 1, sections 3.1-3.2)."""

    WHEN: ClassVar[Condition] = Condition(lambda c: c.curriculum == "pcl", "curriculum pcl")

    #: uniform, weighted or multiweighted
    strategy: str = "uniform"
    adaptive_quantiles: bool = False
    #: candidate goals M per proposal
    num_samples: int = 1000
    #: where candidates come from: "uniform" (the env's goal space) or "mdn"
    candidates: str = "uniform"
    #: "box": P(g in C | s0, a) (eq. 4); "density": p(g | s0, a)
    score: str = "box"
    #: half-width eps of the box C; None: the env's success tolerance
    box_half_width: float | None = None
    q_lower: float = traced(0.2)
    q_upper: float = traced(0.9)
    #: episodes with uniform goals before the MDN proposes
    #: (and until the MDN's first update, which waits for the agent's learning_starts)
    warmup_episodes: int = 20
    beta1: float = traced(1.0, MULTIWEIGHTED)
    beta2: float = traced(1.0, MULTIWEIGHTED)
    beta3: float = traced(1.0, MULTIWEIGHTED)
    #: chosen goals remembered for the novelty term
    recent_goals: int = 50
    #: adaptive quantiles: outcome window N, target success rate, streak base alpha,
    #: step lambda, and the bounds each quantile is clamped to
    window: int = 20
    success_target: float = traced(0.5, ADAPTIVE)
    alpha: float = traced(1.05, ADAPTIVE)
    quantile_lr: float = traced(0.01, ADAPTIVE)
    q_lower_min: float = traced(0.0, ADAPTIVE)
    q_lower_max: float = traced(0.6, ADAPTIVE)
    q_upper_min: float = traced(0.61, ADAPTIVE)
    q_upper_max: float = traced(1.0, ADAPTIVE)
    mdn: MDNConfig = field(default_factory=MDNConfig)

    def check(self, capacity: int) -> None:
        """Refuse values that cannot run, the MDN's included (`capacity`: the replay's)."""
        require(self.strategy in ("uniform", "weighted", "multiweighted"),
                f"pcl.strategy must be uniform, weighted or multiweighted, got {self.strategy!r}")
        require(self.candidates in ("uniform", "mdn"),
                f"pcl.candidates must be uniform or mdn, got {self.candidates!r}")
        require(self.score in ("box", "density"),
                f"pcl.score must be box or density, got {self.score!r}")
        require(self.num_samples > 0, f"pcl.num_samples must be > 0, got {self.num_samples}")
        require(self.box_half_width is None or self.box_half_width > 0,
                f"pcl.box_half_width must be > 0, got {self.box_half_width}")
        for name in ("q_lower", "q_upper", "q_lower_min", "q_lower_max", "q_upper_min",
                     "q_upper_max", "success_target"):
            value = getattr(self, name)
            require(0 <= value <= 1, f"pcl.{name} must be in [0, 1], got {value}")
        require(self.q_lower < self.q_upper,
                f"pcl.q_lower ({self.q_lower}) must be below pcl.q_upper ({self.q_upper})")
        require(self.q_lower_min <= self.q_lower_max and self.q_upper_min <= self.q_upper_max,
                "pcl quantile bounds: each *_min must not exceed its *_max")
        require(self.warmup_episodes >= 0,
                f"pcl.warmup_episodes must be >= 0, got {self.warmup_episodes}")
        require(self.recent_goals > 0 and self.window > 0,
                "pcl.recent_goals and pcl.window must be > 0")
        require(self.alpha > 0 and self.quantile_lr >= 0,
                "pcl.alpha must be > 0 and pcl.quantile_lr >= 0")
        for name in ("beta1", "beta2", "beta3"):
            require(getattr(self, name) >= 0, f"pcl.{name} must be >= 0")
        self.mdn.check(capacity)


MEGA_CUTOFF = Condition(lambda c: c.mega.use_cutoff, "mega.use_cutoff")
MEGA_OMEGA = Condition(lambda c: c.mega.omega, "mega.omega")


@dataclass(frozen=True)
class MEGAConfig:
    """Maximum entropy gain exploration (Pitis et al., ICML 2020; `pcljax.mega`): the
    least dense of achieved goals under a KDE of the achieved goals, after a cutoff on
    the agent's value. Sources: mrl's `experiments/mega/train_mega.py` (its arguments),
    `mrl/modules/curiosity.py`, `mrl/modules/density.py` and
    `mrl/configs/continuous_off_policy.py`."""

    WHEN: ClassVar[Condition] = Condition(lambda c: c.curriculum == "mega", "curriculum mega")

    #: candidates per proposal, drawn from the stored achieved goals (train_mega.py
    #: --num_sampled_ags 100)
    num_candidates: int = 100
    #: achieved goals drawn from the replay at each refit; the KDE's points and the
    #: candidates' pool (density.py RawKernelDensity samples=10000)
    kde_samples: int = 10_000
    #: Gaussian kernel bandwidth on goals standardised by the drawn sample's mean and
    #: std (train_mega.py --bandwidth 0.1, --kde_kernel gaussian; density.py
    #: normalize=True)
    bandwidth: float = traced(0.1)
    #: env steps (per run) between refits; None: the agent's train_every (mrl refits at
    #: every optimisation step: train_mega.py ag_kde optimize_every=1)
    refit_every: int | None = None
    #: drop candidates whose value is below the cutoff (train_mega.py: on unless
    #: --no_cutoff)
    use_cutoff: bool = True
    #: the cutoff in mrl's value units, minus the discounted steps to the goal (see
    #: `pcljax.mega`): its start and ceiling (continuous_off_policy.py initial_cutoff -3)
    initial_cutoff: float = traced(-3.0, MEGA_CUTOFF)
    #: its move when the window's success rate leaves [success_low, success_high]: down
    #: (more goals kept) above, up below (curiosity.py: 1; cutoff_success_threshold
    #: (0.3, 0.7))
    cutoff_step: float = traced(1.0, MEGA_CUTOFF)
    success_low: float = traced(0.3, MEGA_CUTOFF)
    success_high: float = traced(0.7, MEGA_CUTOFF)
    #: episodes between moves of the cutoff (curiosity.py successes_deque maxlen 10)
    cutoff_window: int = 10
    #: OMEGA (train_mega.py --transition_to_dg; curiosity.py CuriosityAlphaMixtureModule):
    #: keep the env's goal with probability alpha unless its value is below the cutoff,
    #: alpha = 1 / max(omega_beta + an estimate of KL(env goals || achieved goals), 1)
    omega: bool = False
    #: env steps (per run) between estimates of alpha, a multiple of the refit period;
    #: None: 100 refits (the module's optimize_every=100, counted in optimisation steps,
    #: at each of which mrl refits)
    omega_every: int | None = None
    #: env goals whose KDE and log-densities estimate the KL (num_samples = 1000)
    omega_samples: int = 1000
    #: the KL's offset (curiosity_beta, default -3)
    omega_beta: float = traced(-3.0, MEGA_OMEGA)

    def check(self) -> None:
        """Refuse values that cannot run."""
        require(self.num_candidates > 0,
                f"mega.num_candidates must be > 0, got {self.num_candidates}")
        require(self.kde_samples > 0, f"mega.kde_samples must be > 0, got {self.kde_samples}")
        require(self.bandwidth > 0, f"mega.bandwidth must be > 0, got {self.bandwidth}")
        require(self.refit_every is None or self.refit_every > 0,
                f"mega.refit_every must be > 0 (unset: the agent's train_every), got "
                f"{self.refit_every}")
        require(self.cutoff_step >= 0, f"mega.cutoff_step must be >= 0, got {self.cutoff_step}")
        require(0 <= self.success_low <= self.success_high <= 1,
                f"mega.success_low ({self.success_low}) and mega.success_high "
                f"({self.success_high}) must satisfy 0 <= low <= high <= 1")
        require(self.cutoff_window > 0,
                f"mega.cutoff_window must be > 0, got {self.cutoff_window}")
        require(self.omega_every is None or self.omega_every > 0,
                f"mega.omega_every must be > 0 (unset: 100 refits), got {self.omega_every}")
        require(self.omega_samples > 0,
                f"mega.omega_samples must be > 0, got {self.omega_samples}")
        require(self.omega or self.omega_every is None,
                "mega.omega_every has no effect without mega.omega=true")


@dataclass(frozen=True)
class VDSConfig:
    """Value disagreement sampling (Zhang, Abbeel and Pinto, NeurIPS 2020;
    `pcljax.vds`): goals drawn in proportion to the disagreement of a Q ensemble.
    Sources: the authors' `baselines/her/experiment/vds_config.py`,
    `baselines/her/goal_sampler.py` and `baselines/her/value_ensemble_v1.py`
    (github.com/zzyunzhi/vds)."""

    WHEN: ClassVar[Condition] = Condition(lambda c: c.curriculum == "vds", "curriculum vds")

    #: Q functions in the ensemble (vds_config.py size_ensemble 3)
    ensemble_size: int = 3
    #: candidate goals per proposal, uniform over the goal space (vds_config.py
    #: presample_size 1000; config.py n_candidates 1000)
    num_candidates: int = 1000
    #: hidden layers of each Q function; None: the agent's (vds_config.py builds the
    #: ensemble with the agent's hidden and layers)
    hidden: tuple[int, ...] | None = None
    #: Adam learning rate (vds_config.py ve_lr 1e-3)
    learning_rate: float = traced(1e-3)
    #: transitions per member and update, each member its own (vds_config.py
    #: ve_batch_size 256; value_ensemble_v1.py splits one draw between the members)
    batch_size: int = 256
    #: Polyak rate of the members' targets per update (vds_config.py polyak 0.95 once
    #: per cycle of ve_n_batches 40 updates: 1 - 0.95^(1/40) per update)
    tau: float = traced(0.00128)
    #: env steps (per run) between updates; None: the agent's train_every (vds.py trains
    #: the ensemble on as many batches as the agent, ve_n_batches = n_batches 40 a cycle)
    train_every: int | None = None
    #: share of each batch relabelled with a future achieved goal (HER "future");
    #: vds_config.py ve_replay_strategy "none": 0
    her_ratio: float = traced(0.0)

    def check(self, capacity: int) -> None:
        """Refuse values that cannot run (`capacity`: the replay's)."""
        require(self.ensemble_size >= 2, "vds.ensemble_size must be >= 2 (a disagreement "
                f"needs two members), got {self.ensemble_size}")
        require(self.num_candidates > 0,
                f"vds.num_candidates must be > 0, got {self.num_candidates}")
        require(self.hidden is None or (len(self.hidden) > 0 and all(w > 0 for w in self.hidden)),
                f"vds.hidden must be positive layer widths, got {self.hidden}")
        require(self.learning_rate > 0,
                f"vds.learning_rate must be > 0, got {self.learning_rate}")
        require(0 < self.batch_size <= capacity,
                f"vds.batch_size must be in (0, replay.capacity], got {self.batch_size}")
        require(0 < self.tau <= 1, f"vds.tau must be in (0, 1], got {self.tau}")
        require(self.train_every is None or self.train_every > 0,
                f"vds.train_every must be > 0 (unset: the agent's train_every), got "
                f"{self.train_every}")
        require(0 <= self.her_ratio <= 1, f"vds.her_ratio must be in [0, 1], got {self.her_ratio}")


@dataclass(frozen=True)
class TrainConfig:
    env: str = "dc_motor"
    #: constructor arguments of the env, e.g. {"success_tolerance": 0.025}
    env_options: dict = field(default_factory=dict)
    curriculum: str = "uniform"
    #: the agent (`pcljax.agent`): "sac" or "td3"; its settings are the section of that name
    agent: str = "sac"
    #: env steps per run (summed over its parallel envs)
    steps: int = 150_000
    seeds: int = 1
    #: seed of the first run: each combination of `vary` runs seeds seed .. seed+seeds-1
    seed: int = 0
    num_envs: int = 1
    #: env steps (per run) between coverage evaluations
    eval_every: int = 5000
    #: env steps (per run) between checkpoints, taken at the first evaluation at or after
    #: each multiple; the end of a run, a stop request and a divergence checkpoint too
    checkpoint_every: int = 25_000
    #: how the agent updates of a batch of runs execute: "vmapped" (one batched program),
    #: "sequential" (one run after another; for a single device) or "auto" (sequential
    #: on a single CPU device for large networks, where batched matmuls were slower;
    #: see `execution.sequential_updates`)
    run_updates: str = "auto"
    #: the policy of coverage evaluations: "deterministic" (tanh of the mean; the paper's
    #: attempts) or "exploring" (the behaviour policy with its noise frozen at the
    #: evaluation's start: the authors' evaluator, one stochastic pass under gSDE; fresh
    #: noise every step for the Gaussian). Attempts per goal: env_options.eval_attempts
    eval_policy: str = "deterministic"
    sac: SACConfig = field(default_factory=SACConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    pcl: PCLConfig = field(default_factory=PCLConfig)
    mega: MEGAConfig = field(default_factory=MEGAConfig)
    vds: VDSConfig = field(default_factory=VDSConfig)
    #: traced hyperparameters to vary across runs, e.g. {"sac.learning_rate": [1e-3, 3e-4]}:
    #: every combination x `seeds` runs, all in one compiled program (`traced.variants`)
    vary: dict = field(default_factory=dict)

    @property
    def runs(self) -> int:
        """Runs in the batch: seeds x the combinations of `vary`."""
        return self.seeds * math.prod(len(values) for values in self.vary.values())

    def check(self) -> None:
        """Refuse values that cannot run: the top-level ones here, then each section's
        own `check` (of the agents' and of MEGA's and VDS's, only the one in use: the
        others have no effect).
        `vary` is not checked here (`config_files.validate`)."""
        require(self.steps > 0, f"steps must be > 0, got {self.steps}")
        require(self.seeds > 0, f"seeds must be > 0, got {self.seeds}")
        require(self.num_envs > 0, f"num_envs must be > 0, got {self.num_envs}")
        require(self.eval_every > 0, f"eval_every must be > 0, got {self.eval_every}")
        require(self.checkpoint_every > 0,
                f"checkpoint_every must be > 0, got {self.checkpoint_every}")
        require(self.run_updates in ("auto", "vmapped", "sequential"),
                f"run_updates must be auto, vmapped or sequential, got {self.run_updates!r}")
        agents = [f.name for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), AgentConfig)]
        require(self.agent in agents,
                f"agent must be one of {', '.join(agents)}, got {self.agent!r}")
        require(self.eval_policy in ("deterministic", "exploring"),
                f"eval_policy must be deterministic or exploring, got {self.eval_policy!r}")
        getattr(self, self.agent).check(self.agent, self.replay.capacity)
        self.replay.check(self.num_envs)
        self.pcl.check(self.replay.capacity)
        if self.curriculum == "mega":
            self.mega.check()
        if self.curriculum == "vds":
            self.vds.check(self.replay.capacity)


def field_types(cls: type) -> dict[str, Any]:
    """The annotated type of each field of a config class (class variables left out)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}
