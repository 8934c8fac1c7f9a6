"""The tutorial's deep Q-learning, piece by piece: the target network's refresh, the clipped reward,
a lost life as the end of the return, the exploration schedule and play's epsilon, the screen's
area averaging, the clipped gradient. Each test drives the code through the entry points a reader
of bot_6_train.py and bot_6_dqn.py meets (TrainingGames.step, ReplayBuffer, Learner.learn and
gradient_step, epsilon_at, atari_model.preprocess, bot_6_dqn.play) and checks against numbers
worked out here, not against the code's own expressions."""

import cv2
import numpy as np
import pytest
import torch

import atari_model
import bot_6_dqn
import bot_6_train
import conftest


def cheap_learner(*flags):
    """A QR-DQN learner on the Nature torso, 3 quantiles, batches of 4, float32 on the CPU."""
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--n-quantiles", "3", "--batch-size", "4", *flags])
    args.bf16 = False
    return bot_6_train.Learner(6, args, torch.device("cpu"))


def filled_replay(seed=1, n_envs=2, steps=30):
    """A replay buffer of random frames, actions, 0/1 rewards and a few terminal steps; its draws seeded."""
    rng = np.random.default_rng(seed)
    replay = bot_6_train.ReplayBuffer(n_envs, 1000, 3, 0.99, np.random.default_rng(seed))
    for step in range(steps):
        replay.add(rng.integers(0, 256, (n_envs, 84, 84), dtype=np.uint8), np.full(n_envs, step == 0),
                   rng.integers(6, size=n_envs), rng.choice([0.0, 1.0], size=n_envs).astype(np.float32),
                   rng.random(n_envs) < 0.1)
    return replay


def weights(network):
    return {key: value.clone() for key, value in network.state_dict().items()}


def same(a, b):
    return all(torch.equal(a[key], b[key]) for key in a)


# --- the target network ----------------------------------------------------------------------------

def test_the_target_network_is_the_online_one_of_every_target_update_th_update():
    """--target-update 3: the target stays the network it began as through updates 1 and 2, becomes
    the online network at update 3, keeps update 3's weights through 4 and 5, and takes update 6's."""
    torch.manual_seed(0)
    learner, replay = cheap_learner("--target-update", "3"), filled_replay()
    copied = weights(learner.target)
    assert same(copied, weights(learner.online))
    for update in range(1, 8):
        learner.learn(replay)
        online, target = weights(learner.online), weights(learner.target)
        assert not same(online, copied), update  # the online network learned
        if update % 3 == 0:
            assert same(target, online), f"update {update}: the target is not the online network"
            copied = online
        else:
            assert same(target, copied), f"update {update}: the target changed between copies"
    assert learner.updates == 7


# --- the games: clipped rewards, lost lives --------------------------------------------------------

class RecordingReplay:
    """What TrainingGames.step stores, step by step, in place of a replay buffer."""

    def __init__(self):
        self.rewards, self.terminal, self.first = [], [], []

    def add(self, frames, first, actions, rewards, terminal):
        self.rewards.append(np.array(rewards, dtype=np.float64))
        self.terminal.append(np.array(terminal, dtype=bool))
        self.first.append(np.array(first, dtype=bool))


def test_a_step_stores_the_clipped_reward_and_a_lost_life_ends_the_return():
    """Random play in 4 games of Space Invaders until a life is lost: each step stores the sign of
    its reward (Space Invaders pays 5 to 30 points a hit, the scores count them all) and ends the
    return exactly where a game lost a life, though the game goes on."""
    games = bot_6_train.TrainingGames("SpaceInvaders-v0", 4, "average")
    games.start(seed=0)
    replay, rng = RecordingReplay(), np.random.default_rng(0)
    raw, lost = [], []
    try:
        for _ in range(1000):
            lives, scores = games.lives.copy(), games.scores.copy()
            ended, _ = games.step(rng.integers(games.n_actions, size=4), replay)
            assert ended == []  # a first life is lost long before a game of three ends
            raw.append(games.scores - scores)
            lost.append(games.lives < lives)
            if lost[-1].any() and (np.array(raw) > 1).any():
                break
    finally:
        games.envs.close()
    raw, lost = np.array(raw), np.array(lost)
    assert lost[-1].any() and (raw > 1).any(), "no life lost, or no hit, in 1000 random steps"
    np.testing.assert_array_equal(np.array(replay.rewards), np.sign(raw))  # 0 or 1, whatever the points
    assert set(np.unique(replay.rewards)) == {0.0, 1.0}
    np.testing.assert_array_equal(np.array(replay.terminal), lost)  # terminal where, and only where, a life went
    assert replay.first[0].all() and not np.array(replay.first[1:]).any()  # no game began anew
    assert (games.lives > 0).all()


