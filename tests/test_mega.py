"""MEGA: its KDE against scipy, the cutoff and the least-dense choice on hand-made
candidates, the cutoff's adaptation, and its goals in the goal space and free cells."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import envs
from pcljax import mega
from pcljax import replay as rb
from pcljax.config_fields import ConfigError
from pcljax.config_files import resolve
from pcljax.curriculum import AgentView, make_curriculum
from pcljax.traced import hyperparameters
from pcljax.trainer import make_train


def whitened(rng, n, d):
    """n points in d dimensions whose sample covariance (ddof 1) is exactly I."""
    x = rng.normal(size=(n, d))
    x -= x.mean(axis=0)
    return x @ np.linalg.inv(np.linalg.cholesky(np.cov(x.T).reshape(d, d))).T


@pytest.mark.parametrize("dims, bandwidth", [(1, 0.1), (2, 0.3), (3, 0.7)])
def test_kde_log_density_matches_scipy(dims, bandwidth):
    rng = np.random.default_rng(dims)
    points = whitened(rng, 60, dims)
    x = rng.normal(size=(9, dims)) * 1.5
    # scipy's kernel covariance is bw^2 times the points' covariance, here I
    reference = scipy.stats.gaussian_kde(points.T, bw_method=bandwidth).logpdf(x.T)
    got = mega.kde_log_density(jnp.asarray(x, jnp.float32), jnp.asarray(points, jnp.float32),
                               jnp.float32(bandwidth))
    np.testing.assert_allclose(np.asarray(got), reference, rtol=2e-4, atol=2e-4)


def test_kde_stays_finite_far_from_every_point():
    points = jnp.zeros((5, 2))
    got = mega.kde_log_density(jnp.array([[40.0, 0.0]]), points, jnp.float32(0.1))
    expected = -0.5 * 40.0**2 / 0.01 - np.log(2 * np.pi * 0.01)
    np.testing.assert_allclose(np.asarray(got), [expected], rtol=1e-6)


def test_choice_is_the_least_dense_viable_candidate_else_the_most_valuable():
    log_density = jnp.array([-1.0, -3.0, -2.0, -5.0])
    value = jnp.array([-1.0, -2.0, -10.0, -20.0])
    # viable: 0 and 1; the rarest of those is 1 (3 is rarer but below the cutoff)
    assert int(mega.choose_index(log_density, value, jnp.float32(-5.0))) == 1
    assert int(mega.choose_index(log_density, value, jnp.float32(-1.0))) == 0
    # none viable: the candidate of highest value
    assert int(mega.choose_index(log_density, value, jnp.float32(0.5))) == 0
    # no cutoff: the rarest of all
    assert int(mega.choose_index(log_density, value, jnp.float32(-jnp.inf))) == 3


def discounted(rewards, gamma):
    return sum(r * gamma**t for t, r in enumerate(rewards))


@pytest.mark.parametrize("reward_type, hold", [("hold", 1), ("hold", 10), ("per_step", 1),
                                               ("per_step", 11)])
def test_value_in_steps_and_the_cutoff_floor(reward_type, hold):
    """An episode first within tolerance at step j, staying until its hold completes
    (where it ends): its return under our rewards, mapped to mrl's units, is the return
    of mrl's rewards (-1 at each step before the one that reaches the goal, 0 there)."""
    gamma, R = 0.98, 2.5
    env = envs.make("dc_motor", reward=reward_type, success_hold=hold, sparse_reward=R)
    for j in (1, 3, 40):
        within = [t >= j for t in range(1, j + hold)]  # steps 1 .. success
        ours = [R * w if reward_type == "per_step" else 0.0 for w in within]
        if reward_type == "hold":
            ours[-1] = R
        theirs = [-1.0] * (j - 1) + [0.0]
        q = mega.steps_value(jnp.float32(discounted(ours, gamma)), gamma,
                             env.arrival_value(gamma))
        np.testing.assert_allclose(float(q), discounted(theirs, gamma), rtol=1e-4,
                                   atol=1e-4)
    np.testing.assert_allclose(float(mega.cutoff_floor(jnp.float32(0.995), 50)),
                               -(1 - 0.99**40) / 0.01, rtol=1e-5)


