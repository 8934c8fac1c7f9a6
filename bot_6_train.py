"""Bot 6, training -- how the SpaceInvaders network in models/ was made: QR-DQN or C51 with replay and a target network.

The tutorial's two fixes for deep Q-learning are both here: a replay buffer (train on random
past transitions, not on the correlated stream of the last few) and a target network (a frozen
copy that computes the labels, refreshed every TARGET_UPDATE updates). On top of them:

* a distributional head, one of two (`--head`): QR-DQN predicts N quantiles of the return of
  each action, trained with the quantile Huber loss, Q(s, a) their mean; C51 predicts the
  probabilities of N fixed returns from -V_MAX to V_MAX, trained by cross-entropy against the
  target distribution projected onto those returns, Q(s, a) the expected return;
* n-step returns: G = r_t + g r_{t+1} + ... + g^{n-1} r_{t+n-1} + g^n Q_target(s_{t+n}, a*), with
  a* = argmax_a Q_target(s_{t+n}, a), or (`--double-q on`, Double DQN) argmax_a Q_online(s_{t+n}, a):
  the target network then only values the action, so that its errors are not also what picks it;
* a lost life ends the return for learning (no bootstrap), though the game goes on; the game
  score that is logged is the raw one, the rewards used for learning are clipped to -1, 0, +1;
* bootstrapping stops on termination only: transitions whose n steps cross a truncation are
  never sampled, since the state that would follow is not stored.
* replay draws transitions uniformly, or (`--replay prioritized`) in proportion to a power of
  the loss each had when last replayed, its loss then weighed to undo part of that bias.

Training plays `SpaceInvaders-v0`, the environment bot_6 plays (sticky actions 0.25, 2-4 frames
per step), through gymnasium's vector API, with the preprocessing of atari_model; by default the
network sees the average of the last two emulator frames of each step (`--screen`), so that
the lasers, drawn on alternate frames only, show on every screen.
"""

import argparse
import collections
import csv
import glob
import json
import os
import platform
import random
import signal
import sys
import time

import gymnasium as gym
import numpy as np
import torch

import atari_model
import bot_6_dqn
import bot_common

# --- hyperparameters (every one is also an option: --learning-rate, --n-step, ...) ------------
STEPS = 10_000_000  # environment steps (agent decisions) in all, about 3 emulator frames each
NUM_ENVS = 8  # games played side by side while collecting experience
BUFFER_SIZE = 1_000_000  # transitions kept for replay (7 KB each: one 84x84 frame and a few bytes)
BATCH_SIZE = 64  # transitions per gradient update
REPLAY = "uniform"  # how transitions are drawn for replay: "uniform", or "prioritized" by their last loss
PRIORITY_EXPONENT = 0.5  # prioritized: P(i) in proportion to loss_i^alpha (0: uniform) ...
IMPORTANCE_EXPONENT = 0.5  # ... and each loss weighed by P(i)^-beta (1: unbiased), as in Dopamine's Rainbow
TRAIN_EVERY = 16  # environment steps per gradient update: each transition is replayed 4 times
LEARNING_STARTS = 20_000  # environment steps stored (after each start or resume) before learning
REFILL = None  # on --resume: steps stored in the emptied replay buffer before learning (None: LEARNING_STARTS)
LEARNING_RATE = 1e-4  # Adam
ADAM_EPS = 0.01 / 64  # Adam's epsilon as in the QR-DQN paper: 0.01 / batch size
GAMMA = 0.99  # discount factor
N_STEP = 3  # steps of real reward before bootstrapping from the target network
HEAD = "qr"  # the distributional head: "qr" (QR-DQN, quantiles) or "c51" (categorical)
N_QUANTILES = 50  # QR-DQN: quantiles of the return distribution per action
N_ATOMS = 51  # C51: fixed returns (atoms) per action ...
V_MAX = 10.0  # ... evenly spaced from -V_MAX to V_MAX (the clipped rewards keep returns within)
TARGET_UPDATE = 1000  # gradient updates between copies of the online network into the target
DOUBLE_Q = "off"  # "on": the online network picks the next action a*, the target network values it
EPSILON_START, EPSILON_END = 1.0, 0.01  # exploration: probability of a random action ...
EPSILON_STEPS = 250_000  # ... decayed linearly over this many environment steps
MAX_GRAD_NORM = 10.0  # gradient clipping
EVAL_EVERY = 250_000  # environment steps between evaluations on the play environment
EVAL_GAMES = 16  # full games per evaluation: scores vary by about 150 from game to game, so fewer is noise
EVAL_MAX_STEPS = None  # agent steps after which an evaluation game is cut short (None: play it out)
LOG_EVERY = 10_000  # environment steps between rows of train_log.csv
CHECKPOINT_MINUTES = 5.0  # minutes between checkpoints
OUT_DIR = "models"
MODEL_NAME = "SpaceInvaders-v0"  # the best model is written as OUT_DIR/MODEL_NAME.safetensors

# Options that fix the run: read back from the checkpoint on --resume, never changed by it,
# except those of the two groups below when given anew on the command line.
RUN_OPTIONS = ("env", "screen", "seed", "num_envs", "buffer_size", "batch_size", "replay", "priority_exponent",
               "importance_exponent", "train_every", "learning_starts",
               "learning_rate", "adam_eps", "gamma", "n_step", "head", "n_quantiles", "n_atoms", "v_max",
               "target_update", "double_q",
               "epsilon_start", "epsilon_end", "epsilon_steps", "max_grad_norm", "eval_every",
               "eval_games", "eval_max_steps", "log_every", "model_name")
# Options that only decide what is logged, measured and written: on --resume, a value given on
# the command line replaces the checkpoint's (learning goes on exactly as before). A new
# --model-name keeps a shipped model apart from the run's later best networks.
ADJUSTABLE_OPTIONS = ("eval_every", "eval_games", "eval_max_steps", "log_every", "model_name")
# Options that steer learning but may be given anew on --resume, to change the learning rate or
# the replay ratio of a run that has stopped improving: each change is a point [step, value] of
# the option's schedule (`learning_rate_schedule`, ...), kept in the checkpoint and the model
# card, and every row of train_log.csv says the values in use. --screen, --replay and
# --double-q too: a network trained with one choice can go on with the other.
# Each key: its name in messages, and how the curve labels a new value (from a CSV string).
SCHEDULED_OPTIONS = {"learning_rate": ("learning rate", lambda value: f"lr {float(value):g}"),
                     "train_every": ("steps per update", lambda value: f"1 update per {int(value)} steps"),
                     "screen": ("screen", lambda value: f"{value} screen"),
                     "replay": ("replay", lambda value: f"{value} replay"),
                     "double_q": ("double Q", lambda value: f"double Q {value}")}
