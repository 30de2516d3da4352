"""The agents' sections of the run config (`[sac]`, `[td3]`, both an `AgentConfig`) and
the replay's (`[replay]`), each refusing the values that cannot run through its own
`check()`."""

from __future__ import annotations

from dataclasses import dataclass

from pcljax.config_fields import Condition, require, traced

#: the learning-rate schedules of the agents' optimisers (`optim.LearningRate`)
LR_SCHEDULES = ("constant", "cosine", "linear")
DECAYING = Condition(lambda c: getattr(c, c.agent).lr_schedule != "constant",
                     "lr_schedule cosine or linear")


@dataclass(frozen=True)
class AgentConfig:
    """What every agent's section holds: its networks and its update schedule."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic."""
    batch_size: int = 256
    """Transitions per agent update."""
    learning_rate: float = traced(1e-3)
    """Adam learning rate of the actor, the critics (and SAC's temperature).

    Source: the paper's tuned SAC rates were 8e-4 to 1e-3.
    """
    gamma: float = traced(0.99)
    """Discount factor."""
    tau: float = traced(0.005)
    """Polyak rate of the target critics per update."""
    warmup_steps: int = 5000
    """Env steps (per env) of uniformly random actions before the policy acts and learns."""
    warmup_action_repeat: int = 50
    """Env steps each warm-up random action is held.

    1 gives i.i.d. uniform actions (as SB3); they never hold the DC motor's speed for
    the 10 steps success needs, so no episode (even relabelled) succeeds and the agent
    learns nothing.
    """
    train_every: int = 8
    """Env steps (per run) between agent update calls, each of `gradient_steps` updates.

    Source: the paper tuned 6-16.
    """
    gradient_steps: int = 1
    """Gradient updates per agent update call."""
    actor_ema_rate: float = traced(1.0)
    """Rate r of an exponential moving average of the actor's parameters.

    Updated after every agent update (avg <- (1 - r) avg + r actor): coverage
    evaluations, `pcljax eval` and the checkpoints' policy use the average. 1: no average
    (none is kept, the state and the metrics are those of a run without it); any run of a
    batch below 1 keeps one for every run of it.
    """
    lr_schedule: str = "constant"
    """The learning rate of the agent's optimisers over the run's agent updates.

    "constant" (`learning_rate` throughout), or a decay from `learning_rate` to
    `lr_floor` x `learning_rate` at the run's last update, "cosine" or "linear" (optax's
    `cosine_decay_schedule`, `linear_schedule`).
    """
    lr_floor: float | None = traced(None, DECAYING)
    """The fraction of `learning_rate` a decaying `lr_schedule` ends at, in [0, 1].

    Required by one.
    """
    critic_layer_norm: bool = False
    """LayerNorm in the critics' hidden blocks: Dense -> LayerNorm -> ReLU.

    Source: JaxGCRL's `use_ln`, BRO, SimBa.
    """
    actor_layer_norm: bool = False
    """The same in the actor's hidden blocks."""
    random_action_prob: float = traced(0.0)
    """Probability, per training step after the warm-up, of a uniform random action in
    place of the behaviour policy's, in [0, 1].

    Source: mrl's `eexplore` (0.1 in its `protoge_config`, MEGA's point-maze runs).
    """
    go_explore_prob: float = traced(0.0)
    """Added to `random_action_prob` for every step the episode has spent at a success
    so far (the sum capped at 1), >= 0.

    With the env's `end_at_success` off, the agent explores beyond a goal it reached
    (Go-Explore; mrl's `go_eexplore`, 0.1 in MEGA's runs). With episodes that end at
    success it never acts.
    """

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
        require(0 <= self.random_action_prob <= 1,
                f"{name}.random_action_prob must be in [0, 1], got {self.random_action_prob}")
        require(self.go_explore_prob >= 0,
                f"{name}.go_explore_prob must be >= 0, got {self.go_explore_prob}")
        require(self.batch_size <= capacity,
                f"{name}.batch_size ({self.batch_size}) is larger than replay.capacity "
                f"({capacity})")