HP = {"initial_cutoff": -3.0, "cutoff_step": 1.0, "success_low": 0.3, "success_high": 0.7}


@pytest.mark.parametrize("cutoff, min_cutoff, rate, expected, moved", [
    (-3.0, -10.0, 0.8, -4.0, True),   # succeeding: more goals kept
    (-3.0, -3.5, 0.7, -3.5, True),    # not below the lowest value seen
    (-5.0, -10.0, 0.2, -4.0, True),   # failing: fewer goals kept
    (-3.0, -10.0, 0.3, -3.0, True),   # not above the initial cutoff
    (-5.0, -10.0, 0.5, -5.0, False),  # in between: unchanged, the window kept
])
def test_cutoff_adaptation(cutoff, min_cutoff, rate, expected, moved):
    new, did = mega.adapt_cutoff(jnp.float32(cutoff), jnp.float32(min_cutoff),
                                 jnp.float32(rate), jnp.float32(-40.0), HP)
    assert float(new) == expected and bool(did) == moved


def curriculum_of(env_name, **overrides):
    config = resolve(env=env_name, curriculum="mega", overrides=[
        f"mega.{k}={v}" for k, v in overrides.items()])
    env = envs.make(config.env, **config.env_options)
    return env, make_curriculum(config, env), hyperparameters(config)


def view(value):
    """An agent view with a zero policy and `value(obs, goals, actions)`."""
    return AgentView(lambda obs, goals: jnp.zeros((obs.shape[0], 1)), value)


def test_the_cutoff_moves_after_a_full_window_and_the_window_restarts():
    env, cur, hp = curriculum_of("dc_motor", cutoff_window=4, num_candidates=3)
    state = cur.init(jax.random.key(0), hp)._replace(fitted=jnp.ones((), bool))
    prepared = {"goals": jnp.array([[0.1], [0.2], [0.3]]),
                "log_density": jnp.array([0.0, -1.0, -2.0]),
                "value": jnp.array([-2.0, -3.5, -50.0]), "env_goal": jnp.array([0.9])}
    for _ in range(3):
        state = cur.update(state, jnp.bool_(True), hp)
    state, goal, info = cur.choose(state, prepared, None, hp)
    # 3 outcomes: no move; viable -2 and -3.5 (>= -3? only -2): candidate 0
    assert float(info["cutoff"]) == -3.0 and float(goal[0]) == pytest.approx(0.1)
    state = cur.update(state, jnp.bool_(True), hp)
    state, goal, info = cur.choose(state, prepared, None, hp)
    # 4 successes of 4: down by 1 to -4, above the lowest value seen (-50 > floor)
    assert float(info["cutoff"]) == -4.0 and int(state.outcome_count) == 0
    assert float(goal[0]) == pytest.approx(0.2)  # -3.5 is now viable and rarer
    assert float(info["viable"]) == pytest.approx(2 / 3)


def test_the_cutoff_waits_for_the_first_refit_and_starts_above_its_floor():
    env, cur, hp = curriculum_of("dc_motor", cutoff_window=2, num_candidates=2)
    state = cur.init(jax.random.key(0), hp)
    prepared = {"goals": jnp.zeros((2, 1)), "log_density": jnp.zeros(2),
                "value": jnp.array([-500.0, -600.0]), "env_goal": jnp.array([0.9])}
    for _ in range(4):
        state = cur.update(state, jnp.bool_(True), hp)
    state, goal, _ = cur.choose(state, prepared, None, hp)
    # unfitted: the env's goal, and neither the cutoff nor its lowest value moved
    assert float(goal[0]) == pytest.approx(0.9)
    assert float(state.cutoff) == -3.0 and float(state.min_cutoff) == -3.0
    # an initial_cutoff below the floor (-80 at gamma 0.99, 200 steps): the floor
    hp_low = {**hp, "mega": {**hp["mega"], "initial_cutoff": jnp.float32(-200.0)}}
    floor = float(mega.cutoff_floor(hp["sac"]["gamma"], env.episode_length))
    assert float(cur.init(jax.random.key(0), hp_low).cutoff) == pytest.approx(
        max(-200.0, floor))