TRAIN_FIELDS = ["step", "frames", "hours", "games", "score_mean", "score_min", "score_max", "epsilon",
                "loss", "steps_per_s", "learning_rate", "train_every", "screen", "replay", "double_q"]
# Run options newer than the first checkpoints, and the value those checkpoints ran with
OLD_CHECKPOINT_OPTIONS = {"head": "qr", "screen": "last", "replay": "uniform", "double_q": "off"}
TRAINED_KEYS = ("step", "frames", "hours")  # progress["trained"]: how far the online network has learned
EVAL_FIELDS = ["step", "frames", "hours", "games", "score_mean", "score_std", "score_min", "score_max"]
PUBLISHED_SCORES = ((148, "random agent"), (1669, "human"))  # the DQN papers' tables, drawn on the curve
ALGORITHMS = {"qr": "QR-DQN", "c51": "C51"}  # --head: the name in model cards and on the curve


class ReplayBuffer:
    """One ring buffer per game of the vector env, each frame stored once.

    Slot i of game e holds the newest frame o_i of state s_i, the action a_i taken there, the
    clipped reward r_i, `terminal` (no bootstrapping after this step: game over or a lost life)
    and `first` (o_i is the first frame of a game). The stack of 4 frames of s_i is rebuilt
    from slots i-3..i, repeating the game's first frame where the stack would reach into the
    game before: exactly what FrameStack shows the network while playing.
    """

    def __init__(self, n_envs, capacity, n_step, gamma, rng):
        self.capacity = max(capacity // n_envs, n_step + atari_model.STACK + 1)
        shape = (n_envs, self.capacity)
        self.frames = np.zeros(shape + (atari_model.FRAME_SIZE,) * 2, dtype=np.uint8)
        self.actions = np.zeros(shape, dtype=np.uint8)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.terminal = np.zeros(shape, dtype=bool)
        self.first = np.zeros(shape, dtype=bool)
        self.n_envs, self.n_step, self.gamma, self.rng = n_envs, n_step, gamma, rng
        self.pos = 0  # the slot written next, the same for every game
        self.size = 0  # slots written per game

    def add(self, frames, first, actions, rewards, terminal):
        p = self.pos
        self.frames[:, p] = frames
        self.first[:, p] = first
        self.actions[:, p] = actions
        self.rewards[:, p] = rewards
        self.terminal[:, p] = terminal
        self.pos = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def can_sample(self):
        return self.size - 1 - self.n_step >= (atari_model.STACK - 1 if self.size == self.capacity else 0)

    def stacks(self, games, slots):
        """The 4-frame stacks of states (games[k], slots[k]): uint8 [B, 4, 84, 84]."""
        positions = [slots]
        for _ in range(atari_model.STACK - 1):
            newest = positions[-1]
            positions.append(np.where(self.first[games, newest], newest, (newest - 1) % self.capacity))
        return self.frames[games[:, None], np.stack(positions[::-1], axis=1)]

    def n_step_returns(self, games, slots):
        """For transitions (games[k], slots[k]): the n-step return G, the discount g^n (0 where the
        n steps reach a terminal step) and whether the transition can be learned from at all
        (False where its n steps cross a truncation: there is nothing to bootstrap from)."""
        returns = np.zeros(len(slots), dtype=np.float32)
        alive = np.ones(len(slots), dtype=bool)
        valid = np.ones(len(slots), dtype=bool)
        for k in range(self.n_step):
            j = (slots + k) % self.capacity
            returns += alive * self.gamma**k * self.rewards[games, j]
            ends = self.terminal[games, j]
            # a new game starts without a terminal step: truncation
            valid &= ~(alive & ~ends & self.first[games, (j + 1) % self.capacity])
            alive &= ~ends
        return returns, (alive * self.gamma**self.n_step).astype(np.float32), valid

    def batch(self, games, slots, returns, discounts, weights=None):
        return Batch(self.stacks(games, slots), self.actions[games, slots].astype(np.int64), returns, discounts,
                     self.stacks(games, (slots + self.n_step) % self.capacity), weights, (games, slots))

    def sample(self, batch_size):
        """A batch of n-step transitions drawn uniformly among those that can be learned from."""
        full = self.size == self.capacity
        oldest = self.pos if full else 0
        low = atari_model.STACK - 1 if full else 0  # older slots' stacks may be overwritten
        high = self.size - 1 - self.n_step  # slot i + n must already be written
        drawn, found = [], 0  # per draw: games, slots, returns, discounts of the valid transitions
        while found < batch_size:
            g = self.rng.integers(self.n_envs, size=batch_size)
            i = (oldest + self.rng.integers(low, high + 1, size=batch_size)) % self.capacity
            returns, discounts, valid = self.n_step_returns(g, i)
            drawn.append((g[valid], i[valid], returns[valid], discounts[valid]))
            found += int(valid.sum())
        return self.batch(*(np.concatenate(part)[:batch_size] for part in zip(*drawn)))

    def update_priorities(self, where, losses):
        """Uniform replay has no priorities to learn (and copies nothing off the device)."""


# what a replay buffer hands the learner: the n-step transitions, their importance weights
# (None: all alike) and where they are stored (games, slots), to update their priorities
Batch = collections.namedtuple("Batch", "states actions returns discounts next_states weights where")


class SumTree:
    """Non-negative priorities of `size` items, summed pairwise up a binary tree, so that drawing
    an item with probability priority / total and changing priorities take log2(size) steps."""

    def __init__(self, size):
        self.leaves = 1 << max(1, (size - 1).bit_length())  # a power of two, at least `size`
        self.tree = np.zeros(2 * self.leaves)  # node k has children 2k and 2k+1; the root is node 1

    def total(self):
        return self.tree[1]

    def get(self, items):
        return self.tree[items + self.leaves]

    def set(self, items, priorities):
        nodes = items + self.leaves
        self.tree[nodes] = priorities
        while nodes[0] > 1:  # all leaves are at one depth; a node listed twice gets the same sum twice
            nodes = nodes // 2
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]

    def find(self, values):
        """For each value in [0, total): the item where the running sum of priorities passes it."""
        nodes = np.ones(len(values), dtype=np.int64)
        while nodes[0] < self.leaves:
            left = self.tree[2 * nodes]
            right = values >= left
            values = np.where(right, values - left, values)
            nodes = 2 * nodes + right
        return nodes - self.leaves


