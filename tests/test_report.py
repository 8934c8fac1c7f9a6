"""The tutorial's report line, correct for any number of episodes."""

import numpy as np
import pytest

import bot_common


def parse(line):
    parts = line.split()
    return float(parts[2]), float(parts[7]), float(parts[10]), int(parts[12].rstrip(")"))


def test_one_episode():
    assert bot_common.report_line([1.0], 1) == \
        "100-ep Average: 1.00 . Best 100-ep Average: 1.00 . Average: 1.00 (Episode 1)"


def test_fewer_than_100_episodes_use_them_all():
    rewards = [1.0] * 33 + [0.0] * 66  # 99 episodes
    assert parse(bot_common.report_line(rewards, 99)) == (0.33, 0.33, 0.33, 99)


def test_exactly_100_episodes():
    rewards = [0.0] * 50 + [1.0] * 50
    assert parse(bot_common.report_line(rewards, 100)) == (0.5, 0.5, 0.5, 100)


def test_101_episodes_include_the_last_window():
    # 50 misses then 51 wins: the best window is the last one, which the tutorial's code skipped
    rewards = [0.0] * 50 + [1.0] * 51
    assert parse(bot_common.report_line(rewards, 101)) == (0.51, 0.51, round(51 / 101, 2), 101)


def test_best_window_is_the_maximum_over_all_windows():
    rng = np.random.default_rng(0)
    rewards = rng.integers(0, 2, 500).astype(float)
    expected = max(rewards[i:i + 100].mean() for i in range(401))
    assert parse(bot_common.report_line(rewards, -1))[1] == pytest.approx(round(expected, 2))
    assert bot_common.report_line(rewards, -1).endswith("(Episode -1)")
