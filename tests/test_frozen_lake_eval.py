"""Exact evaluation of FrozenLake policies by dynamic programming over env.unwrapped.P."""

import numpy as np
import pytest

import bot_common


def test_optimal_success_4x4_slippery_is_0_7442():
    env = bot_common.make_frozen_lake("4x4", slippery=True)
    assert bot_common.optimal_success(env) == pytest.approx(0.7442, abs=5e-5)


def test_optimal_success_deterministic_and_8x8():
    assert bot_common.optimal_success(bot_common.make_frozen_lake("4x4", slippery=False)) == 1.0
    assert bot_common.optimal_success(bot_common.make_frozen_lake("8x8")) == pytest.approx(0.913, abs=1e-3)


def test_greedy_policy_of_the_optimum_reaches_it():
    env = bot_common.make_frozen_lake()
    # a best stationary policy for the 4x4 map (left, up, up, up / left, -, left, - / ...)
    policy = [0, 3, 3, 3, 0, 0, 0, 0, 3, 1, 0, 0, 0, 2, 1, 0]
    q = np.eye(4)[policy]
    assert bot_common.greedy_success(env, q) == pytest.approx(0.7402, abs=5e-4)


def monte_carlo(env, policy, games, seed):
    env.reset(seed=seed)
    wins = 0
    for _ in range(games):
        state, _ = env.reset()
        while True:
            state, reward, terminated, truncated, _ = env.step(policy[state])
            if terminated or truncated:
                wins += reward > 0
                break
    return wins / games


@pytest.mark.parametrize("map_name", ["4x4", "8x8"])
def test_fixed_policy_matches_monte_carlo(map_name):
    env = bot_common.make_frozen_lake(map_name)
    states = np.arange(env.observation_space.n)
    policy = np.where(states % 2 == 0, 1, 2)  # down, right alternating: wins sometimes
    exact = bot_common.greedy_success(env, np.eye(4)[policy])
    games = 20_000
    estimate = monte_carlo(env, policy, games, seed=0)
    sigma = max(np.sqrt(exact * (1 - exact) / games), 1e-3)
    assert 0.01 < exact < 0.99
    assert abs(estimate - exact) < 4 * sigma


def test_step_limit_matters():
    """The evaluation uses the environment's own step limit: more steps, more success."""
    import gymnasium as gym

    env = bot_common.make_frozen_lake()
    assert env.spec.max_episode_steps == 100
    longer = gym.make("FrozenLake-v1", max_episode_steps=400)
    assert bot_common.optimal_success(env) < bot_common.optimal_success(longer) < 14 / 17