class PrioritizedReplayBuffer(ReplayBuffer):
    """Replay in proportion to how badly each transition was last predicted (Schaul et al. 2016).

    P(i) = p_i / sum_k p_k with p_i = loss_i^alpha, the loss of transition i when it was last
    replayed (a new transition gets the largest priority so far, so that it is seen soon);
    learning weighs each sampled loss by w_i = (P(i) / min_batch P)^-beta, which undoes part of
    the bias of not sampling uniformly. Only transitions that can be learned from have a
    priority above zero: a slot gets its priority once its n steps are stored, and loses it when
    it is rewritten or when its frame stack would reach into frames already overwritten.
    """

    def __init__(self, n_envs, capacity, n_step, gamma, rng, priority_exponent, importance_exponent):
        super().__init__(n_envs, capacity, n_step, gamma, rng)
        self.priorities = SumTree(self.n_envs * self.capacity)  # item e * capacity + slot
        self.alpha, self.beta = priority_exponent, importance_exponent
        self.largest = 1.0
        self.every_game = np.arange(self.n_envs)

    def items(self, games, slots):
        return games * self.capacity + slots

    def add(self, frames, first, actions, rewards, terminal):
        p = self.pos
        super().add(frames, first, actions, rewards, terminal)
        at = lambda slot: np.full(self.n_envs, slot % self.capacity)
        slots, priorities = [at(p)], [np.zeros(self.n_envs)]  # the new slot's n steps are still to come
        if self.size == self.capacity:  # this stack now reaches into the frame just written
            slots.append(at(p + atari_model.STACK - 1))
            priorities.append(np.zeros(self.n_envs))
        if self.size > self.n_step:  # the slot n steps back now has all its rewards
            slots.append(at(p - self.n_step))
            priorities.append(np.where(self.n_step_returns(self.every_game, slots[-1])[2], self.largest, 0.0))
        games = np.tile(self.every_game, len(slots))
        self.priorities.set(self.items(games, np.concatenate(slots)), np.concatenate(priorities))

    def can_sample(self):
        return self.priorities.total() > 0

    def sample(self, batch_size):
        """A batch drawn in proportion to priority, one draw from each of batch_size equal parts
        of the total, with its importance weights."""
        total = self.priorities.total()
        values = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
        items = self.priorities.find(np.minimum(values, np.nextafter(total, 0)))
        chosen = self.priorities.get(items)
        while not chosen.all():  # rounding in the sums can land on an empty item: draw those again
            again = chosen == 0
            items[again] = self.priorities.find(self.rng.random(int(again.sum())) * total)
            chosen = self.priorities.get(items)
        weights = (chosen / chosen.min()) ** -self.beta
        games, slots = np.divmod(items, self.capacity)
        return self.batch(games, slots, *self.n_step_returns(games, slots)[:2], weights.astype(np.float32))

    def update_priorities(self, where, losses):
        """Each replayed transition's new priority: its loss^alpha (a little above zero, so that
        it can be drawn again). losses: an array, or a tensor on any device."""
        if isinstance(losses, torch.Tensor):
            losses = losses.cpu().numpy()
        priorities = (np.asarray(losses, dtype=np.float64) + 1e-6) ** self.alpha
        self.largest = max(self.largest, float(priorities.max()))
        self.priorities.set(self.items(*where), priorities)


def quantile_huber_loss(predicted, target):
    """QR-DQN loss of each transition [B], between predicted quantiles [B, N] and target samples [B, N'].

    L_b = sum_i mean_j |tau_i - 1{u_ij < 0}| * huber(u_ij),  u_ij = target_j - predicted_i,
    with tau_i = (2i + 1) / 2N the quantile fractions that predicted_i estimates.
    """
    n = predicted.shape[1]
    tau = (torch.arange(n, device=predicted.device, dtype=torch.float32) + 0.5) / n
    u = target[:, None, :] - predicted[:, :, None]
    huber = torch.where(u.abs() <= 1.0, 0.5 * u * u, u.abs() - 0.5)
    weight = (tau[None, :, None] - (u.detach() < 0).float()).abs()
    return (weight * huber).mean(dim=2).sum(dim=1)


def of_action(outputs, actions):
    """Each row's outputs [B, N] for its action, from [B, A, N]."""
    return outputs.take_along_dim(actions[:, None, None], dim=1).squeeze(1)


def quantile_target(target_net, next_chosen, returns, discounts):
    """QR-DQN's target samples [B, N]: G + g^n times the target network's quantiles of a*, `next_chosen`."""
    return returns + discounts * next_chosen


def categorical_target(target_net, next_chosen, returns, discounts):
    """C51's target probabilities [B, N]: the target network's distribution of a* (from its logits
    `next_chosen`), its atoms moved to G + g^n z_i, projected back onto the atoms."""
    return categorical_projection(returns + discounts * target_net.support, next_chosen.softmax(dim=1),
                                  target_net.v_max)


def categorical_loss(predicted, target):
    """C51 loss of each transition [B]: the cross-entropy -sum_i m_i log p_i between target m and
    predicted logits [B, N]."""
    return -(target * predicted.log_softmax(dim=1)).sum(dim=1)


def categorical_projection(values, probabilities, v_max):
    """Project a distribution with mass `probabilities` [B, N] on returns `values` [B, N] onto the
    N evenly spaced atoms from -v_max to v_max (C51): each value's mass is split between its two
    neighbouring atoms in proportion to closeness; values beyond the ends go to the end atoms."""
    n = probabilities.shape[1]
    position = ((values + v_max) * ((n - 1) / (2 * v_max))).clamp(0, n - 1)  # in atom units, 0..n-1
    lower, upper = position.floor().long(), position.ceil().long()
    upper_share = position - lower  # 0 where the value falls on an atom: all of it goes to `lower`
    projected = torch.zeros_like(probabilities)
    projected.scatter_add_(1, lower, probabilities * (1 - upper_share))
    projected.scatter_add_(1, upper, probabilities * upper_share)
    return projected


# --head: how each head turns the target network's output into its target, and its loss
HEAD_RULES = {"qr": (quantile_target, quantile_huber_loss), "c51": (categorical_target, categorical_loss)}


def make_replay(args, rng):
    if args.replay == "prioritized":
        return PrioritizedReplayBuffer(args.num_envs, args.buffer_size, args.n_step, args.gamma, rng,
                                       args.priority_exponent, args.importance_exponent)
    return ReplayBuffer(args.num_envs, args.buffer_size, args.n_step, args.gamma, rng)


def crossed(step, advance, every):
    """How many multiples of `every` the step counter passed in its last advance."""
    return step // every - (step - advance) // every


