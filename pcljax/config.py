"""Run configuration schema: `TrainConfig`, the top-level values and one section per
component as nested frozen dataclasses, each refusing the values that cannot run through
its own `check()`.

The agents' sections and the replay's live in `pcljax.config_agents`, the curricula's
in `pcljax.config_curricula`, and what a field is (static, or `traced` with its
`Condition`) in `pcljax.config_fields`. `pcljax.traced` reads the traced declarations;
`pcljax.config_files` loads, writes and resolves configs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from pcljax.config_agents import AgentConfig, ReplayConfig, SACConfig, TD3Config
from pcljax.config_curricula import MEGAConfig, PCLConfig, VDSConfig
from pcljax.config_fields import require


@dataclass(frozen=True)
class TrainConfig:
    """A batch of runs: the env, the curriculum, the agent, how long and how many, and
    each component's section."""

    env: str = "dc_motor"
    """The env's name (`envs.make`): dc_motor or point_maze/<maze>."""
    env_options: dict = field(default_factory=dict)
    """Constructor arguments of the env, e.g. {"success_tolerance": 0.025}."""
    curriculum: str = "uniform"
    """The goal curriculum: uniform, pcl, mega or vds."""
    agent: str = "sac"
    """The agent (`pcljax.agent`): "sac" or "td3"; its settings are the section of that name."""
    steps: int = 150_000
    """Env steps per run (summed over its parallel envs)."""
    seeds: int = 1
    """Seeds per combination of `vary`."""
    seed: int = 0
    """Seed of the first run: each combination of `vary` runs seeds seed .. seed+seeds-1."""
    num_envs: int = 1
    """Envs each run steps in parallel."""
    eval_every: int = 5000
    """Env steps (per run) between coverage evaluations."""
    checkpoint_every: int = 25_000
    """Env steps (per run) between checkpoints.

    Taken at the first evaluation at or after each multiple; the end of a run, a stop
    request and a divergence checkpoint too.
    """
    run_updates: str = "auto"
    """How the agent updates of a batch of runs execute: "vmapped", "sequential" or "auto".

    "vmapped": one batched program; "sequential": one run after another (for a single
    device); "auto": sequential on a single CPU device for large networks, where batched
    matmuls were slower (see `execution.sequential_updates`).
    """
    eval_policy: str = "deterministic"
    """The policy of coverage evaluations: "deterministic" or "exploring".

    "deterministic": tanh of the mean (the paper's attempts); "exploring": the behaviour
    policy with its noise frozen at the evaluation's start (the authors' evaluator, one
    stochastic pass under gSDE; fresh noise every step for the Gaussian). Attempts per
    goal: env_options.eval_attempts.
    """
    heldout: bool = True
    """Also evaluate the env's held-out goals at each coverage evaluation.

    With the same policy and attempts per goal as the evaluation, on
    `GoalEnv.heldout_goals` where the env has them: the success rate `heldout_success`,
    on which options and defaults are chosen (results are reported on coverage).
    """
    sac: SACConfig = field(default_factory=SACConfig)
    """SAC's settings (`[sac]`), used under agent "sac"."""
    td3: TD3Config = field(default_factory=TD3Config)
    """TD3's settings (`[td3]`), used under agent "td3"."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """The replay buffer (`[replay]`)."""
    pcl: PCLConfig = field(default_factory=PCLConfig)
    """PCL's settings (`[pcl]`), used under curriculum "pcl"."""
    mega: MEGAConfig = field(default_factory=MEGAConfig)
    """MEGA's settings (`[mega]`), used under curriculum "mega"."""
    vds: VDSConfig = field(default_factory=VDSConfig)
    """VDS's settings (`[vds]`), used under curriculum "vds"."""
    vary: dict = field(default_factory=dict)
    """Traced hyperparameters to vary across runs, e.g. {"sac.learning_rate": [1e-3, 3e-4]}.

    Every combination x `seeds` runs, all in one compiled program (`traced.variants`).
    """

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
        require(getattr(self, self.agent).go_explore_prob == 0
                or self.env_options.get("end_at_success") is False,
                f"{self.agent}.go_explore_prob has no effect while episodes end at success: "
                "set env_options.end_at_success=false")
        self.replay.check(self.num_envs)
        self.pcl.check(self.replay.capacity)
        if self.curriculum == "mega":
            self.mega.check()
        if self.curriculum == "vds":
            self.vds.check(self.replay.capacity)
