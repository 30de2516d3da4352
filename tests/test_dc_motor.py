"""The DC motor against an independent ODE solve, and the env's goal rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import envs


@pytest.fixture(scope="module")
def motor():
    return envs.make("dc_motor")


def reference_step(x, volts, p, dt, Tl=0.0):
    """solve_ivp of di/dt = (V - Kb w - Ra i)/La, dw/dt = (Kt i - B w - Tl)/J."""
    def rhs(_, x):
        i, w = x
        return [(volts - p["Kb"] * w - p["Ra"] * i) / p["La"],
                (p["Kt"] * i - p["B"] * w - Tl) / p["J"]]

    return solve_ivp(rhs, (0, dt), x, rtol=1e-10, atol=1e-12).y[:, -1]


def test_matches_solve_ivp_over_an_episode(motor):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(60, 1)).astype(np.float32)
    state = motor.reset(jax.random.key(3))
    x_ref = np.asarray(state.pipeline_state, np.float64)
    step = jax.jit(motor.step)
    worst = 0.0
    for a in actions:
        state = step(state, jnp.asarray(a))
        x_ref = reference_step(x_ref, float(a[0]) * motor.v_max, motor.params, motor.dt)
        obs_ref = np.array([x_ref[1] / motor.w_max, x_ref[0] / motor.i_max])
        worst = max(worst, np.max(np.abs(np.asarray(state.obs) - obs_ref)))
    assert worst < 1e-5, worst


def test_load_torque_enters_the_dynamics():
    motor = envs.make("dc_motor", Tl=0.05, start_at_rest=True)
    state = motor.reset(jax.random.key(0))
    x0 = np.asarray(state.pipeline_state, np.float64)  # at rest against the load: i = Tl/Kt
    np.testing.assert_allclose(x0, [0.05 / 0.01, 0.0], rtol=1e-6)
    state = motor.step(state, jnp.array([0.3]))
    x_ref = reference_step(x0, 0.3 * motor.v_max, motor.params, motor.dt, Tl=0.05)
    np.testing.assert_allclose(np.asarray(state.pipeline_state), x_ref, rtol=1e-5, atol=1e-6)


def test_normalisation_and_reset(motor):
    assert motor.w_max == pytest.approx(0.01 * 24 / (1 * 0.1 + 0.01 * 0.01))
    states = jax.vmap(motor.reset)(jax.random.split(jax.random.key(1), 512))
    w = np.asarray(states.obs[:, 0])
    assert w.min() >= -1 and w.max() <= 1 and w.std() > 0.5  # uniform on [-1, 1]
    # the reset current is the steady-state current: full voltage holds w_max still
    steady = states.replace(pipeline_state=jnp.asarray(
        [motor.steady_state_current(motor.w_max), motor.w_max], jnp.float32)[None])
    nxt = jax.vmap(motor.step)(jax.tree.map(lambda a: a[:1], steady), jnp.ones((1, 1)))
    np.testing.assert_allclose(np.asarray(nxt.obs[0, 0]), 1.0, atol=1e-5)
    rest = envs.make("dc_motor", start_at_rest=True).reset(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(rest.obs), [0.0, 0.0])


def test_goal_space_and_eval_set(motor):
    assert motor.goal_size == 1 and motor.action_size == 1 and motor.observation_size == 2
    np.testing.assert_allclose(motor.eval_goals()[:, 0], np.arange(-1.0, 0.9, 0.2), atol=1e-6)
    goals = jax.vmap(motor.sample_goal)(jax.random.split(jax.random.key(0), 1000))
    assert float(goals.min()) >= -1 and float(goals.max()) <= 1
    np.testing.assert_allclose(motor.achieved_goal(jnp.array([0.3, -0.2])), [0.3])


def hold_at(motor, goal, w_sequence):
    """Drive the motor's state directly along a speed sequence; return the states."""
    state = motor.reset_with_goal(jax.random.key(0), jnp.array([goal]))
    out = []
    for w in w_sequence:
        # a motor whose speed stays put: set x, then step with the holding voltage
        x = jnp.asarray([motor.steady_state_current(w * motor.w_max), w * motor.w_max])
        state = state.replace(pipeline_state=x.astype(jnp.float32))
        state = motor.step(state, jnp.array([w]))  # steady voltage of speed w is w * Vmax
        out.append(state)
    return out


def test_success_needs_ten_consecutive_steps(motor):
    states = hold_at(motor, 0.5, [0.5] * 12)
    assert [int(s.info["hold"]) for s in states[:10]] == list(range(1, 11))
    assert [float(s.info["success"]) for s in states[:10]] == [0.0] * 9 + [1.0]
    assert float(states[9].reward) == 1.0 and float(states[9].done) == 1.0
    assert float(states[9].info["truncation"]) == 0.0


def test_leaving_the_tolerance_resets_the_hold(motor):
    states = hold_at(motor, 0.5, [0.5] * 9 + [0.503] + [0.5] * 9)
    assert int(states[9].info["hold"]) == 0
    assert all(float(s.info["success"]) == 0.0 for s in states)
    assert int(states[-1].info["hold"]) == 9


def test_truncation_at_time_limit():
    motor = envs.make("dc_motor", episode_length=15)
    state = motor.reset_with_goal(jax.random.key(0), jnp.array([0.9]))
    step = jax.jit(motor.step)
    for _ in range(15):
        state = step(state, jnp.array([-1.0]))
    assert float(state.done) == 1.0 and float(state.info["truncation"]) == 1.0
    assert float(state.reward) == 0.0


@pytest.mark.parametrize("options, message", [
    ({"episode_length": 5}, "shorter than the success hold"),
    ({"success_tolerance": 0.0}, "success_tolerance"),
    ({"J": -1.0}, "J must be > 0"),
    ({"nonsense": 1}, "bad option"),
])
def test_bad_options_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        envs.make("dc_motor", **options)


def test_unknown_env_is_refused():
    with pytest.raises(ValueError, match="unknown environment"):
        envs.make("no_such_env")


def test_suggested_target_entropy_matches_the_gaussian_entropy():
    from scipy.stats import norm

    for tol in (0.001, 0.025):
        motor = envs.make("dc_motor", success_tolerance=tol)
        assert motor.suggested_target_entropy() == pytest.approx(norm(0, tol / 3).entropy())