def epsilon_at(step, args):
    fraction = min(step / args.epsilon_steps, 1.0)
    return args.epsilon_start + fraction * (args.epsilon_end - args.epsilon_start)


def make_vector_env(env_id, n, screen):
    # the env checker's per-step checks are needless for ale-py's own, well-tested envs
    return gym.vector.SyncVectorEnv([lambda: atari_model.make_env(env_id, screen, disable_env_checker=True)
                                     for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def use_bf16(precision, device):
    """bf16 compute (weights stay float32) where the hardware has it: AMX or AVX512-BF16 CPUs, GPUs.

    On this project's 2-core Xeon it makes a gradient update about 1.5 times faster; elsewhere
    on a CPU it would be slower than float32, so 'auto' keeps float32 there.
    """
    if precision == "fp32":
        return False
    if device.type == "cuda":
        supported = torch.cuda.is_bf16_supported()
    else:
        supported = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    if precision == "bf16" and not supported:
        raise bot_common.UserError("--precision bf16: this machine has no fast bf16 arithmetic; use auto or fp32")
    return supported


def hardware():
    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    if torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} + {os.cpu_count()} CPU cores"
    return f"{os.cpu_count()} CPU cores ({cpu}), no GPU"


class Run:
    """The files of one training run in --out: checkpoint, logs, curve, best model, evaluated networks."""

    def __init__(self, out):
        self.out = out
        self.checkpoint = os.path.join(out, "checkpoint.pt")
        self.train_log = os.path.join(out, "train_log.csv")
        self.eval_log = os.path.join(out, "eval_log.csv")
        self.curve = os.path.join(out, "learning_curve.png")
        self.evaluated_dir = os.path.join(out, "evaluated")
        self.last = os.path.join(out, "last.safetensors")  # written by --export
        self.average = os.path.join(out, "average.safetensors")  # written by --average

    def best_model(self, model_name):
        """Where the best network is kept: --model-name, which a resumed run reads from its checkpoint."""
        return os.path.join(self.out, model_name + ".safetensors")

    def evaluated(self, step):
        """Where the network evaluated at `step` is kept."""
        return os.path.join(self.evaluated_dir, f"step-{step:09d}.safetensors")

    def evaluated_networks(self):
        """The kept evaluated networks, oldest first (the step in their names is zero-padded)."""
        return sorted(glob.glob(os.path.join(self.evaluated_dir, "step-*.safetensors")))

    def start_logs(self, step, schedules):
        """Keep log rows up to `step` (the checkpoint's): the curve stays continuous over resumes.

        Rows written before a scheduled option's column existed get the value of its schedule."""
        for path, fields in ((self.train_log, TRAIN_FIELDS), (self.eval_log, EVAL_FIELDS)):
            rows = []
            if os.path.exists(path):
                with open(path, newline="") as f:
                    rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
            for key in SCHEDULED_OPTIONS:
                if key in fields:
                    for r in rows:
                        r[key] = r.get(key) or scheduled_value(schedules[key], int(r["step"]))

            def write(tmp, rows=rows, fields=fields):
                with open(tmp, "w", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=fields)
                    writer.writeheader()
                    writer.writerows(rows)

            bot_common.atomic_write(path, write)

    def append(self, path, fields, row):
        with open(path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=fields).writerow(row)

    def plot(self, args):
        plot_curve(self.train_log, self.eval_log, self.curve, title=f"{args.env}, {ALGORITHMS[args.head]}")


def plot_curve(train_log, eval_log, png, title):
    """Game score against emulator frames (left) and evaluation score against training hours (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def read(path):
        with open(path, newline="") as f:
            return [r for r in csv.DictReader(f) if r["score_mean"] != ""]

    def column(rows, key, scale=1.0):
        return np.array([float(r[key]) / scale for r in rows])

    train, evals = read(train_log), read(eval_log)
    fig, (by_frames, by_hours) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    axes = ((by_frames, "frames", 1e6), (by_hours, "hours", 1.0))  # each panel: its x column and scale
    if train:
        by_frames.plot(column(train, "frames", 1e6), column(train, "score_mean"), color="tab:blue", alpha=0.5,
                       linewidth=1, label="training games (epsilon-greedy)")
        for before, row in zip(train, train[1:]):  # where a resume changed a scheduled option
            changes = [label(row[key]) for key, (_, label) in SCHEDULED_OPTIONS.items()
                       if row.get(key) != before.get(key)]
            if changes:
                for ax, x_key, scale in axes:
                    ax.axvline(float(before[x_key]) / scale, color="tab:green", linestyle="--", linewidth=1)
                # written upwards along the line, so that changes close together stay legible
                by_frames.annotate(", ".join(changes), (float(before["frames"]) / 1e6, 0),
                                   xycoords=("data", "axes fraction"), xytext=(2, 3), textcoords="offset points",
                                   rotation=90, ha="left", va="bottom", fontsize=8, color="tab:green")
    games = "/".join(sorted({r["games"] for r in evals}, key=int))  # the count may change on resume
    for ax, x_key, scale in axes:
        if evals:
            x, mean, std = column(evals, x_key, scale), column(evals, "score_mean"), column(evals, "score_std")
            ax.plot(x, mean, "o-", color="tab:red", label=f"evaluation ({games} games: mean, ± 1 std)")
            ax.fill_between(x, mean - std, mean + std, color="tab:red", alpha=0.15)
        for score, who in PUBLISHED_SCORES:
            ax.axhline(score, color="grey", linestyle=":", linewidth=1)
            ax.annotate(f"{who} ({score})", (1, score), xycoords=("axes fraction", "data"), xytext=(-3, 3),
                        textcoords="offset points", ha="right", fontsize=8, color="grey")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # the hours panel has nothing to name before the first evaluation
            ax.legend(loc="upper left", fontsize=8)
    by_frames.set_xlabel("emulator frames (millions)")
    by_frames.set_ylabel("game score (all lives)")
    by_hours.set_xlabel("training hours")
    fig.suptitle(title)
    fig.tight_layout()
    bot_common.atomic_write(png, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)


def scheduled_value(schedule, step):
    """The value in use for the steps leading up to `step` (a change at step S applies after S)."""
    current = schedule[0][1]
    for start, value in schedule:
        if start < step:
            current = value
    return current


def schedule_options(progress, args):
    """A scheduled option whose value differs from its schedule's last (given anew on --resume)
    becomes a new point of that schedule."""
    for key, (name, _) in SCHEDULED_OPTIONS.items():
        schedule = progress[key + "_schedule"]
        if schedule[-1][1] != getattr(args, key):
            print(f"{name} {schedule[-1][1]} -> {getattr(args, key)} from step {progress['step']}",
                  file=sys.stderr, flush=True)
            schedule.append([progress["step"], getattr(args, key)])


def save_checkpoint(run, state):
    bot_common.atomic_write(run.checkpoint, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path):
    if not os.path.isfile(path):
        raise bot_common.UserError(f"--resume: no checkpoint at {path}; start a run without --resume first")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or state.get("format") != "bot_6_train-checkpoint-v1":
            raise ValueError("not a checkpoint of bot_6_train.py")
    except Exception as error:  # torch raises many kinds for a damaged file
        raise bot_common.UserError(f"--resume: {path} is not a readable checkpoint ({str(error).splitlines()[0][:80]}); "
                         "start a new run in another --out") from None
    for key, value in OLD_CHECKPOINT_OPTIONS.items():
        state["options"].setdefault(key, value)
    # checkpoints older than an option's schedule ran at one value of it throughout
    for key in SCHEDULED_OPTIONS:
        state["progress"].setdefault(key + "_schedule", [[0, state["options"][key]]])
    return state


class Learner:
    """The online network, its target copy and their optimizer: acting and learning."""

    def __init__(self, n_actions, args, device):
        self.args, self.device = args, device
        shape = head_arguments(args)
        # the screen is what the evaluations show it, and what its files record
        self.online = atari_model.QNetwork(n_actions, **shape, screen=args.screen).to(device)
        self.target = atari_model.QNetwork(n_actions, **shape).to(device)
        self.target.load_state_dict(self.online.state_dict())
        self.target.eval()
        # the fused kernel makes one pass over the weights: 10 times faster than the default on a CPU
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=args.learning_rate, eps=args.adam_eps,
                                          fused=True)
        self.updates = 0

    def state_dict(self):
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state, updates):
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # the rate may be new; the checkpoint's kernel is not kept
            group.update(lr=self.args.learning_rate, fused=True, foreach=None)
        self.updates = updates

    def act(self, stacks, epsilon, rng):
        """Epsilon-greedy actions for a batch of frame stacks."""
        actions = rng.integers(self.online.n_actions, size=len(stacks))
        if epsilon < 1.0:
            with torch.no_grad(), self.autocast():
                greedy = self.online.q_values(torch.from_numpy(stacks).to(self.device)).argmax(1).cpu().numpy()
            actions = np.where(rng.random(len(stacks)) < epsilon, actions, greedy)
        return actions

    def learn(self, replay):
        """One gradient step on a replayed n-step batch; return the loss.

        The target distribution of (s, a) is G + g^n Z_target(s', a*), a* = argmax_a' Q_target(s', a')
        (Double DQN: argmax_a' Q_online(s', a')),
        with G the n-step return and g^n zero where the n steps reach a terminal step. QR-DQN fits
        its quantiles to it with the quantile Huber loss; C51 projects it onto its atoms and
        minimises the cross-entropy -sum_i m_i log p_i(s, a). With prioritized replay each
        transition's loss is weighed by its importance weight, and becomes its new priority.
        """
        batch = replay.sample(self.args.batch_size)
        to = lambda a: torch.from_numpy(a).to(self.device)
        returns, discounts = to(batch.returns)[:, None], to(batch.discounts)[:, None]
        target_rule, loss_rule = HEAD_RULES[self.args.head]
        with self.autocast():
            with torch.no_grad():
                next_states = to(batch.next_states)
                next_out = self.target(next_states).float()
                next_chosen = of_action(next_out, self.next_actions(next_states, next_out))
                target = target_rule(self.target, next_chosen, returns, discounts)
            predicted = of_action(self.online(to(batch.states)).float(), to(batch.actions))
        losses = loss_rule(predicted, target)
        loss = losses.mean() if batch.weights is None else (to(batch.weights) * losses).mean()
        replay.update_priorities(batch.where, losses.detach())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.args.max_grad_norm)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.args.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        return loss.item()

    def next_actions(self, next_states, next_out):
        """a* of each next state: the target network's greedy action, or with --double-q on the online one's."""
        if self.args.double_q == "on":
            return self.online.q_values(next_states).argmax(dim=1)
        return self.target.expected_returns(next_out).argmax(dim=1)

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.args.bf16)


class TrainingGames:
    """The games training plays side by side, with their frame stacks, lives, scores and frame counts."""

    def __init__(self, env_id, n, screen):
        self.envs = make_vector_env(env_id, n, screen)
        self.n_actions = int(self.envs.single_action_space.n)
        self.stack = atari_model.FrameStack(n)

    def start(self, seed):
        self.envs.action_space.seed(seed)
        obs, info = self.envs.reset(seed=seed)
        for e in range(len(obs)):
            self.stack.reset(e, atari_model.preprocess(obs[e]))
        self.first = np.ones(len(obs), dtype=bool)  # the newest frame of each stack begins a game
        self.lives = info["lives"].copy()
        self.frame_number = info["frame_number"].copy()
        self.scores = np.zeros(len(obs))

    def step(self, actions, replay):
        """Play one step of every game and store it in `replay`; return (scores of the games that
        ended, emulator frames played)."""
        obs, rewards, terminated, truncated, info = self.envs.step(actions)
        ended = terminated | truncated
        life_lost = info["lives"] < self.lives
        replay.add(self.stack.newest, self.first, actions, np.sign(rewards), terminated | life_lost)
        self.scores += rewards
        ended_scores = list(self.scores[ended])
        self.scores[ended] = 0.0
        # ALE's frame counter goes on across resets, so a game that restarted still counts right
        frames_played = int((info["frame_number"] - self.frame_number).sum())
        self.frame_number = info["frame_number"].copy()
        self.lives = info["lives"].copy()
        frames = np.stack([atari_model.preprocess(o) for o in obs])
        self.stack.push(frames, ~ended)
        for e in np.flatnonzero(ended):  # SAME_STEP autoreset: obs[e] is already the next game's first
            self.stack.reset(e, frames[e])
        self.first = ended
        return ended_scores, frames_played

    def close(self):
        self.envs.close()


class Stopwatch:
    """Training hours over all starts: the checkpoint's, plus this start's so far."""

    def __init__(self, progress):
        self.progress, self.since = progress, time.time()

    def hours(self):
        return self.progress["hours"] + (time.time() - self.since) / 3600

    def bank(self):
        """Move this start's time so far into progress["hours"] (before a checkpoint)."""
        self.progress["hours"], self.since = self.hours(), time.time()


class LogWindow:
    """What happened since the last row of train_log.csv: ended games, losses, speed."""

    def __init__(self, step):
        self.scores, self.losses, self.clock, self.step = [], [], time.time(), step

    def row(self, progress, epsilon, hours, args):
        """The CSV row for the window that ends now; starts the next window."""
        now = time.time()
        speed = (progress["step"] - self.step) / max(now - self.clock, 1e-9)
        row = {"step": progress["step"], "frames": progress["frames"], "hours": round(hours, 4),
               "games": progress["games"], "epsilon": round(epsilon, 4),
               "loss": round(float(np.mean(self.losses)), 5) if self.losses else "",
               "steps_per_s": round(speed, 1), "score_mean": "", "score_min": "", "score_max": "",
               **{key: getattr(args, key) for key in SCHEDULED_OPTIONS}}
        if self.scores:
            row.update(score_mean=round(float(np.mean(self.scores)), 1),
                       score_min=min(self.scores), score_max=max(self.scores))
        self.__init__(progress["step"])
        return row


def restore_options(args, state, renew=True):
    """The run's options come from its checkpoint; with `renew`, the adjustable and scheduled ones
    given on the command line replace the checkpoint's."""
    given_anew = args.explicit if renew else set()  # parse_args notes only the renewable ones
    for key in RUN_OPTIONS:  # options added since the checkpoint was written keep their value
        if key in state["options"] and key not in given_anew:
            setattr(args, key, state["options"][key])


def train(args):
    """Train a QR-DQN on args.env; return the path of the best model.

    Order of steps: (1) seed and build everything, or restore it all from the checkpoint;
    (2) each vector step: act epsilon-greedily, step the games, store the transition; once the
    buffer holds LEARNING_STARTS new transitions (--refill on a resume), update the network every
    TRAIN_EVERY steps (and the target network every TARGET_UPDATE updates);
    (3) every LOG_EVERY steps a CSV row, every EVAL_EVERY steps an evaluation on the play
    environment (the best model is kept; none of a network already evaluated), every
    CHECKPOINT_MINUTES a checkpoint;
    (4) at the end, or on Ctrl-C / SIGTERM, a last checkpoint.
    """
    run = Run(args.out)
    device = atari_model.pick_device(args.device)
    args.bf16 = use_bf16(args.precision, device)
    torch.set_num_threads(args.threads)

    # (1) build, or restore
    if args.refill is not None and not args.resume:
        raise bot_common.UserError("--refill is for --resume: a new run stores --learning-starts steps "
                                   "before learning")
    state = load_checkpoint(run.checkpoint) if args.resume else None
    if state is not None:
        restore_options(args, state)
        if (args.refill or 0) > args.buffer_size:
            raise bot_common.UserError(f"--refill {args.refill}: the run's replay buffer holds {args.buffer_size} "
                                       "transitions; ask for that many or fewer")
    elif os.path.exists(run.checkpoint):
        raise bot_common.UserError(f"{run.checkpoint} exists: continue that run with --resume, or pick another --out")
    rng = bot_common.seed_everything(args.seed)
    games = TrainingGames(args.env, args.num_envs, args.screen)
    learner = Learner(games.n_actions, args, device)
    progress = {"step": 0, "updates": 0, "frames": 0, "hours": 0.0, "games": 0, "starts": 0, "best_eval": -1.0,
                "evals": 0, "evaluated_updates": -1,  # learner.updates at the last evaluation
                **{key + "_schedule": [[0, getattr(args, key)]] for key in SCHEDULED_OPTIONS}}
    if state is not None:
        progress.update(state["progress"])
        learner.load_state_dict(state, progress["updates"])
        rng.bit_generator.state = state["rng_numpy"]
        random.setstate(state["rng_python"])
        torch.set_rng_state(state["rng_torch"])
    progress["trained"] = trained_so_far(progress)  # the progress at the last update; a new run's: step 0
    schedule_options(progress, args)
    run.start_logs(progress["step"], {key: progress[key + "_schedule"] for key in SCHEDULED_OPTIONS})
    if progress["step"] >= args.steps:
        raise bot_common.UserError(f"the run in {args.out} is already at step {progress['step']}: "
                         f"ask for more with --steps (now {args.steps})")
    # each start gets fresh games: the replay buffer and the games in progress are not saved
    env_seed = args.seed + 1000 * progress["starts"]
    progress["starts"] += 1
    replay = make_replay(args, rng)
    # learning waits for this many new transitions (--refill is None on a new run), never more than the buffer holds
    fill = min(max(args.learning_starts, args.refill or 0), replay.capacity * args.num_envs)
    games.start(env_seed)
    stopwatch, window = Stopwatch(progress), LogWindow(progress["step"])

    def checkpoint():
        stopwatch.bank()
        progress["updates"] = learner.updates  # the learner counts them; the checkpoint keeps them
        save_checkpoint(run, {
            "format": "bot_6_train-checkpoint-v1", "options": {k: getattr(args, k) for k in RUN_OPTIONS},
            "progress": dict(progress), **learner.state_dict(), "rng_numpy": rng.bit_generator.state,
            "rng_python": random.getstate(), "rng_torch": torch.get_rng_state()})

    stopping = []
    handler = lambda signum, frame: stopping.append(signum)
    previous_handlers = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    last_checkpoint, start_step = time.time(), progress["step"]
    bar = tqdm_bar(args, progress["step"])
    try:
        # (2) the step loop
        while progress["step"] < args.steps and not stopping:
            epsilon = epsilon_at(progress["step"], args)
            actions = learner.act(games.stack.frames, epsilon, rng)
            ended_scores, frames_played = games.step(actions, replay)
            window.scores += ended_scores
            progress["games"] += len(ended_scores)
            progress["frames"] += frames_played
            progress["step"] += args.num_envs
            bar.update(args.num_envs)
            if replay.size * args.num_envs >= fill and replay.can_sample():
                # one update per TRAIN_EVERY steps, whatever the number of games
                updates = crossed(progress["step"], args.num_envs, args.train_every)
                for _ in range(updates):
                    window.losses.append(learner.learn(replay))
                if updates:
                    progress["trained"] = {"step": progress["step"], "frames": progress["frames"],
                                           "hours": round(stopwatch.hours(), 4)}

            # (3) logs, evaluation, checkpoints
            if crossed(progress["step"], args.num_envs, args.log_every):
                row = window.row(progress, epsilon, stopwatch.hours(), args)
                if row["score_mean"] != "":
                    bar.set_postfix(score=row["score_mean"], refresh=False)
                run.append(run.train_log, TRAIN_FIELDS, row)
            # while the buffer refills the network stays as it was: evaluated once, not again
            if (crossed(progress["step"], args.num_envs, args.eval_every)
                    and learner.updates != progress["evaluated_updates"]):
                evaluate(learner.online, args, progress, run, stopwatch, device)
                progress["evaluated_updates"] = learner.updates
            if time.time() - last_checkpoint > args.checkpoint_minutes * 60:
                checkpoint()
                last_checkpoint = time.time()
    finally:
        # (4) whatever happened, the progress so far is kept
        bar.close()
        games.close()
        if progress["step"] > start_step:
            checkpoint()
            run.plot(args)
        for s, h in previous_handlers.items():
            signal.signal(s, h)
    if stopping:
        raise KeyboardInterrupt(progress["step"])
    model = run.best_model(args.model_name)
    if not os.path.exists(model):  # a run too short to reach an evaluation still leaves a model
        evaluate(learner.online, args, progress, run, stopwatch, device)
    return model


def head_arguments(args):
    """QNetwork's head arguments for the options --head, --n-quantiles, --n-atoms and --v-max."""
    return atari_model.head_arguments(args.head, args.n_quantiles, args.n_atoms, args.v_max)


def trained_so_far(progress):
    """How far the online network has learned: the progress at its last update (a checkpoint
    older than that entry gives its own step, frames and hours, true of one written while learning)."""
    return progress.get("trained") or {key: progress[key] for key in TRAINED_KEYS}


def model_card(args, progress):
    """What the JSON card beside a model says of its training: how far the network had learned
    (a network evaluated while the buffer refills is the one of the last update, before the
    start), and the options and schedules it learned with (a value given anew on that start,
    and never used by it, is left out)."""
    trained = trained_so_far(progress)
    schedules = {key + "_schedule": [point for n, point in enumerate(progress[key + "_schedule"])
                                     if n == 0 or point[0] < trained["step"]] for key in SCHEDULED_OPTIONS}
    options = {k: getattr(args, k) for k in RUN_OPTIONS}
    options.update({key: schedules[key + "_schedule"][-1][1] for key in SCHEDULED_OPTIONS})
    return {"env": args.env, "trained_steps": trained["step"], "trained_frames": trained["frames"],
            "training_hours": round(trained["hours"], 3), "hardware": hardware(),
            "algorithm": f"{ALGORITHMS[args.head]}, n-step returns, replay buffer, target network",
            "training_precision": "bf16 autocast" if args.bf16 else "fp32",
            "training_options": options, **schedules,
            "training_eval": {"games": args.eval_games, "best_mean": progress["best_eval"]}}


def export_last(args):
    """Write the checkpoint's online network as DIR/last.safetensors (with its card); return the path."""
    run = Run(args.out)
    state = load_checkpoint(run.checkpoint)
    restore_options(args, state, renew=False)  # the card tells how the checkpoint was trained
    args.bf16 = use_bf16(args.precision, atari_model.pick_device(args.device))
    shape = head_arguments(args)
    outputs = shape.get("n_atoms") or shape["n_quantiles"]
    network = atari_model.QNetwork(int(state["online"]["head.weight"].shape[0]) // outputs, **shape,
                                   screen=args.screen)
    network.load_state_dict(state["online"])
    atari_model.save_model(network, run.last, model_card(args, state["progress"]))
    return run.last


def export_average(args):
    """Write the mean of the weights of the newest `--average` evaluated networks as OUT/average.safetensors.

    Networks of one run a few hundred thousand steps apart lie close enough together that their
    mean is a network too, and often a steadier player than any one of them (weight averaging,
    as in stochastic weight averaging); its card is the newest network's, plus what was averaged.
    """
    run = Run(args.out)
    folder, kept = run.evaluated_dir, run.evaluated_networks()
    if len(kept) < args.average:
        raise bot_common.UserError(f"--average {args.average}: {folder} holds {len(kept)} "
                                   "evaluated networks; ask for fewer, or train on")
    chosen = kept[-args.average:]
    networks = [atari_model.load_model(path) for path in chosen]
    if any(n.config() != networks[0].config() for n in networks):
        raise bot_common.UserError(f"--average: the networks in {folder} differ in shape")
    if any(n.screen != networks[0].screen for n in networks):
        raise bot_common.UserError(f"--average: the newest {args.average} networks in {folder} were trained "
                                   "on different screens; ask for fewer")
    states = [n.state_dict() for n in networks]
    average = atari_model.QNetwork(**networks[0].config(), screen=networks[0].screen)
    average.load_state_dict({key: torch.stack([state[key] for state in states]).mean(dim=0)
                             for key in states[0]})
    card = atari_model.read_card(chosen[-1])
    card.pop("evaluation", None)  # that score was the newest network's, not the average's
    card["averaged"] = {"rule": "mean of the weights", "networks": [os.path.basename(p) for p in chosen]}
    atari_model.save_model(average, run.average, card)
    return run.average


def evaluate(online, args, progress, run, stopwatch, device):
    """Play EVAL_GAMES full games on the play environment; keep the model if it is the best yet."""
    online.eval()
    scores, _ = bot_6_dqn.play(online, args.eval_games, seed=10_000 + progress["evals"], env_id=args.env,
                               device=device, max_steps=args.eval_max_steps)
    online.train()
    progress["evals"] += 1
    summary, hours = bot_6_dqn.score_summary(scores), stopwatch.hours()
    mean = summary["mean"]
    run.append(run.eval_log, EVAL_FIELDS, {
        "step": progress["step"], "frames": progress["frames"], "hours": round(hours, 4),
        "games": len(scores), "score_mean": round(mean, 1), "score_std": round(summary["std"], 1),
        "score_min": summary["min"], "score_max": summary["max"]})
    best = run.best_model(args.model_name)
    is_best = mean > progress["best_eval"] or not os.path.exists(best)
    progress["best_eval"] = max(mean, progress["best_eval"])  # before the card, which reports it
    print(f"evaluation at step {progress['step']}: mean {mean:.1f} over {len(scores)} games "
          f"(best so far {progress['best_eval']:.1f})", file=sys.stderr, flush=True)
    card = dict(model_card(args, progress), evaluation={"games": len(scores), "mean": round(mean, 1)})
    # every evaluated network is kept, so that a longer evaluation can choose among them later
    os.makedirs(run.evaluated_dir, exist_ok=True)
    kept = run.evaluated(progress["step"])
    atari_model.save_model(online, kept, card)
    if is_best:
        atari_model.copy_model(kept, best)
    run.plot(args)


def tqdm_bar(args, initial):
    from tqdm import tqdm

    return tqdm(total=args.steps, initial=initial, unit="step", dynamic_ncols=True,
                mininterval=1.0 if sys.stderr.isatty() else 30.0, desc="training")


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pos, nonneg, posf, prob = (bot_common.positive_int, bot_common.non_negative_int,
                               bot_common.positive_float, bot_common.probability)
    add = parser.add_argument
    add("--steps", type=pos, default=STEPS, help="environment steps in all (the run's total, also on --resume)")
    add("--out", default=OUT_DIR, help="folder for the checkpoint, logs, curve and best model")
    add("--resume", action="store_true", help="continue the run whose checkpoint is in --out")
    # the two export modes each write one file and exit, so asking for both is a mistake
    export_mode = parser.add_mutually_exclusive_group()
    export_mode.add_argument("--export", action="store_true",
        help="write the checkpoint's current network as OUT/last.safetensors (with its card) and exit")
    export_mode.add_argument("--average", type=pos, metavar="K", default=None,
        help="write the mean of the weights of the newest K networks in OUT/evaluated as "
             "OUT/average.safetensors (with its card) and exit")
    add("--threads", type=pos, default=os.cpu_count() or 1, help="CPU threads for torch")
    add("--seed", type=bot_common.seed_int, default=0, help="seed for every random number generator")
    add("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where the network runs")
    add("--precision", choices=["auto", "bf16", "fp32"], default="auto",
        help="arithmetic of the network during training (auto: bf16 where the hardware is fast at it)")
    add("--env", default=bot_6_dqn.ENV_ID, help="Atari environment id to train and evaluate on")
    add("--screen", choices=sorted(atari_model.SCREENS), default=atari_model.SCREEN,
        help="what the network sees of each step: the average of the last two emulator frames, or the "
             "last one (may be given anew on --resume)")
    add("--model-name", default=MODEL_NAME,
        help="file name (without .safetensors) of the best model; may be given anew on --resume, the "
             "new file then written by the first evaluation and by every one that beats the run's best")
    add("--num-envs", type=pos, default=NUM_ENVS, help="games played side by side")
    add("--buffer-size", type=pos, default=BUFFER_SIZE, help="replay buffer size in transitions")
    add("--batch-size", type=pos, default=BATCH_SIZE, help="transitions per gradient update")
    add("--replay", choices=["uniform", "prioritized"], default=REPLAY,
        help="draw replayed transitions uniformly, or in proportion to their last loss^alpha "
             "(may be given anew on --resume)")
    add("--priority-exponent", type=bot_common.non_negative_float, default=PRIORITY_EXPONENT,
        help="alpha of prioritized replay: 0 draws uniformly")
    add("--importance-exponent", type=prob, default=IMPORTANCE_EXPONENT,
        help="beta of prioritized replay: how much of its bias the loss weights undo (1: all)")
    add("--train-every", type=pos, default=TRAIN_EVERY,
        help="environment steps per gradient update (may be given anew on --resume)")
    add("--learning-starts", type=nonneg, default=LEARNING_STARTS, help="steps stored before learning")
    add("--refill", type=nonneg, default=REFILL,
        help="on --resume: steps stored in the emptied replay buffer before learning goes on, from the "
             "run's --learning-starts (none given) up to --buffer-size; more spares the network its "
             "first updates on a small buffer of its newest games")
    add("--learning-rate", type=posf, default=LEARNING_RATE,
        help="Adam's learning rate (may be given anew on --resume)")
    add("--adam-eps", type=posf, default=ADAM_EPS, help="Adam's epsilon")
    add("--gamma", type=prob, default=GAMMA, help="discount factor")
    add("--n-step", type=pos, default=N_STEP, help="steps of reward before bootstrapping")
    add("--head", choices=sorted(ALGORITHMS), default=HEAD,
        help="distributional head: qr (QR-DQN, quantiles) or c51 (categorical)")
    add("--n-quantiles", type=pos, default=N_QUANTILES, help="quantiles per action (qr)")
    add("--n-atoms", type=bot_common.at_least_two_int, default=N_ATOMS, help="atoms per action (c51), at least 2")
    add("--v-max", type=posf, default=V_MAX, help="the atoms span -V_MAX to V_MAX (c51)")
    add("--target-update", type=pos, default=TARGET_UPDATE, help="gradient updates between target copies")
    add("--double-q", choices=["off", "on"], default=DOUBLE_Q,
        help="on: the online network picks the next action that the target network values (Double DQN; "
             "may be given anew on --resume)")
    add("--epsilon-start", type=prob, default=EPSILON_START, help="initial exploration probability")
    add("--epsilon-end", type=prob, default=EPSILON_END, help="final exploration probability")
    add("--epsilon-steps", type=pos, default=EPSILON_STEPS, help="steps over which exploration decays")
    add("--max-grad-norm", type=posf, default=MAX_GRAD_NORM, help="gradient clipping norm")
    add("--eval-every", type=pos, default=EVAL_EVERY, help="steps between evaluations")
    add("--eval-games", type=pos, default=EVAL_GAMES, help="games per evaluation")
    add("--eval-max-steps", type=pos, default=EVAL_MAX_STEPS, help="cut evaluation games short after this many steps")
    add("--log-every", type=pos, default=LOG_EVERY, help="steps between rows of train_log.csv")
    add("--checkpoint-minutes", type=posf, default=CHECKPOINT_MINUTES, help="minutes between checkpoints")
    # argparse leaves an attribute that the namespace already has alone unless the option is
    # given, so a placeholder tells the adjustable options given on the command line apart
    unset = object()
    renewable = ADJUSTABLE_OPTIONS + tuple(SCHEDULED_OPTIONS)
    args = parser.parse_args(argv, argparse.Namespace(**{key: unset for key in renewable}))
    args.explicit = set()
    for key in renewable:
        if getattr(args, key) is unset:
            setattr(args, key, parser.get_default(key))
        else:
            args.explicit.add(key)
    return args


def main(argv=None):
    args = parse_args(argv)
    try:
        bot_common.check_env_id(args.env)
        if args.average:
            print(f"wrote {export_average(args)}")
            return
        if args.export:
            print(f"wrote {export_last(args)}")
            return
        model = train(args)
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    except KeyboardInterrupt as stop:
        step = stop.args[0] if stop.args else "?"
        bot_common.fail(f"interrupted at step {step}: checkpoint saved in {args.out}; "
                        f"continue with: python bot_6_train.py --out {args.out} --resume", code=130)
    print(f"best model: {model}")
    print("best evaluation:", json.dumps(atari_model.read_card(model).get("training_eval", {})))


if __name__ == "__main__":
    main()
