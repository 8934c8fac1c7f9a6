"""bot_2: one Reward line per game, their average, seeded, and a clear error for a bad --env."""

import re


def test_games_and_average(run):
    result = run("bot_2_random.py", "--episodes", 2)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    scores = [int(re.fullmatch(r"Reward: (\d+)", line).group(1)) for line in lines[:2]]
    assert lines[2] == "Average reward: %.2f" % (sum(scores) / 2)
    assert len(lines) == 3
    assert all(score % 5 == 0 for score in scores)  # SpaceInvaders scores come in steps of 5


def test_seeded(run):
    first = run("bot_2_random.py", "--episodes", 2, "--seed", 5).stdout
    assert first == run("bot_2_random.py", "--episodes", 2, "--seed", 5).stdout
    assert first != run("bot_2_random.py", "--episodes", 2, "--seed", 6).stdout


def test_unknown_env(run):
    result = run("bot_2_random.py", "--env", "SpaceInvadersX-v9", "--episodes", 1)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == \
        "error: unknown environment 'SpaceInvadersX-v9': see gymnasium.registry for the ids on this install"


def test_bad_episodes(run):
    result = run("bot_2_random.py", "--episodes", -1)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "--episodes: must be at least 1" in result.stderr
