"""The curricula's sections of the run config: `[pcl]` with its MDN (`[pcl.mdn]`),
`[mega]` and `[vds]`. Each acts only under its curriculum (its `WHEN`) and refuses the
values that cannot run through its own `check()`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from pcljax.config_fields import Condition, require, traced


@dataclass(frozen=True)
class MDNConfig:
    """The mixture density network p(future achieved goal | s, a) and its training."""

    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths (each block: Dense, nonlinearity, BatchNorm, Dropout)."""
    num_mixtures: int = 8
    """Gaussian components K of the mixture."""
    activation: str = "relu"
    """Nonlinearity of the hidden blocks: relu, tanh or gelu."""
    dropout: float = 0.1
    """Dropout rate of the hidden blocks."""
    min_scale: float = 1e-3
    """Floor added to the softplus scales."""
    optimizer: str = "adam"
    """sgd or adam (the paper's: SGD)."""
    learning_rate: float = traced(1e-3)
    """Learning rate of the MDN's optimiser."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global norm."""
    batch_size: int = 256
    """Transitions per MDN update."""
    train_every: int = 4
    """Env steps (per run) between MDN updates."""
    target: str = "future"
    """What the MDN predicts: "future", f(s_{t+k}) of the same episode (eq. 3), or "next",
    f(s_{t+1})."""
    lambda1: float = traced(1.0)
    """Weight of the mean negative log-likelihood in the loss."""
    lambda2: float = traced(0.1)
    """Weight of the L2 term (the mean square of the kernel weights) in the loss."""
    lambda3: float = traced(1.0)
    """Weight of the KL term KL(q || p) in the loss."""
    kl_samples: int = 16
    """Monte-Carlo samples per input for the KL term."""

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

    strategy: str = "uniform"
    """Selection strategy among the goals in the band: uniform, weighted or multiweighted."""
    adaptive_quantiles: bool = False
    """Move the quantiles with the recent success rate (section 3.2)."""
    num_samples: int = 1000
    """Candidate goals M per proposal."""
    candidates: str = "uniform"
    """Where candidates come from: "uniform" (the env's goal space) or "mdn"."""
    score: str = "box"
    """Candidates' score: "box", P(g in C | s0, a) (eq. 4), or "density", p(g | s0, a)."""
    box_half_width: float | None = None
    """Half-width eps of the box C; None: the env's success tolerance."""
    q_lower: float = traced(0.2)
    """Lower quantile of the scores: candidates below it are dropped."""
    q_upper: float = traced(0.9)
    """Upper quantile of the scores: candidates above it are dropped."""
    warmup_episodes: int = 20
    """Episodes with uniform goals before the MDN proposes.

    And until the MDN's first update, which waits for the agent's warm-up.
    """
    beta1: float = traced(1.0, MULTIWEIGHTED)
    """Multiweighted: weight of the uncertainty p(1 - p)."""
    beta2: float = traced(1.0, MULTIWEIGHTED)
    """Multiweighted: weight of the learning progress |p - p_old|."""
    beta3: float = traced(1.0, MULTIWEIGHTED)
    """Multiweighted: weight of the novelty, the distance to the recent goals."""
    recent_goals: int = 50
    """Chosen goals remembered for the novelty term."""
    window: int = 20
    """Adaptive quantiles: episode outcomes N in the success-rate window."""
    success_target: float = traced(0.5, ADAPTIVE)
    """Adaptive quantiles: the target success rate sr_target."""
    alpha: float = traced(1.05, ADAPTIVE)
    """Adaptive quantiles: base alpha of the streak factor alpha^s."""
    quantile_lr: float = traced(0.01, ADAPTIVE)
    """Adaptive quantiles: step lambda of the quantiles' moves."""
    q_lower_min: float = traced(0.0, ADAPTIVE)
    """Adaptive quantiles: the lowest `q_lower` may go."""
    q_lower_max: float = traced(0.6, ADAPTIVE)
    """Adaptive quantiles: the highest `q_lower` may go."""
    q_upper_min: float = traced(0.61, ADAPTIVE)
    """Adaptive quantiles: the lowest `q_upper` may go."""
    q_upper_max: float = traced(1.0, ADAPTIVE)
    """Adaptive quantiles: the highest `q_upper` may go."""
    mdn: MDNConfig = field(default_factory=MDNConfig)
    """The MDN that scores the candidates (`[pcl.mdn]`)."""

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

    num_candidates: int = 100
    """Candidates per proposal, drawn from the stored achieved goals.

    Source: train_mega.py --num_sampled_ags 100.
    """
    kde_samples: int = 10_000
    """Achieved goals drawn from the replay at each refit: the KDE's points and the
    candidates' pool.

    Source: density.py RawKernelDensity samples=10000.
    """
    bandwidth: float = traced(0.1)
    """Gaussian kernel bandwidth on goals standardised by the drawn sample's mean and std.

    Source: train_mega.py --bandwidth 0.1, --kde_kernel gaussian; density.py
    normalize=True.
    """
    refit_every: int | None = None
    """Env steps (per run) between refits; None: the agent's train_every.

    Source: mrl refits at every optimisation step (train_mega.py ag_kde
    optimize_every=1).
    """
    use_cutoff: bool = True
    """Drop candidates whose value is below the cutoff.

    Source: train_mega.py, on unless --no_cutoff.
    """
    initial_cutoff: float = traced(-3.0, MEGA_CUTOFF)
    """The cutoff's start and ceiling, in mrl's value units (minus the discounted steps
    to the goal; see `pcljax.mega`).

    Source: continuous_off_policy.py initial_cutoff -3.
    """
    cutoff_step: float = traced(1.0, MEGA_CUTOFF)
    """The cutoff's move when the window's success rate leaves [success_low,
    success_high]: down (more goals kept) above, up below.

    Source: curiosity.py, 1.
    """
    success_low: float = traced(0.3, MEGA_CUTOFF)
    """Success rate below which the cutoff moves up.

    Source: curiosity.py cutoff_success_threshold (0.3, 0.7).
    """
    success_high: float = traced(0.7, MEGA_CUTOFF)
    """Success rate above which the cutoff moves down.

    Source: curiosity.py cutoff_success_threshold (0.3, 0.7).
    """
    cutoff_window: int = 10
    """Episodes between moves of the cutoff.

    Source: curiosity.py successes_deque maxlen 10.
    """
    omega: bool = False
    """OMEGA: keep the env's goal with probability alpha unless its value is below the
    cutoff.

    alpha = 1 / max(omega_beta + an estimate of KL(env goals || achieved goals), 1).
    Source: train_mega.py --transition_to_dg; curiosity.py
    CuriosityAlphaMixtureModule.
    """
    omega_every: int | None = None
    """Env steps (per run) between estimates of alpha, a multiple of the refit period;
    None: 100 refits.

    Source: the module's optimize_every=100, counted in optimisation steps, at each of
    which mrl refits.
    """
    omega_samples: int = 1000
    """Env goals whose KDE and log-densities estimate the KL.

    Source: num_samples = 1000.
    """
    omega_beta: float = traced(-3.0, MEGA_OMEGA)
    """The KL's offset in alpha.

    Source: curiosity_beta, default -3.
    """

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

    ensemble_size: int = 3
    """Q functions in the ensemble.

    Source: vds_config.py size_ensemble 3.
    """
    num_candidates: int = 1000
    """Candidate goals per proposal, uniform over the goal space.

    Source: vds_config.py presample_size 1000; config.py n_candidates 1000.
    """
    hidden: tuple[int, ...] | None = None
    """Hidden layers of each Q function; None: the agent's.

    Source: vds_config.py builds the ensemble with the agent's hidden and layers.
    """
    learning_rate: float = traced(1e-3)
    """Adam learning rate of the ensemble.

    Source: vds_config.py ve_lr 1e-3.
    """
    batch_size: int = 256
    """Transitions per member and update, each member its own.

    Source: vds_config.py ve_batch_size 256 (value_ensemble_v1.py splits one draw
    between the members).
    """
    tau: float = traced(0.00128)
    """Polyak rate of the members' targets per update.

    Source: vds_config.py polyak 0.95 once per cycle of ve_n_batches 40 updates:
    1 - 0.95^(1/40) per update.
    """
    train_every: int | None = None
    """Env steps (per run) between updates; None: the agent's train_every.

    Source: vds.py trains the ensemble on as many batches as the agent (ve_n_batches =
    n_batches 40 a cycle).
    """
    her_ratio: float = traced(0.0)
    """Share of each ensemble batch relabelled with a future achieved goal (HER "future").

    Source: vds_config.py ve_replay_strategy "none", 0.
    """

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