def filled_replay(env, goals):
    """A replay whose achieved goals (next_obs) are `goals` [T, G], one env."""
    T = goals.shape[0]
    replay = rb.init(T, 1, int(env.observation_size), env.action_size, env.goal_size)
    next_obs = jnp.zeros((T, 1, int(env.observation_size))).at[:, 0, :env.goal_size].set(goals)
    return replay._replace(next_obs=next_obs, size=jnp.int32(T))


def test_goals_are_achieved_goals_in_free_maze_cells():
    env, cur, hp = curriculum_of("point_maze/u", kde_samples=64, num_candidates=16)
    # achieved goals in free cells of the maze (the ball's positions)
    achieved = jax.vmap(env.sample_goal)(jax.random.split(jax.random.key(1), 32))
    state = cur.init(jax.random.key(0), hp)
    s0 = jnp.zeros(int(env.observation_size))  # at the map's centre, at rest
    agent = view(lambda obs, goals, actions: -jnp.sum(goals**2, axis=-1))
    proposals = jax.jit(lambda state, key: jax.vmap(
        lambda k: cur.propose(state, k, s0, agent, hp)[1])(jax.random.split(key, 64)))
    before = np.asarray(proposals(state, jax.random.key(3)))
    state, _ = cur.learn(state, jax.random.key(4), filled_replay(env, achieved), agent, hp)
    after = np.asarray(proposals(state, jax.random.key(5)))
    for goals in (before, after):
        assert np.all(goals >= env.goal_low) and np.all(goals <= env.goal_high)
        assert bool(jnp.all(env.is_free(jnp.asarray(goals))))
    pool = np.asarray(achieved)
    assert np.min(np.abs(after[:, None] - pool[None]).max(-1), axis=1).max() < 1e-6


@pytest.mark.parametrize("beta", [-3.0, 0.0])
def test_omegas_mixing_weight_matches_scipy_kdes(beta):
    """alpha = 1 / max(beta + mean log p_dg(d) - mean log p_ag(d), 1), both densities
    scipy's Gaussian KDE (kernel covariance h^2 I on points of covariance I), as mrl's
    sklearn KDEs of the same bandwidth on standardised goals."""
    rng = np.random.default_rng(0)
    h = 0.3
    env_goals = whitened(rng, 50, 2)
    achieved = whitened(rng, 70, 2) + np.array([1.5, 0.0])  # covariance I, shifted away
    log_dg = scipy.stats.gaussian_kde(env_goals.T, bw_method=h).logpdf(env_goals.T)
    log_ag = scipy.stats.gaussian_kde(achieved.T, bw_method=h).logpdf(env_goals.T)
    divergence = np.mean(log_dg - log_ag)
    alpha, got = mega.mixing_weight(jnp.asarray(env_goals, jnp.float32),
                                    jnp.asarray(achieved, jnp.float32), jnp.float32(h),
                                    jnp.float32(beta))
    np.testing.assert_allclose(float(got), divergence, rtol=1e-4)
    np.testing.assert_allclose(float(alpha), 1 / max(beta + divergence, 1), rtol=1e-4)
    # achieved goals that are the env goals themselves: no divergence, alpha 1
    same, _ = mega.mixing_weight(*(jnp.asarray(env_goals, jnp.float32),) * 2, jnp.float32(h),
                                 jnp.float32(beta))
    assert float(same) == 1.0


def test_omega_keeps_the_env_goal_with_probability_alpha_when_it_is_viable():
    _, cur, hp = curriculum_of("dc_motor", num_candidates=2, omega="true")
    state = cur.init(jax.random.key(0), hp)._replace(fitted=jnp.ones((), bool),
                                                     alpha=jnp.float32(0.3))
    prepared = {"goals": jnp.array([[0.1], [0.2]]), "log_density": jnp.array([0.0, -1.0]),
                "value": jnp.array([-1.0, -2.0]), "env_goal": jnp.array([0.9])}

    def kept(state, env_value, n=4000):
        p = {**prepared, "env_value": jnp.float32(env_value)}
        goals, info = jax.vmap(lambda k: cur.choose(state, p, k, hp)[1:])(
            jax.random.split(jax.random.key(1), n))
        env = np.isclose(np.asarray(goals)[:, 0], 0.9)
        np.testing.assert_array_equal(env, np.asarray(info["kept_env_goal"]) == 1)
        # otherwise MEGA's choice: the least dense viable candidate
        assert np.allclose(np.asarray(goals)[~env, 0], 0.2)
        return env.mean()

    # within the cutoff (-3): kept in 30% of 4000 draws (4 standard deviations: 0.029)
    assert abs(kept(state, -2.5) - 0.3) < 0.029
    assert kept(state, -3.5) == 0.0  # below the cutoff: never
    assert kept(state._replace(alpha=jnp.float32(1.0)), -2.5) == 1.0
    # before the first refit: always the env's goal, and not counted as kept by OMEGA
    _, goal, info = cur.choose(state._replace(fitted=jnp.zeros((), bool)),
                               {**prepared, "env_value": jnp.float32(-50.0)},
                               jax.random.key(2), hp)
    assert float(goal[0]) == pytest.approx(0.9) and np.isnan(float(info["kept_env_goal"]))


