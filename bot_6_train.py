"""Bot 6, training -- deep Q-learning with a replay buffer and a target network, as the tutorial describes it.

The tutorial's two fixes for deep Q-learning are the core of this file:

* a replay buffer: learn from random past transitions, not from the stream of nearly identical
  consecutive frames (`ReplayBuffer`);
* a target network: a frozen copy of the network computes the labels, refreshed every
  TARGET_UPDATE updates, so that each update does not chase its own moving target (`Learner`).

The network predicts the distribution of the return, not only its mean: quantiles of it, at N
fixed fractions (QR-DQN, `--head qr`) or at fractions drawn anew for every update (IQN, `--head
iqn`); Q(s, a) is the mean of the quantiles. It reads in this order: the hyperparameters; the
networks; the games, which turn each step into a transition; the replay buffer, which stores and
samples them (n-step returns); the target and the loss; the learner, which acts and takes one
gradient step; the loop in `train`. The machinery around it (the command line and recipes,
prioritized replay, checkpoints, logs, evaluations and model files) lives in `training/`.

Training plays `SpaceInvaders-v0`, the environment bot_6 plays (sticky actions 0.25, 2-4 frames
per step), with the preprocessing of atari_model.
"""

import collections
import json
import sys

import gymnasium as gym
import numpy as np
import torch

import atari_model
import bot_common
from training import checkpoint, distill, models, options, prioritized_replay, replay_file
from training.records import Records, crossed

# --- hyperparameters (each is also an option: --learning-rate, --n-step, ...) ---------------------
STEPS = 4_500_000  # environment steps (agent decisions) in all, about 3 emulator frames each ...
HOURS = 8.0  # ... or stop after this many hours of training in all (one night; none: no limit)
NUM_ENVS = 8  # games played side by side while collecting experience
BUFFER_SIZE = 1_000_000  # transitions kept for replay (7 KB each: one 84x84 frame and a few bytes)
LEARNING_STARTS = 20_000  # environment steps stored (after each start or resume) before learning
BATCH_SIZE = 64  # transitions per gradient update
TRAIN_EVERY = 16  # environment steps per gradient update: each transition is replayed 4 times
LEARNING_RATE = [[0, 1e-4], [3_500_000, 2.5e-5]]  # Adam's, [step, rate]: lower for the last hours
ADAM_EPS = 0.01 / 64  # Adam's epsilon as in the QR-DQN paper: 0.01 / batch size
MAX_GRAD_NORM = 10.0  # gradients are clipped to this norm
GAMMA = 0.99  # discount factor
N_STEP = 3  # steps of real reward before bootstrapping from the target network
TARGET_UPDATE = 1000  # gradient updates between copies of the online network into the target
DOUBLE_Q = "off"  # "on": the online network picks the next action a*, the target network values it
MUNCHAUSEN = "off"  # "on": Munchausen's target (Vieillard et al. 2020), below in Learner.learn
MUNCHAUSEN_ALPHA, MUNCHAUSEN_TAU = 0.9, 0.03  # munchausen: its bonus' scale; the policy's temperature
TEACHER = None  # a model file: learn its quantiles instead of the rewards' (distillation, training/distill.py)
HEAD = "iqn"  # "qr": N quantiles at fixed fractions (QR-DQN); "iqn": at sampled fractions (IQN)
TORSO = "impala"  # the convolutions: "nature" (3 layers), "impala" (15, residual; about 9x the cost) or "impala-half"
N_QUANTILES = 50  # qr: quantiles of the return per action
N_TAUS, N_TARGET_TAUS = 8, 8  # iqn: fractions drawn per update for the online (N) and target (N') quantiles
N_ACT_TAUS = 32  # iqn: evenly spaced fractions whose quantiles' mean is Q(s, a) when acting (K)
EMBEDDING_DIM = 64  # iqn: cosines cos(pi i tau), i = 0..63, that embed a fraction
EPSILON_START, EPSILON_END = 1.0, 0.01  # exploration: probability of a random action ...
EPSILON_STEPS = 250_000  # ... decayed linearly over this many environment steps
SCREEN = "average"  # what the network sees of a step: the mean of its last two frames (lasers blink)
REPLAY = "uniform"  # "uniform", or "prioritized" by each transition's last loss (training/prioritized_replay)
PRIORITY_EXPONENT = 0.5  # prioritized: P(i) in proportion to loss_i^alpha (0: uniform) ...
IMPORTANCE_EXPONENT = 0.5  # ... and each loss weighed by P(i)^-beta (1: unbiased), as in Dopamine's Rainbow
MOMENT_UPDATES = 1000  # on --resume: replayed batches at learning rate 0 that re-estimate Adam's moments
REFILL = None  # on --resume: steps stored in the emptied replay buffer before learning (None: LEARNING_STARTS)
KEEP_REPLAY = "off"  # "on": a stop writes the replay buffer to OUT/replay/ (7 GB when full), --resume reads it back
EVAL_EVERY = 250_000  # environment steps between evaluations on the play environment
EVAL_GAMES = 16  # full games per evaluation: scores vary by hundreds from game to game, so fewer is noise
EVAL_MAX_STEPS = None  # agent steps after which an evaluation game is cut short (None: play it out)
LOG_EVERY = 10_000  # environment steps between rows of train_log.csv
CHECKPOINT_MINUTES = 5.0  # minutes between checkpoints
OUT_DIR = "models"
MODEL_NAME = None  # the best model is written as OUT_DIR/MODEL_NAME.safetensors (None: the game's id)


