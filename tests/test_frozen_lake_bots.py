"""bot_3, bot_4, bot_5: output format, determinism, learning, options and bad input."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import bot_3_q_table
import bot_4_q_network
import bot_5_ls
import bot_common
from conftest import ROOT

BOTS = ["bot_3_q_table.py", "bot_4_q_network.py", "bot_5_ls.py"]
REPORT = re.compile(r"^100-ep Average: \d+\.\d\d \. Best 100-ep Average: \d+\.\d\d \. "
                    r"Average: \d+\.\d\d \(Episode (-?\d+)\)$")
GREEDY = re.compile(r"^Greedy policy success: (\d\.\d{3}) \(optimal: (\d\.\d{3})\)$")


@pytest.mark.parametrize("script", BOTS)
def test_output_format(run, script):
    result = run(script, "--episodes", 120, "--report-every", 50)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    episodes = [int(REPORT.match(line).group(1)) for line in lines[:-1]]
    assert episodes == [50, 100, -1]
    success, optimal = GREEDY.match(lines[-1]).groups()
    assert optimal == "0.744" and 0.0 <= float(success) <= 0.744


@pytest.mark.parametrize("script", BOTS)
def test_short_runs_do_not_crash(run_here, script):
    result = run_here(script, "--episodes", 1)
    assert result.returncode == 0, result.stderr
    assert REPORT.match(result.stdout.splitlines()[0]).group(1) == "-1"


@pytest.mark.parametrize("script", BOTS)
def test_same_seed_same_output_other_seed_other_output(run_here, script):
    first = run_here(script, "--episodes", 400, "--seed", 3).stdout
    again = run_here(script, "--episodes", 400, "--seed", 3).stdout
    other = run_here(script, "--episodes", 400, "--seed", 4).stdout
    assert first == again
    assert first != other


@pytest.mark.parametrize("script", BOTS)
def test_map_and_slippery_options(run_here, script):
    result = run_here(script, "--episodes", 200, "--map", "8x8", "--no-slippery")
    assert result.returncode == 0, result.stderr
    assert GREEDY.match(result.stdout.splitlines()[-1]).group(2) == "1.000"
    result = run_here(script, "--episodes", 50, "--map", "8x8")
    assert GREEDY.match(result.stdout.splitlines()[-1]).group(2) == "0.913"


@pytest.mark.parametrize("script", BOTS)
@pytest.mark.parametrize("args", [["--episodes", "0"], ["--episodes", "-3"], ["--episodes", "abc"],
                                  ["--episodes", "2.5"], ["--seed", "x1"], ["--map", "5x5"]])
def test_bad_input_is_one_line_error(run_here, script, args):
    result = run_here(script, *args)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()[-1]) > 0
    assert f"{script}: error:" in result.stderr.strip().splitlines()[-1]


def train_seeds(module, seeds, **kwargs):
    results = []
    for seed in seeds:
        rng = bot_common.seed_everything(seed)
        env = bot_common.make_frozen_lake()
        bot_common.seed_env(env, seed)
        _, q = module.train(env, rng=rng, report_every=0, **kwargs)
        results.append(bot_common.greedy_success(env, q))
    return np.array(results)


# Thresholds from the default runs over seeds 0-9 (README, "Results"): each learner well above
# an untrained policy (below 0.05), allowing for the spread between seeds.
def test_q_table_learns():
    success = train_seeds(bot_3_q_table, range(3))  # measured: 0.187 0.333 0.404 (untrained: below 0.05)
    assert success.min() > 0.1 and success.mean() > 0.25


def test_q_network_learns():
    success = train_seeds(bot_4_q_network, range(3))  # measured: 0.74 on each
    assert np.median(success) > 0.7


def test_least_squares_learns():
    success = train_seeds(bot_5_ls, range(5))  # measured: 0.03 0.12 0.13 0.54 0.16
    assert success.mean() > 0.1


@pytest.mark.parametrize("hidden", [0, 8])
def test_sgd_step_matches_autograd(hidden):
    torch.manual_seed(0)
    network = bot_4_q_network.QNetwork(16, 4, hidden)
    if hidden:  # make sure some hidden units are active and some are not
        torch.nn.init.normal_(network.layer1.bias)
    reference = bot_4_q_network.QNetwork(16, 4, hidden)
    reference.load_state_dict(network.state_dict())
    step = bot_4_q_network.SGDStep(network, learning_rate=0.15)
    optimizer = torch.optim.SGD(reference.parameters(), lr=0.15)
    for state, action, target in [(3, 1, 0.7), (3, 2, -0.2), (15, 0, 1.0), (0, 3, 0.05)]:
        np.testing.assert_allclose(step.q(state), reference(torch.tensor([state]))[0].detach().numpy(),
                                   rtol=1e-5, atol=1e-7)
        step(state, action, target)
        loss = (target - reference(torch.tensor([state]))[0, action]) ** 2
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        for mine, theirs in zip(network.parameters(), reference.parameters()):
            np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(step.q_table(), reference(torch.arange(16)).detach().numpy(), rtol=1e-5, atol=1e-7)


def test_linear_network_starts_as_the_tutorials():
    torch.manual_seed(0)
    weight = bot_4_q_network.QNetwork(16, 4).layer.weight
    assert weight.shape == (4, 16) and weight.min() >= 0 and weight.max() < 0.01
    assert bot_4_q_network.QNetwork(16, 4).layer.bias is None


def test_ridge_refit_is_the_closed_form_solution():
    rng = np.random.default_rng(0)
    model = bot_5_ls.RidgeQ(16, 4, rng)
    states = rng.integers(0, 16, 200)
    labels = rng.random((200, 4))
    for s, y in zip(states, labels):
        model.add(s, y)
    before = model.w.copy()
    model.refit()
    x = np.eye(16)[states]
    closed = np.linalg.inv(x.T @ x + 1e-3 * np.eye(16)) @ x.T @ labels
    np.testing.assert_allclose(model.w, 0.5 * closed + 0.5 * before, rtol=1e-8)


def test_output_piped_into_a_reader_that_stops_early_ends_quietly():
    # a report line per episode is far more than a pipe holds, so the bot writes on after head has gone
    script = os.path.join(ROOT, "bot_3_q_table.py")
    result = subprocess.run(f'"{sys.executable}" "{script}" --report-every 1 | head -1', shell=True,
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert REPORT.match(result.stdout.strip())
    assert result.stderr == ""