def test_omegas_alpha_rises_as_the_achieved_goals_cover_the_env_goals():
    """On the DC motor (goals uniform on [goal_low, goal_high]): achieved goals spread
    over the whole goal space give alpha 1 (the env's goals), achieved goals at one end
    a small alpha; the divergence is scipy's on goals standardised by hand by the
    refit's sample; before the first refit alpha stays 0."""
    env, cur, hp = curriculum_of("dc_motor", kde_samples=500, omega="true", omega_samples=400)
    agent = view(lambda obs, goals, actions: jnp.zeros(obs.shape[0]))
    state = cur.init(jax.random.key(0), hp)
    unfitted, metrics = cur.omega(state, jax.random.key(1), None, agent, hp)
    assert float(unfitted.alpha) == 0.0
    low, high = float(env.goal_low[0]), float(env.goal_high[0])
    spread = jnp.linspace(low, high, 500)[:, None]
    corner = low + 0.05 * (high - low) * jnp.linspace(0, 1, 500)[:, None]
    h = float(hp["mega"]["bandwidth"])
    # the env goals `omega` draws: one per key split from its own
    env_goals = np.asarray(jax.vmap(env.sample_goal)(jax.random.split(jax.random.key(3), 400)))
    alphas = {}
    for name, achieved in (("spread", spread), ("corner", corner)):
        fitted, _ = cur.learn(state, jax.random.key(2), filled_replay(env, achieved), agent, hp)
        mixed, metrics = cur.omega(fitted, jax.random.key(3), None, agent, hp)
        alphas[name] = float(mixed.alpha)
        assert float(metrics["alpha"]) == alphas[name]
        sample = np.asarray(fitted.points, float)[:, 0]
        mean, std = sample.mean(), sample.std() + 1e-4
        d, a = (env_goals[:, 0] - mean) / std, (sample - mean) / std
        # scipy's kernel std is bw times the data's (ddof 1): bw = h / std(data)
        log_dg = scipy.stats.gaussian_kde(d, bw_method=h / d.std(ddof=1)).logpdf(d)
        log_ag = scipy.stats.gaussian_kde(a, bw_method=h / a.std(ddof=1)).logpdf(d)
        np.testing.assert_allclose(float(metrics["divergence"]), np.mean(log_dg - log_ag),
                                   rtol=1e-3)
    assert alphas["spread"] == 1.0 and alphas["corner"] < 0.1, alphas


def test_omegas_estimate_has_a_schedule_of_its_own():
    config = resolve(env="dc_motor", curriculum="mega", overrides=[
        "mega.omega=true", "sac.train_every=2"])
    trainer = make_train(config)
    # 100 refits of 2 env steps (one env): 200 iterations
    assert trainer.update_periods() == {"sac": 2, "mega": 2, "mega_omega": 200}
    with pytest.raises(ConfigError, match=r"mega.omega_every \(3\) must be a multiple of the "
                       r"refit period \(2 env steps\)"):
        make_train(resolve(env="dc_motor", curriculum="mega", overrides=[
            "mega.omega=true", "sac.train_every=2", "mega.omega_every=3"]))
    with pytest.raises(ConfigError, match="mega.omega_every has no effect without"):
        resolve(curriculum="mega", overrides=["mega.omega_every=10"])
    with pytest.raises(ConfigError, match="mega.omega_samples must be > 0"):
        resolve(curriculum="mega", overrides=["mega.omega=true", "mega.omega_samples=0"])
