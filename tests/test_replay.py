"""Ring-buffer wrap-around and same-episode future / previous sampling."""

import jax
import jax.numpy as jnp
import numpy as np

from pcljax import replay as rb


def fill(episode_lengths_per_env, capacity):
    """Store episodes of given lengths per env (lock-step adds); obs = (env, episode, t)."""
    E = len(episode_lengths_per_env)
    state = rb.init(capacity, E, 3, 1, 1)
    counters = [[0, 0] for _ in range(E)]  # (episode index, t)
    total = 40
    for _ in range(total):
        obs, done = [], []
        for e, lengths in enumerate(episode_lengths_per_env):
            ep, t = counters[e]
            obs.append([e, ep, t])
            finished = t + 1 == lengths[ep % len(lengths)]
            done.append(finished)
            counters[e] = [ep + 1, 0] if finished else [ep, t + 1]
        obs = jnp.asarray(obs, jnp.float32)
        state = rb.add(state, obs, jnp.zeros((E, 1)), jnp.zeros(E), obs + jnp.array([0, 0, 1.0]),
                       jnp.zeros(E), jnp.zeros((E, 1)), jnp.asarray(done))
    return state


def test_wrap_around_keeps_the_newest():
    state = fill([[5]], capacity=16)
    assert int(state.size) == 16 and int(state.pointer) == 40 % 16
    stored_t = sorted(np.asarray(state.obs[:, 0, 1] * 5 + state.obs[:, 0, 2]).tolist())
    assert stored_t == list(range(24, 40))  # the 16 newest of 40 steps
    index = rb.sample_indices(state, jax.random.key(0), 4096)
    assert set(np.unique(np.asarray(index.slot)).tolist()) == set(range(16))


def test_sampling_before_full_uses_filled_slots_only():
    state = rb.init(100, 2, 3, 1, 1)
    for _ in range(7):
        state = rb.add(state, jnp.ones((2, 3)), jnp.zeros((2, 1)), jnp.zeros(2), jnp.ones((2, 3)),
                       jnp.zeros(2), jnp.zeros((2, 1)), jnp.zeros(2, bool))
    index = rb.sample_indices(state, jax.random.key(1), 1000)
    assert int(index.slot.max()) == 6 and int(index.slot.min()) == 0
    assert set(np.asarray(index.env).tolist()) == {0, 1}


def test_future_is_same_episode_and_not_earlier():
    state = fill([[3, 7, 4], [6, 2]], capacity=16)
    index = rb.sample_indices(state, jax.random.key(2), 4096)
    future = rb.future_index(state, index, jax.random.key(3))
    now = np.asarray(state.obs[index.slot, index.env])
    later = np.asarray(state.obs[future.slot, future.env])
    np.testing.assert_array_equal(now[:, :2], later[:, :2])  # same env, same episode
    assert np.all(later[:, 2] >= now[:, 2])
    # every remaining step of the episode is reachable: the offsets cover [0, remaining)
    remaining = np.asarray(rb.episode_remaining(state, index))
    offsets = later[:, 2] - now[:, 2]
    assert np.all(offsets < remaining)
    for r in np.unique(remaining):
        picks = offsets[remaining == r]
        if picks.size > 200:
            assert set(np.unique(picks).tolist()) == set(range(int(r)))


def test_running_episode_future_stops_at_newest_step():
    state = fill([[100]], capacity=64)  # one episode still running at t = 39
    index = rb.Sample(slot=jnp.array([35]), env=jnp.array([0]))
    assert int(rb.episode_remaining(state, index)[0]) == 5
    futures = rb.future_index(state, rb.Sample(jnp.full(500, 35), jnp.zeros(500, int)),
                              jax.random.key(0))
    t = np.asarray(state.obs[futures.slot, 0, 2])
    assert set(t.tolist()) == {35, 36, 37, 38, 39}


def test_previous_index_validity():
    state = fill([[5]], capacity=16)
    # newest step: t = 39 -> episode 7, t 4; 3 steps earlier is t 1 of the same episode
    newest = rb.Sample(slot=jnp.array([(40 - 1) % 16]), env=jnp.array([0]))
    earlier, valid = rb.previous_index(state, newest, 3)
    assert bool(valid[0]) and float(state.obs[earlier.slot[0], 0, 2]) == 1.0
    _, valid = rb.previous_index(state, newest, 5)  # before the episode started
    assert not bool(valid[0])
    # the oldest stored step's predecessor was overwritten
    oldest = rb.Sample(slot=jnp.array([40 % 16]), env=jnp.array([0]))
    assert float(state.obs[oldest.slot[0], 0, 2]) == 4.0
    _, valid = rb.previous_index(state, oldest, 1)
    assert not bool(valid[0])


def test_nbytes_counts_every_array():
    state = rb.init(10, 2, 3, 1, 1)
    assert rb.nbytes(state) == sum(x.nbytes for x in jax.tree.leaves(state))