@dataclass(frozen=True)
class SACConfig(AgentConfig):
    """Soft actor-critic (`pcljax.sac`), the default agent."""

    actor_ema_rate: float = traced(0.01)
    """Rate r of an exponential moving average of the actor's parameters (as in
    `AgentConfig`; SAC's default averages).

    0.01 (about the last 100 updates) rather than 1: on the DC motor a frozen actor
    settles the speed at a fixed point whose error is about the success tolerance and
    moves by several tolerances from one update to the next, so the online actor's
    coverage swings by 0.2 between evaluations; the average holds still (docs/results.md,
    "Remedies for the swing"). Training acts with the online actor either way.
    """
    init_temperature: float = traced(0.1)
    """Entropy temperature at the start.

    0.1 rather than 1: with ~10^4 updates in a 150k-step run, a temperature starting at
    1 is still too high to let the policy become precise when the run ends.
    """
    learn_temperature: bool = True
    """Learn the temperature towards `target_entropy` (else it stays at its start)."""
    target_entropy: float | None = None
    """Target entropy of the learned temperature; None: the env's suggestion.

    -|A| for most envs; the DC motor asks for precise actions.
    """
    exploration: str = "gaussian"
    """The behaviour policy's noise (`pcljax.exploration`): "gaussian" or "gsde".

    "gaussian": i.i.d. per step; "gsde": SB3's generalised state-dependent exploration,
    as the authors ran.
    """
    gsde_redraw_every: int | None = None
    """gSDE: env steps (per run) between redraws of every env's exploration matrix.

    Unset: a redraw at every SAC update call (the authors' loop, which never runs SB3's
    rollout collection, so the matrix changes once per gradient step only).
    """
    gsde_log_std_init: float = -3.0
    """gSDE: initial log-std of the exploration matrix.

    Source: SB3's `log_std_init` -3 under `use_sde=True`.
    """
    gsde_clip_mean: float = 2.0
    """gSDE: clip of the pre-squash mean (0: no clip).

    Source: SB3's `clip_mean` 2 under `use_sde=True`.
    """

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

    action_noise: float = traced(0.1)
    """Std of the Gaussian noise added to the behaviour actions.

    Source: Fujimoto et al. 2018, 0.1.
    """
    target_noise: float = traced(0.2)
    """Target policy smoothing: std of the noise on the target action.

    Source: Fujimoto et al. 2018, 0.2.
    """
    target_noise_clip: float = traced(0.5)
    """Target policy smoothing: the clip of that noise.

    Source: Fujimoto et al. 2018, 0.5.
    """
    policy_delay: int = 2
    """Critic updates per actor (and target network) update.

    Source: Fujimoto et al. 2018, 2.
    """

    def check(self, name: str, capacity: int) -> None:
        super().check(name, capacity)
        for noise in ("action_noise", "target_noise", "target_noise_clip"):
            value = getattr(self, noise)
            require(value >= 0, f"{name}.{noise} must be >= 0, got {value}")
        require(self.policy_delay >= 1,
                f"{name}.policy_delay must be >= 1, got {self.policy_delay}")


@dataclass(frozen=True)
class ReplayConfig:
    """The replay buffer (`pcljax.replay`) shared by the agent and the curriculum."""

    capacity: int = 1_000_000
    """Transitions stored per run (over all its parallel envs)."""
    her_ratio: float = traced(0.8)
    """Fraction of each agent minibatch relabelled with a future achieved goal.

    HER "future", k = 4. On by default: under sparse rewards and a held success rule SAC
    without it saw no reward in 150k DC-motor steps; set 0 for the paper's plain SAC.
    """

    def check(self, num_envs: int) -> None:
        """Refuse values that cannot run (`num_envs`: the envs each run steps at once)."""
        require(0 <= self.her_ratio <= 1,
                f"replay.her_ratio must be in [0, 1], got {self.her_ratio}")
        require(self.capacity >= num_envs,
                f"replay.capacity ({self.capacity}) is below num_envs ({num_envs})")
