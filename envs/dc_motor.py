"""Permanent-magnet DC motor speed control as a goal-conditioned task.

    di/dt = (V - Kb w - Ra i) / La,      dw/dt = (Kt i - B w - Tl) / J

with the parameters of the authors' public motor environment. The model is linear and
time-invariant, so one env step of `dt` seconds under a held voltage is discretised
*exactly* with the zero-order hold: x' = Ad x + Bd [V, Tl], (Ad, Bd) from the matrix
exponential of the augmented system. No integration error, one 2x2 matmul per step.

Observation [w / w_max, i / i_max] with w_max = Kt Vmax / (Ra B + Kt Kb) (the steady
speed at full voltage) and i_max = Vmax / Ra (the stall current). Goal: the normalised
speed in [-1, 1]. Action in [-1, 1], scaled to [-Vmax, Vmax] volts. Success: the speed
stays within `success_tolerance` of the goal for 10 consecutive steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from envs.base import GoalEnv


def continuous_dynamics(
    J: float, B: float, Kb: float, Kt: float, Ra: float, La: float
) -> tuple[np.ndarray, np.ndarray]:
    """(A, Bu) of x = [i, w] with inputs u = [V, Tl]: dx/dt = A x + Bu u."""
    A = np.array([[-Ra / La, -Kb / La], [Kt / J, -B / J]])
    Bu = np.array([[1.0 / La, 0.0], [0.0, -1.0 / J]])
    return A, Bu


def zero_order_hold(A: np.ndarray, Bu: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of dx/dt = A x + Bu u with u held over dt."""
    n, m = Bu.shape
    augmented = np.zeros((n + m, n + m))
    augmented[:n, :n] = A
    augmented[:n, n:] = Bu
    phi = scipy.linalg.expm(augmented * dt)
    return phi[:n, :n], phi[:n, n:]


class DCMotor(GoalEnv):
    """Goal-conditioned DC-motor speed controller (see the module docstring)."""

    success_hold = 10

    def __init__(
        self,
        J: float = 0.01,
        B: float = 0.1,
        Kb: float = 0.01,
        Kt: float = 0.01,
        Ra: float = 1.0,
        La: float = 0.5,
        Tl: float = 0.0,
        v_max: float = 24.0,
        dt: float = 0.5,
        episode_length: int = 200,
        success_tolerance: float = 0.001,
        start_at_rest: bool = False,
        eval_attempts: int = 4,
    ):
        for name, value in dict(J=J, Ra=Ra, La=La, v_max=v_max, dt=dt).items():
            if not value > 0:
                raise ValueError(f"DC motor parameter {name} must be > 0, got {value}")
        super().__init__(
            goal_low=np.array([-1.0]),
            goal_high=np.array([1.0]),
            success_tolerance=success_tolerance,
            episode_length=episode_length,
            eval_attempts=eval_attempts,
        )
        self.params = dict(J=J, B=B, Kb=Kb, Kt=Kt, Ra=Ra, La=La)
        self.Tl = float(Tl)
        self.v_max = float(v_max)
        self.dt = float(dt)
        self.start_at_rest = bool(start_at_rest)
        self.w_max = Kt * v_max / (Ra * B + Kt * Kb)
        self.i_max = v_max / Ra
        A, Bu = continuous_dynamics(J, B, Kb, Kt, Ra, La)
        Ad, Bd = zero_order_hold(A, Bu, dt)
        self._Ad = jnp.asarray(Ad, jnp.float32)
        self._Bd = jnp.asarray(Bd, jnp.float32)
        self._scale = jnp.asarray([self.i_max, self.w_max], jnp.float32)

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 1

    def _observe(self, x: jax.Array) -> jax.Array:
        """[w / w_max, i / i_max] from the physical state x = [i, w]."""
        return (x / self._scale)[::-1]

    def steady_state_current(self, w: jax.Array) -> jax.Array:
        """The current that holds speed w constant: Kt i = B w + Tl."""
        return (self.params["B"] * w + self.Tl) / self.params["Kt"]

    def _reset_physics(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.start_at_rest:
            w = jnp.zeros((), jnp.float32)
        else:
            w = jax.random.uniform(rng, (), minval=-self.w_max, maxval=self.w_max)
        x = jnp.stack([self.steady_state_current(w), w]).astype(jnp.float32)
        return x, self._observe(x)

    def _physics_step(
        self, x: jax.Array, action: jax.Array, steps: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        volts = jnp.clip(action[0], -1.0, 1.0) * self.v_max
        u = jnp.stack([volts, jnp.asarray(self.Tl, jnp.float32)])
        x = self._Ad @ x + self._Bd @ u
        return x, self._observe(x)

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        return obs[..., :1]

    def suggested_target_entropy(self) -> float:
        """Entropy of a Gaussian action noise of std tol / 3 (in normalised volts).

        The steady speed is the action (w / w_max = V / Vmax), so holding the speed within
        the tolerance for 10 steps needs action noise well inside it. SAC's usual -|A|
        keeps the pre-squash std near 0.09: at tol 0.001 no episode of the policy (and no
        relabelled one) then succeeds. log(std) + log(2 pi e) / 2 is -6.6 at tol 0.001,
        -3.4 at tol 0.025 (the tanh squash adds ~0 near the centre).
        """
        std = self.success_tolerance / 3
        return float(np.log(std) + 0.5 * np.log(2 * np.pi * np.e))

    def eval_goals(self) -> np.ndarray:
        """-1.0, -0.8, ..., 0.8: the authors' evaluator's goal set."""
        return (np.arange(-5, 5) / 5).astype(np.float32)[:, None]
