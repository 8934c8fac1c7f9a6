"""The replay buffer rebuilds exactly the stacks the network saw, and correct n-step returns."""

import numpy as np
import pytest

import atari_model
from bot_6_train import ReplayBuffer


def collect(capacity, steps, n_envs=2, n_step=3, gamma=0.9, seed=0):
    """Fill a buffer from a synthetic stream with known frames, rewards, game ends and lives.

    Frame values encode (game, time) so that any mix-up shows; games end by termination or
    (rarely) by truncation; lost lives are terminal for learning, not for the frame stack.
    """
    rng = np.random.default_rng(seed)
    replay = ReplayBuffer(n_envs, capacity * n_envs, n_step, gamma, np.random.default_rng(seed + 1))
    stack = atari_model.FrameStack(n_envs)
    history = []  # per step: (stacks, actions, rewards, terminal, boundary)
    frame = lambda: rng.integers(0, 256, size=(n_envs, 84, 84), dtype=np.uint8)
    frames = frame()
    for e in range(n_envs):
        stack.reset(e, frames[e])
    first = np.ones(n_envs, dtype=bool)
    for _ in range(steps):
        actions = rng.integers(6, size=n_envs)
        rewards = rng.choice([0.0, 1.0], size=n_envs, p=[0.7, 0.3])
        terminated = rng.random(n_envs) < 0.02
        truncated = ~terminated & (rng.random(n_envs) < 0.01)
        life_lost = rng.random(n_envs) < 0.03
        replay.add(stack.newest, first, actions, rewards, terminated | life_lost)
        history.append((stack.frames.copy(), actions, rewards, terminated | life_lost, terminated | truncated))
        frames = frame()
        ended = terminated | truncated
        stack.push(frames, ~ended)
        for e in np.flatnonzero(ended):
            stack.reset(e, frames[e])
        first = ended
    return replay, history


def expected(history, t, e, n_step, gamma):
    """n-step return, discount and next stack from the recorded stream, or None if truncated."""
    ret, discount = 0.0, gamma**n_step
    for k in range(n_step):
        _, _, rewards, terminal, boundary = history[t + k]
        ret += gamma**k * rewards[e]
        if terminal[e]:
            return ret, 0.0, None
        if boundary[e]:
            return None
    return ret, discount, history[t + n_step][0][e]


@pytest.mark.parametrize("capacity,steps", [(3000, 1500), (400, 1500)])
def test_stacks_and_returns_match_the_stream(capacity, steps):
    n_step, gamma = 3, 0.9
    replay, history = collect(capacity, steps, n_step=n_step, gamma=gamma)
    oldest_step = steps - replay.size
    # frames are random, so a stack's bytes identify the (step, game) it was recorded at
    where = {history[t][0][e].tobytes(): (t, e) for t in range(oldest_step, steps) for e in range(2)}
    seen = 0
    for _ in range(20):
        states, actions, returns, discounts, next_states = replay.sample(64)
        for b in range(64):
            t, e = where[states[b].tobytes()]
            assert actions[b] == history[t][1][e]
            result = expected(history, t, e, n_step, gamma)
            assert result is not None, "a transition crossing a truncation was sampled"
            ret, discount, next_stack = result
            assert returns[b] == pytest.approx(ret)
            assert discounts[b] == pytest.approx(discount)
            if next_stack is not None:
                np.testing.assert_array_equal(next_states[b], next_stack)
            seen += 1
    assert seen == 20 * 64


def test_frames_are_stored_once():
    replay = ReplayBuffer(8, 80_000, 3, 0.99, np.random.default_rng(0))
    per_transition = sum(a.nbytes for a in (replay.frames, replay.actions, replay.rewards,
                                            replay.terminal, replay.first)) / 80_000
    assert per_transition < 7_500