# --- 1. the networks (atari_model.py) -------------------------------------------------------------

def build_network(args, n_actions):
    """QR-DQN's network (N quantiles at fixed fractions) or IQN's (quantiles at the fractions it is given)."""
    if args.head == "iqn":
        return atari_model.ImplicitQuantileNetwork(n_actions, args.embedding_dim, args.n_act_taus,
                                                   screen=args.screen, torso=args.torso)
    return atari_model.QNetwork(n_actions, args.n_quantiles, screen=args.screen, torso=args.torso)


# --- 2. the games: where transitions come from ----------------------------------------------------

class TrainingGames:
    """The games training plays side by side, with their frame stacks, lives, scores and frame counts."""

    def __init__(self, env_id, n, screen):
        self.env_id, self.n = env_id, n
        self.envs = self.make(screen)
        self.n_actions = int(self.envs.single_action_space.n)
        self.stack = atari_model.FrameStack(n)

    def make(self, screen):
        # the env checker's per-step checks are needless for ale-py's own, well-tested envs
        return gym.vector.SyncVectorEnv(
            [lambda: atari_model.make_env(self.env_id, screen, disable_env_checker=True) for _ in range(self.n)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def start(self, seed, screen=None):
        """New games (on another screen, if given): those in progress are left as if truncated."""
        if screen is not None:
            self.envs.close()
            self.envs = self.make(screen)
        self.envs.action_space.seed(seed)
        obs, info = self.envs.reset(seed=seed)
        for e in range(len(obs)):
            self.stack.reset(e, atari_model.preprocess(obs[e]))
        self.first = np.ones(len(obs), dtype=bool)  # the newest frame of each stack begins a game
        self.lives = info["lives"].copy()
        self.frame_number = info["frame_number"].copy()
        self.scores = np.zeros(len(obs))

    def step(self, actions, replay):
        """Play one step of every game and store it in `replay`: the transition of frame o_t,
        action a_t, clipped reward r_t and whether the step ends the return (game over or a lost
        life: learning then does not bootstrap, though the game goes on). Return (scores of the
        games that ended, emulator frames played)."""
        obs, rewards, terminated, truncated, info = self.envs.step(actions)
        ended = terminated | truncated
        life_lost = info["lives"] < self.lives
        replay.add(self.stack.newest, self.first, actions, np.sign(rewards), terminated | life_lost)
        self.scores += rewards  # the raw score is what the logs report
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


# --- 3. the replay buffer: storing and sampling ---------------------------------------------------

class ReplayBuffer:
    """One ring buffer per game, each frame stored once; transitions drawn uniformly.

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
        """G = r_t + g r_{t+1} + ... + g^{n-1} r_{t+n-1} for transitions (games[k], slots[k]), the
        discount g^n of the bootstrap (0 where the n steps reach a terminal step), and whether the
        transition can be learned from at all (not where its n steps cross a truncation: the state
        after it is not stored, so there is nothing to bootstrap from)."""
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
        """Uniform replay has no priorities to learn (prioritized replay wraps this buffer)."""


# what replay hands the learner: n-step transitions, importance weights (None: alike), where they lie
Batch = collections.namedtuple("Batch", "states actions returns discounts next_states weights where")


def make_replay(args, rng, kept_for=None):
    """The buffer, drawing uniformly or (--replay prioritized) by priority (training/prioritized_replay.py),
    and how many transitions it holds: kept_for, the progress of a resume with --keep-replay on, reads
    back the buffer of its last stop (training/replay_file.py)."""
    storage = distill.labelled(ReplayBuffer, args)(args.num_envs, args.buffer_size, args.n_step, args.gamma, rng)
    kept = replay_file.load(args.out, storage, kept_for) if kept_for is not None else 0
    return prioritized_replay.drawing(storage, args), kept


# --- 4. the target and the loss -------------------------------------------------------------------

def quantile_huber_loss(predicted, target, taus):
    """The loss of each transition [B], between predicted quantiles [B, N] at fractions taus [B, N]
    and target samples [B, N'] (Dabney et al. 2018):

        L_b = sum_i mean_j |tau_i - 1{u_ij < 0}| * huber(u_ij),   u_ij = target_j - predicted_i,

    huber(u) = u^2 / 2 for |u| <= 1, |u| - 1/2 beyond. Each quantile is pushed up by the targets
    above it with weight tau_i and down by those below with weight 1 - tau_i, so that it settles
    where a fraction tau_i of the targets lies below it.
    """
    u = target[:, None, :] - predicted[:, :, None]
    huber = torch.where(u.abs() <= 1.0, 0.5 * u * u, u.abs() - 0.5)
    weight = (taus[:, :, None] - (u.detach() < 0).float()).abs()
    return (weight * huber).mean(dim=2).sum(dim=1)


def of_action(quantiles, actions):
    """Each row's quantiles [B, N] for its action, from [B, A, N]."""
    return quantiles.take_along_dim(actions[:, None, None], dim=1).squeeze(1)


# --- 5. the learner: acting, and one gradient step ------------------------------------------------

class Learner:
    """The online network, its target copy and their optimizer: acting and learning."""

    def __init__(self, n_actions, args, device):
        self.args, self.device = args, device
        # the screen is what the evaluations show it, and what its files record
        self.online = build_network(args, n_actions).to(device)
        self.target = build_network(args, n_actions).to(device)
        self.target.load_state_dict(self.online.state_dict())
        self.target.eval()
        # the fused kernel makes one pass over the weights: 10 times faster than the default on a CPU
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=args.learning_rate, eps=args.adam_eps,
                                          fused=True)
        self.updates = 0
        self.moments_missing = False  # a resume from a checkpoint that keeps no Adam moments sets it
        self.stop_requested = lambda: False  # train() points it at Ctrl-C and SIGTERM, which cut re-estimating short

    def act(self, stacks, epsilon, rng):
        """Epsilon-greedy actions for a batch of frame stacks: argmax_a Q(s, a), or a random one."""
        actions = rng.integers(self.online.n_actions, size=len(stacks))
        if epsilon < 1.0:
            with torch.no_grad(), self.autocast():
                greedy = self.online.q_values(torch.from_numpy(stacks).to(self.device)).argmax(1).cpu().numpy()
            actions = np.where(rng.random(len(stacks)) < epsilon, actions, greedy)
        return actions

    def learn(self, replay):
        """One gradient step on a replayed batch of n-step transitions (s, a, G, g^n, s'); return the loss.

        Target samples, from the target network at N' fractions tau'_j:
            y_j = G + g^n Z_tau'_j(s', a*),   a* = argmax_a' Q_target(s', a')
        (with --double-q on, a* = argmax_a' Q_online(s', a')), g^n = 0 where the n steps end the
        game or a life. With --munchausen on, the policy pi = softmax(Q_target / tau) gives instead

            y_j = G + alpha tau max(log pi(a|s), -1) + g^n sum_a' pi(a'|s') (Z_tau'_j(s', a') - tau log pi(a'|s')).

        The online network's quantiles Z_tau_i(s, a) at N fractions tau_i are fitted to them with
        the quantile Huber loss. With prioritized replay each transition's loss is weighed by its
        importance weight, and becomes its new priority.
        """
        if self.moments_missing:  # a resume from a checkpoint that keeps none (training/checkpoint.py)
            checkpoint.estimate_moments(self, replay)
        loss = self.gradient_step(replay)
        self.updates += 1
        if self.updates % self.args.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        return loss

    def gradient_step(self, replay):
        """The loss of one replayed batch, and one step of Adam on it."""
        batch = replay.sample(self.args.batch_size)
        to = lambda a: torch.from_numpy(a).to(self.device)
        losses = self.losses(batch, to)
        loss = losses.mean() if batch.weights is None else (to(batch.weights) * losses).mean()
        replay.update_priorities(batch.where, losses.detach())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.args.max_grad_norm)
        self.optimizer.step()
        return loss.item()

    def losses(self, batch, to):
        """Each transition's quantile Huber loss, [B], against its target samples y_j (learn)."""
        returns, discounts = to(batch.returns)[:, None], to(batch.discounts)[:, None]
        size = len(batch.actions)
        with self.autocast():
            with torch.no_grad():
                next_states = to(batch.next_states)
                next_quantiles = self.target(next_states, self.target.fractions(size, self.args.n_target_taus)).float()
                target = returns + discounts * self.next_samples(next_states, next_quantiles)
                if self.args.munchausen == "on":
                    target = target + self.munchausen_bonus(to(batch.states), to(batch.actions))
            taus = self.online.fractions(size, self.args.n_taus)
            predicted = of_action(self.online(to(batch.states), taus).float(), to(batch.actions))
        return quantile_huber_loss(predicted, target, taus)

    def next_samples(self, next_states, next_quantiles):
        """The target's samples at s', [B, N']: those of a*, the target network's greedy action (with
        --double-q on, the online one's), or with --munchausen on the soft value over pi(.|s')."""
        if self.args.munchausen == "on":
            log_pi = torch.log_softmax(next_quantiles.mean(dim=2) / self.args.munchausen_tau, dim=1)[:, :, None]
            return (log_pi.exp() * (next_quantiles - self.args.munchausen_tau * log_pi)).sum(dim=1)
        if self.args.double_q == "on":
            return of_action(next_quantiles, self.online.q_values(next_states).argmax(dim=1))
        return of_action(next_quantiles, next_quantiles.mean(dim=2).argmax(dim=1))

    def munchausen_bonus(self, states, actions):
        """alpha tau max(log pi(a|s), -1), [B, 1]: the target network's log-policy of the action taken."""
        fractions = self.target.fractions(len(actions), self.args.n_target_taus)
        log_pi = torch.log_softmax(self.target(states, fractions).float().mean(dim=2) / self.args.munchausen_tau, dim=1)
        return self.args.munchausen_alpha * self.args.munchausen_tau * log_pi.gather(1, actions[:, None]).clamp(-1.0)

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.args.bf16)


