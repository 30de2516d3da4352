"""The evaluation episodes' records: each episode's closest hold against a numpy
reference computed from its recorded path, success exactly where the closest hold is
within tolerance, and the held-out goal set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcljax.evaluate import eval_goal_set, make_evaluate, rollout


def closest_hold_reference(paths: np.ndarray, goals: np.ndarray, hold: int,
                           tolerance: float, distance) -> np.ndarray:
    """From paths [T + 1, N, G]: the largest distance to the goal in each window of
    `hold` consecutive steps after the start, minimised over the windows up to the one
    where the episode ended (its first window within tolerance: the success rule;
    the path is frozen after it)."""
    d = distance(paths[1:], goals[None])  # [T, N]
    held = np.lib.stride_tricks.sliding_window_view(d, hold, axis=0).max(axis=2)  # [W, N]
    within = held < tolerance
    end = np.where(within.any(axis=0), within.argmax(axis=0), len(held) - 1)
    return np.array([held[: end[n] + 1, n].min() for n in range(held.shape[1])])


@pytest.mark.parametrize("offset", [0.0, 0.0008, 0.003])
def test_closest_hold_matches_the_path(offset):
    # the motor's steady speed is the action: a policy that asks for goal + offset holds
    # the speed `offset` away, with noise of its own so the windows differ
    env = envs.make("dc_motor")
    goals = jnp.asarray(eval_goal_set(env))

    def act(policy, x, key):
        noise = 0.0005 * jax.random.normal(key, (x.shape[0], 1))
        return jnp.clip(x[:, -1:] + policy + noise, -1.0, 1.0)

    episodes = jax.jit(lambda key: rollout(env, act, jnp.float32(offset), goals, key,
                                           record=True))(jax.random.key(0))
    paths = np.asarray(episodes.paths, float)
    expected = closest_hold_reference(paths, np.asarray(goals, float), env.success_hold,
                                      env.success_tolerance,
                                      lambda a, g: np.abs(a - g).max(axis=-1))
    np.testing.assert_allclose(np.asarray(episodes.closest), expected, rtol=1e-6, atol=1e-7)
    success = np.asarray(episodes.success) > 0
    np.testing.assert_array_equal(success, expected < env.success_tolerance)
    if offset == 0.003:  # held 3 tolerances away: every episode fails, by about that much
        assert not success.any() and np.all(expected > 2 * env.success_tolerance)


def test_maze_closest_hold_is_the_nearest_approach():
    env = envs.make("point_maze/u", episode_length=40)
    goals = jnp.asarray(env.eval_goals())

    def act(policy, x, key):
        return jnp.zeros((x.shape[0], 2))  # the ball stays where it starts

    episodes = jax.jit(lambda key: rollout(env, act, (), goals, key, record=True))(
        jax.random.key(1))
    paths = np.asarray(episodes.paths, float)
    nearest = np.linalg.norm(paths[1:] - np.asarray(goals)[None], axis=-1).min(axis=0)
    np.testing.assert_allclose(np.asarray(episodes.closest), nearest, rtol=1e-5)


def test_heldout_goals_are_fixed_and_apart_from_the_evaluation_set():
    env = envs.make("dc_motor")
    heldout = env.heldout_goals()
    assert heldout.shape == (50, 1)
    assert np.all((heldout >= env.goal_low) & (heldout <= env.goal_high))
    assert not np.isin(heldout, env.eval_goals()).any()
    # the committed draw: numpy's generator 36, 50 uniform speeds, sorted, 4 places
    expected = np.sort(np.random.default_rng(36).uniform(-1, 1, 50)).round(4)
    np.testing.assert_allclose(heldout[:, 0], expected, atol=1e-6)
    evaluation = make_evaluate(env, lambda policy, x, key: x[:, -1:], heldout)
    assert evaluation.episodes == 50 * env.eval_attempts


def test_stability_numbers_by_hand():
    from benchmarks.stability import run_numbers

    steps = np.array([70_000, 80_000, 90_000, 100_000])
    coverage = np.array([[0.9, 0.2], [0.1, 0.4], [0.5, 0.4], [0.7, 0.8]])
    training = np.array([[0.5, 0.5], [0.9, 0.8], [1.0, 0.6], [0.8, 1.0]])
    heldout = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.9]])
    numbers = run_numbers(steps, coverage, heldout, training, after=80_000)
    # after 80k: the evaluations at 90k and 100k, one change each
    np.testing.assert_allclose(numbers["change"], [0.2, 0.4])
    np.testing.assert_allclose(numbers["best-final"], [0.2, 0.0])
    np.testing.assert_allclose(numbers["final"], [0.7, 0.8])
    np.testing.assert_allclose(numbers["training"], [0.9, 0.8])
    np.testing.assert_allclose(numbers["held-out final"], [0.7, 0.9])
    np.testing.assert_allclose(numbers["held-out late mean"], [0.6, 0.75])
    with pytest.raises(ValueError, match="fewer than 2"):
        run_numbers(steps, coverage, None, training, after=90_000)


def test_stability_comparisons_by_hand(capsys):
    """P(group > first) per number: a group whose runs all score above the first's
    gives 1, one tied run for run gives 0.5 (ties count half), one below 0."""
    from benchmarks.stability import print_comparisons

    first = {"final": np.array([0.2, 0.4, 0.3]), "change": np.array([0.1, 0.1, 0.1])}
    print_comparisons([("base", first),
                       ("above", {"final": np.array([0.5, 0.6, 0.7]), "change": first["change"]}),
                       ("below", {"final": np.array([0.0, 0.1, 0.1])})], reps=200)
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "| P(runs > base) | final | change |"
    above, below = (line.split(" | ") for line in lines[2:])
    assert above[1].startswith("1.000") and above[2].startswith("0.500")
    assert below[1].startswith("0.000") and below[2] == "- |"