# --- exploration -----------------------------------------------------------------------------------

def test_exploration_decays_linearly_then_stays_at_its_end():
    args = bot_6_train.parse_args(["--epsilon-start", "1.0", "--epsilon-end", "0.01", "--epsilon-steps", "1000"])
    at = [bot_6_train.epsilon_at(step, args) for step in (0, 250, 500, 1000, 1001, 10**7)]
    assert at == pytest.approx([1.0, 0.7525, 0.505, 0.01, 0.01, 0.01])
    defaults = bot_6_train.parse_args([])  # the lesson's: from 1 to 0.01 over 250,000 steps
    assert [bot_6_train.epsilon_at(step, defaults) for step in (0, 125_000, 250_000, 4_000_000)] == pytest.approx(
        [1.0, 0.505, 0.01, 0.01])


def test_play_takes_a_random_action_with_probability_epsilon():
    """A network that always picks NOOP never scores at epsilon 0: it never fires. At epsilon 1
    play's actions are random: random play's first hit takes 40 to 60 steps, and most of 16 games
    score within 60 (10 of 16 when measured)."""
    network = atari_model.QNetwork(6, 5, screen="average")
    with torch.no_grad():  # Q(s, NOOP) = 1, every other action 0, whatever the screen
        network.head.weight.zero_()
        network.head.bias.zero_()
        network.head.bias[:5] = 1.0
    greedy, _ = bot_6_dqn.play(network, 2, seed=0, epsilon=0.0, max_steps=60)
    explored, _ = bot_6_dqn.play(network, 16, seed=0, epsilon=1.0, max_steps=60)
    assert greedy == [0.0, 0.0]
    assert sum(score > 0 for score in explored) >= 4, explored


# --- the screen ------------------------------------------------------------------------------------

def area_weights(n_in, n_out):
    """[n_out, n_in]: the share of each input pixel under each output pixel's footprint, the
    footprints n_in / n_out input pixels wide side by side (area averaging)."""
    scale = n_in / n_out
    shares = np.zeros((n_out, n_in))
    for i in range(n_out):
        low, high = i * scale, (i + 1) * scale
        for k in range(int(np.floor(low)), int(np.ceil(high))):
            shares[i, k] = min(high, k + 1) - max(low, k)
    return shares / scale


def test_the_screen_is_area_averaged_to_84_by_84():
    """Each of the 84x84 pixels is the mean of the 2.5 x 1.9 screen pixels under it, rounded: on a
    screen of random greys (R = G = B, so the grey conversion keeps them) bilinear sampling lands
    up to a hundred levels off."""
    grey = np.random.default_rng(0).integers(0, 256, (210, 160)).astype(np.uint8)
    screen = np.repeat(grey[:, :, None], 3, axis=2)
    by_hand = area_weights(210, 84) @ grey.astype(np.float64) @ area_weights(160, 84).T
    small = atari_model.preprocess(screen)
    assert small.shape == (84, 84) and small.dtype == np.uint8
    assert np.abs(small - by_hand).max() <= 0.5 + 1e-6  # the mean, rounded to the nearest level
    bilinear = cv2.resize(grey, (84, 84), interpolation=cv2.INTER_LINEAR)
    assert np.abs(bilinear - by_hand).max() > 20  # the case tells the two apart


# --- the gradient step -----------------------------------------------------------------------------

def gradients_at_each_step(learner):
    """The gradients Adam is handed at each step, in the order of the network's parameters."""
    seen, step = [], learner.optimizer.step

    def recording_step(*args, **kwargs):
        seen.append([p.grad.clone() for p in learner.online.parameters()])
        return step(*args, **kwargs)

    learner.optimizer.step = recording_step
    return seen


def norm(gradients):
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in gradients])).item()


def test_gradients_past_the_largest_norm_are_scaled_down_to_it():
    """--max-grad-norm: Adam sees the batch's gradient scaled to that norm, its direction kept (Adam
    normalises each step, so the weights alone would not show it); under it, as it is."""
    handed = {}
    for max_norm in ("1e9", "0.001"):
        torch.manual_seed(0)  # the same network, the same batch
        learner = cheap_learner("--max-grad-norm", max_norm)
        seen = gradients_at_each_step(learner)
        learner.gradient_step(filled_replay())
        assert len(seen) == 1
        handed[max_norm] = seen[0]
    unclipped, clipped = handed["1e9"], handed["0.001"]
    full = norm(unclipped)
    assert full > 0.01  # well past 0.001: clipping has work to do
    assert norm(clipped) == pytest.approx(0.001, rel=1e-4)
    for small, large in zip(clipped, unclipped):
        torch.testing.assert_close(small, large * (0.001 / full), rtol=1e-3, atol=1e-12)