# --- 6. the loop ----------------------------------------------------------------------------------

def epsilon_at(step, args):  # from EPSILON_START to EPSILON_END over EPSILON_STEPS, linearly
    return args.epsilon_start + min(step / args.epsilon_steps, 1.0) * (args.epsilon_end - args.epsilon_start)


def train(args):
    """Train on args.env; return the path of the best model.

    Order of steps: (1) seed and build everything, or restore it from the checkpoint; (2) each vector
    step: follow the schedules, act epsilon-greedily, step the games and store the transitions; once the
    buffer holds LEARNING_STARTS new transitions (--refill on a resume), one gradient update every
    TRAIN_EVERY steps (the target network copied every TARGET_UPDATE updates); (3) logs every LOG_EVERY
    steps, an evaluation every EVAL_EVERY, a checkpoint every CHECKPOINT_MINUTES; (4) at the end, or on
    Ctrl-C / SIGTERM, a last checkpoint (and with --keep-replay on, the replay buffer beside it).
    """
    device = atari_model.pick_device(args.device)
    args.bf16 = atari_model.use_bf16(args.precision, device)
    torch.set_num_threads(args.threads)
    atari_model.keep_freed_memory()  # each update reuses the memory the last one freed: no page faults
    learner, games, replay, progress, rng, fill = start(args, device)  # (1)
    records = Records(args, progress, learner, rng, device)  # logs, evaluations, checkpoints; notes Ctrl-C
    try:
        while progress["step"] < args.steps and not records.stopping and not records.out_of_time():  # (2)
            replay = options.follow_schedules(args, progress, learner, games, replay, rng)
            epsilon = epsilon_at(progress["step"], args)
            actions = learner.act(games.stack.frames, epsilon, rng)
            ended_scores, frames_played = games.step(actions, replay)
            progress["games"] += len(ended_scores)
            progress["frames"] += frames_played
            progress["step"] += args.num_envs
            losses = []
            if replay.size * args.num_envs >= fill and replay.can_sample():
                # one update per TRAIN_EVERY steps, whatever the number of games
                updates = crossed(progress["step"], args.num_envs, args.train_every)
                losses = [learner.learn(replay) for _ in range(updates)]
            records.step(epsilon, ended_scores, losses)  # (3)
    finally:
        games.envs.close()
        if records.close() and args.keep_replay == "on":  # (4): a last checkpoint was written
            replay_file.save(args.out, replay, progress)
        records.release_signals()
    if records.stopping:
        raise KeyboardInterrupt(progress["step"])
    return records.best_model()


