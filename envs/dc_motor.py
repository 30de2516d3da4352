"""Permanent-magnet DC motor speed control as a goal-conditioned task.

    di/dt = (V - Kb w - Ra i) / La,      dw/dt = (Kt i - B w - Tl) / J

with the parameters of the authors' public motor environment. The model is linear and
time-invariant, so one env step of `dt` seconds under a held voltage is discretised
*exactly* with the zero-order hold: x' = Ad x + Bd [V, Tl], (Ad, Bd) from the matrix
exponential of the augmented system. No integration error, one 2x2 matmul per step.

Observation [w / w_max, i / i_max] with w_max = Kt Vmax / (Ra B + Kt Kb) (the steady
speed at full voltage) and i_max = Vmax / Ra (the stall current); [w / w_max] alone with
`observe_current=False`. Goal: the normalised speed in [-1, 1]. Action in [-1, 1],
scaled to [-Vmax, Vmax] volts. Success: the speed stays within `success_tolerance` of
the goal for `success_hold` consecutive steps (10).

`dynamics="gym_dcmotor"` replaces the exact step by the one of the authors' public
`gym-dcmotor` 0.2 package (`gym_dcmotor/envs/dcmotor_env.py` `DCMotor.step`, solver in
`numapp.py`), quirks included, so that their setup can be trained as they trained it:
an adaptive Runge-Kutta-Fehlberg 4(5) solver (error tolerance 1e-4, steps of at most
dt) whose every sub-step restarts from the state at the start of the env step (their
loop reads `self._state` before it is updated), so an env step advances the state by
one RK45 step of the last accepted length only, and the motor responds over tens of env
steps instead of ~2. The solver's step size persists from one env step to the next and
is reset to dt at reset, as theirs; it is part of the env state. For a linear ODE the
RKF45 stages collapse to matrix polynomials of hA (the 4th-order solution is
x + h S4(hA) f(x), the error estimate h (hA)^4 (hA / 2080 - I / 780) f(x)), which is
how they are computed here: algebraically the same numbers without the cancellation
that makes the stage-by-stage error estimate useless in float32. The package's success
counter is not reset at `reset` (a success can carry into the next episode); that is
not reproduced.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from envs.base import GoalEnv, load_goal_set

#: error tolerance of the gym-dcmotor package's RK45 (`dcmotor_env.py`, `RK45(..., 1e-4)`)
RK45_TOLERANCE = 1e-4
DYNAMICS = ("exact", "gym_dcmotor")
#: tries of the solver loop after which an env step ends regardless (see `rk45_env_step`)
MAX_TRIES = 10_000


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


class RK45State(NamedTuple):
    """The gym-dcmotor motor's state: x = [i, w] and the solver's carried step size."""

    x: jax.Array
    step_size: jax.Array


def rk45_env_step(A: jax.Array, forcing: jax.Array, x: jax.Array, step_size: jax.Array,
                  dt: float, tolerance: float = RK45_TOLERANCE) -> tuple[jax.Array, jax.Array]:
    """One env step of gym-dcmotor's solver loop for dx/dt = A x + forcing over `dt`.

    Every try starts from `x` (the package's restart quirk); a try of length h is
    accepted when R = |x5 - x4| / h <= tolerance, the time left shrinks by h, and h is
    scaled by (tolerance / (2 R))^(1/4) (by 1 when R = 0) after every try. Returns the
    last accepted try's state and the step size carried to the next env step. After
    `MAX_TRIES` tries the step ends where it is (a guard against a stalled step size
    inside a compiled loop; never reached in the tests, whose steps take ~10-25)."""
    f0 = A @ x + forcing
    eye = jnp.eye(x.shape[0], dtype=x.dtype)
    A4 = jnp.linalg.matrix_power(A, 4)
    log_tolerance = jnp.log(jnp.asarray(tolerance, x.dtype))

    def tries_left(carry):
        return (carry[2] > 0) & (carry[3] < MAX_TRIES)

    def attempt(carry):
        accepted, h, remaining, tries = carry
        h = jnp.minimum(jnp.minimum(h, dt), remaining)
        Z = h * A
        Z2 = Z @ Z
        fourth_order = eye + Z / 2 + Z2 / 6 + Z2 @ Z / 24 + Z2 @ Z2 / 104
        # R = |x5 - x4| / h = h^4 |A^4 (Z / 2080 - I / 780) f0|, in logs: the short last
        # try of a step has R far below float32's range, where R = 0 would stall h
        size = scaled_norm(A4 @ (Z / 2080 - eye / 780) @ f0)
        log_error = 4 * jnp.log(h) + jnp.log(size)
        accept = log_error <= log_tolerance
        accepted = jnp.where(accept, x + h * fourth_order @ f0, accepted)
        remaining = jnp.where(accept, remaining - h, remaining)
        # h *= (tolerance / (2 R))^(1/4), unchanged when R = 0 (the package's rule)
        growth = jnp.exp((log_tolerance - jnp.log(2.0) - log_error) / 4)
        h = h * jnp.where(size > 0, growth, 1.0)
        return accepted, h, remaining, tries + 1

    accepted, step_size, _, _ = jax.lax.while_loop(
        tries_left, attempt, (x, step_size, jnp.asarray(dt, x.dtype), 0))
    return accepted, step_size


def scaled_norm(v: jax.Array) -> jax.Array:
    """Euclidean norm without underflow of the squares: max|v| |v / max|v||."""
    largest = jnp.max(jnp.abs(v))
    safe = jnp.where(largest > 0, largest, 1.0)
    return largest * jnp.sqrt(jnp.sum((v / safe) ** 2))


class DCMotor(GoalEnv):
    """Goal-conditioned DC-motor speed controller (see the module docstring)."""

    REWARDS = (*GoalEnv.REWARDS, "dense")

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
        dynamics: str = "exact",
        observe_current: bool = True,
        success_hold: int = 10,
        reward: str = "hold",
        sparse_reward: float = 1.0,
        end_at_success: bool = True,
    ):
        """`dynamics`: "exact" (zero-order hold) or "gym_dcmotor" (the authors' package
        step, see the module docstring); `reward`: "hold", "per_step" or "dense" (the
        package's -0.1 (w - g)^2 - 0.001 (w' - w)^2 in rad/s)."""
        for name, value in dict(J=J, Ra=Ra, La=La, v_max=v_max, dt=dt).items():
            if not value > 0:
                raise ValueError(f"DC motor parameter {name} must be > 0, got {value}")
        if dynamics not in DYNAMICS:
            raise ValueError(f"unknown dynamics {dynamics!r}; choose one of "
                             f"{', '.join(DYNAMICS)}")
        super().__init__(
            goal_low=np.array([-1.0]),
            goal_high=np.array([1.0]),
            success_tolerance=success_tolerance,
            episode_length=episode_length,
            eval_attempts=eval_attempts,
            success_hold=success_hold,
            reward=reward,
            sparse_reward=sparse_reward,
            end_at_success=end_at_success,
        )
        self.dynamics = dynamics
        self.observe_current = bool(observe_current)
        self.params = dict(J=J, B=B, Kb=Kb, Kt=Kt, Ra=Ra, La=La)
        self.Tl = float(Tl)
        self.v_max = float(v_max)
        self.dt = float(dt)
        self.start_at_rest = bool(start_at_rest)
        self.w_max = Kt * v_max / (Ra * B + Kt * Kb)
        self.i_max = v_max / Ra
        A, Bu = continuous_dynamics(J, B, Kb, Kt, Ra, La)
        Ad, Bd = zero_order_hold(A, Bu, dt)
        self._A, self._Bu = A, Bu
        self._Ad = jnp.asarray(Ad, jnp.float32)
        self._Bd = jnp.asarray(Bd, jnp.float32)
        self._scale = jnp.asarray([self.i_max, self.w_max], jnp.float32)

    @property
    def observation_size(self) -> int:
        return 2 if self.observe_current else 1

    @property
    def action_size(self) -> int:
        return 1

    def _observe(self, x: jax.Array) -> jax.Array:
        """[w / w_max, i / i_max] (or [w / w_max]) from the physical state x = [i, w]."""
        obs = (x / self._scale.astype(x.dtype))[::-1]
        return obs if self.observe_current else obs[:1]

    def steady_state_current(self, w: jax.Array) -> jax.Array:
        """The current that holds speed w constant: Kt i = B w + Tl."""
        return (self.params["B"] * w + self.Tl) / self.params["Kt"]

    def _reset_physics(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.start_at_rest:
            w = jnp.zeros((), jnp.float32)
        else:
            w = jax.random.uniform(rng, (), minval=-self.w_max, maxval=self.w_max)
        x = jnp.stack([self.steady_state_current(w), w]).astype(jnp.float32)
        if self.dynamics == "gym_dcmotor":
            # float64 where JAX has it enabled (the package's own precision, for tests)
            x = x.astype(jnp.result_type(float))
            return RK45State(x, jnp.asarray(self.dt, x.dtype)), self._observe(x)
        return x, self._observe(x)

    def _physics_step(self, state, action: jax.Array, steps: jax.Array):
        volts = jnp.clip(action[0], -1.0, 1.0) * self.v_max
        u = jnp.stack([volts, jnp.asarray(self.Tl, volts.dtype)])
        if self.dynamics == "gym_dcmotor":
            dtype = state.x.dtype
            x, step_size = rk45_env_step(jnp.asarray(self._A, dtype), jnp.asarray(self._Bu, dtype)
                                         @ u.astype(dtype), state.x, state.step_size, self.dt)
            return RK45State(x, step_size), self._observe(x)
        x = self._Ad @ state + self._Bd @ u
        return x, self._observe(x)

    def dense_reward(self, obs: jax.Array, next_obs: jax.Array, goal: jax.Array) -> jax.Array:
        """gym-dcmotor's dense reward, in rad/s: -0.1 (w' - g)^2 - 0.001 (w' - w)^2."""
        w, w_next, g = obs[..., 0], next_obs[..., 0], goal[..., 0]
        error = (w_next - g) * self.w_max
        change = (w_next - w) * self.w_max
        return -0.1 * error**2 - 0.001 * change**2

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

    def heldout_goals(self) -> np.ndarray:
        """50 speeds drawn once uniformly from [-1, 1] (`envs/data/heldout-dc_motor.csv`)."""
        return load_goal_set("heldout-dc_motor")

    def eval_goals(self) -> np.ndarray:
        """-1.0, -0.8, ..., 0.8: the authors' evaluator's goal set."""
        return (np.arange(-5, 5) / 5).astype(np.float32)[:, None]