def start(args, device):
    """Build (on --resume: restore from the checkpoint) the learner, the games and the replay buffer.
    Each start plays fresh games; learning waits for `fill` new transitions (0: --keep-replay's kept)."""
    state = checkpoint.begin(args)  # None for a new run
    replay_file.check_room(args.out, args.buffer_size, args.keep_replay)  # before hours of filling it
    rng = bot_common.seed_everything(args.seed)
    games = TrainingGames(args.env, args.num_envs, args.screen)
    learning = distill.student(Learner, quantile_huber_loss) if args.teacher else Learner  # (training/distill.py)
    learner = learning(games.n_actions, args, device)
    progress = checkpoint.restore(state, learner, rng, args)
    progress["starts"] += 1
    replay, kept = make_replay(args, rng, progress if state is not None and args.keep_replay == "on" else None)
    games.start(args.seed + 1000 * (progress["starts"] - 1))
    # learning waits for this many new transitions (--refill: on a resume only), never more than the buffer holds
    refill = args.refill if state is not None else None
    fill = min(max(args.learning_starts, refill or 0), replay.capacity * args.num_envs)
    return learner, games, replay, progress, rng, 0 if kept else fill


def parse_args(argv=None):
    """The options; their defaults are the hyperparameters above (training/options.py)."""
    return options.parse_args(argv, sys.modules[__name__])


def main(argv=None):
    args = None
    try:
        args = parse_args(argv)
        bot_common.check_env_id(args.env)
        if args.average or args.export:  # write one network and exit (training/models.py)
            print(f"wrote {models.export_average(args) if args.average else models.export_last(args, build_network)}")
            return
        model = train(args)
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    except KeyboardInterrupt as stop:
        checkpoint.say_interrupted(args, stop.args[0] if stop.args else None)
    print(f"best model: {model}")
    print("its evaluation:", json.dumps(atari_model.read_card(model).get("evaluation", {})))


if __name__ == "__main__":
    main()
