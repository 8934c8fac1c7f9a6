"""Bot 6, training -- deep Q-learning with a replay buffer and a target network, as the tutorial describes it.

The tutorial's two fixes for deep Q-learning are the core of this file:

* a replay buffer: learn from random past transitions, not from the stream of nearly identical
  consecutive frames (`ReplayBuffer`);
* a target network: a frozen copy of the network computes the labels, refreshed every
  --target-update updates, so that each update does not chase its own moving target (`Learner`).

The network predicts the distribution of the return, not only its mean: quantiles of it, at N
fixed fractions (QR-DQN, `--head qr`) or at fractions drawn anew for every update (IQN, `--head
iqn`); Q(s, a) is the mean of the quantiles. It reads in this order: the hyperparameters; the
networks; the games, which turn each step into a transition; the replay buffer, which stores and
samples them (n-step returns); the target and the loss; the learner, which acts and takes one
gradient step; the loop in `train`. The variants (prioritized replay, Munchausen's target,
distillation) and the machinery around it (the command line and recipes, checkpoints, logs,
evaluations and model files) live in `training/`.
"""

import collections
import json
import sys

import gymnasium as gym
import numpy as np
import torch

import atari_model
import bot_6_dqn
import bot_common
from training import checkpoint, model_files, options, prioritized_replay, replay_file
from training.options import Option
from training.supervisor import Supervisor, crossed

sys.modules.setdefault("bot_6_train", sys.modules[__name__])  # run as a script: the variants subclass this module

# --- hyperparameters: each declared once (name, default, type or values, what --resume does, meaning) ---
# Each is an option (--learning-rate) and a recipe's key ("learning_rate"); on --resume a "fixed" one is kept,
# an "adjustable" one may be given anew, a "scheduled" one ([[step, value], ...]) may change from the resume's
# step on (training/options.py, which makes the command line, recipes and docs/training.md's table from them).
count, count0, real, share = (bot_common.positive_int, bot_common.non_negative_int, bot_common.positive_float,
                              bot_common.probability)
HYPERPARAMETERS = (
    Option("steps", 4_500_000, count, "adjustable", "environment steps (agent decisions) in all ..."),
    Option("hours", 8.0, options.hours_limit, "adjustable", "... or stop after these training hours (none: no limit)"),
    Option("env", bot_6_dqn.ENV_ID, str, "fixed", "Atari game to train and evaluate on (bot_6's: sticky actions)"),
    Option("seed", 0, bot_common.seed_int, "fixed", "seed for every random number generator"),
    Option("num_envs", 8, count, "fixed", "games played side by side while collecting experience"),
    Option("screen", "average", tuple(sorted(atari_model.SCREENS)), "scheduled", "what the network sees of a step: "
           "the mean of its last two frames (lasers blink) or the last", label=("screen", "{} screen")),
    Option("buffer_size", 1_000_000, count, "fixed", "transitions kept for replay (7 KB each: one 84x84 frame)"),
    Option("learning_starts", 20_000, count0, "fixed", "environment steps stored before learning"),
    Option("batch_size", 64, count, "fixed", "transitions per gradient update"),
    Option("train_every", 16, count, "scheduled", "environment steps per gradient update: each transition is "
           "replayed 4 times", label=("steps per update", "1 update per {:d} steps")),
    Option("learning_rate", [[0, 1e-4], [3_500_000, 2.5e-5]], real, "scheduled", "Adam's, lower for the last hours",
           label=("learning rate", "lr {:g}")),
    Option("adam_eps", 0.01 / 64, real, "fixed", "Adam's epsilon, as in the QR-DQN paper: 0.01 / batch size"),
    Option("max_grad_norm", 10.0, real, "fixed", "gradients are clipped to this norm"),
    Option("gamma", 0.99, share, "fixed", "discount factor"),
    Option("n_step", 3, count, "fixed", "steps of real reward before bootstrapping from the target network"),
    Option("target_update", 1000, count, "fixed", "updates between copies of the online network into the target"),
    Option("double_q", "off", ("off", "on"), "scheduled", "on: the online network picks a*, the target values it",
           label=("double Q", "double Q {}")),
    Option("head", "iqn", tuple(sorted(atari_model.HEADS)), "fixed", "qr: N quantiles at fixed fractions (QR-DQN); "
           "iqn: at sampled fractions (IQN)"),
    Option("torso", "impala", tuple(atari_model.TORSOS), "fixed", "the convolutions: the Nature DQN's 3, IMPALA's 15 "
           "(residual; about 9 times the cost), those at half the channels, or IMPALA's max-pooled to 6x6"),
    Option("n_quantiles", 50, count, "fixed", "qr: quantiles of the return per action"),
    Option("n_taus", 8, count, "fixed", "iqn: fractions drawn per update for the online network's quantiles (N)"),
    Option("n_target_taus", 8, count, "fixed", "iqn: fractions drawn per update for the target's (N')"),
    Option("n_act_taus", 32, count, "fixed", "iqn: evenly spaced fractions whose mean is Q(s, a) when acting (K)"),
    Option("embedding_dim", 64, count, "fixed", "iqn: cosines cos(pi i tau), i = 0..63, that embed a fraction"),
    Option("epsilon_start", 1.0, share, "fixed", "exploration: the probability of a random action at first ..."),
    Option("epsilon_end", 0.01, share, "fixed", "... and at the end ..."),
    Option("epsilon_steps", 250_000, count, "fixed", "... of a linear decay over this many environment steps"),
    Option("checkpoint_minutes", 5.0, real, "command", "minutes between checkpoints"),
    Option("moment_updates", 1000, count, "adjustable", "on --resume: batches that re-estimate missing Adam moments"),
    Option("refill", None, count0, "adjustable", "on --resume: steps stored before learning (none: --learning-starts)"),
    Option("keep_replay", "off", ("off", "on"), "adjustable", "on: keep the buffer in OUT/replay/ across stops"),
    Option("eval_every", 250_000, count, "adjustable", "environment steps between evaluations"),
    Option("eval_games", 16, count, "adjustable", "full games per evaluation: scores vary by hundreds a game"),
    Option("eval_max_steps", None, count, "adjustable", "agent steps after which an evaluation game is cut short"),
    Option("log_every", 10_000, count, "adjustable", "environment steps between rows of train_log.csv"),
    Option("model_name", None, str, "adjustable", "file name of the best model (none: the game's id)"),
)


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

    def mean_loss(self, batch, losses):
        """The batch's loss: the mean of its transitions' (prioritized replay weighs them instead)."""
        return losses.mean()


# what replay hands the learner: n-step transitions, importance weights (None: alike), where they lie
Batch = collections.namedtuple("Batch", "states actions returns discounts next_states weights where")


def make_replay(args, rng, kept_for=None):
    """The buffer, drawing uniformly or by priority (training/prioritized_replay.py), and how many transitions it
    holds: kept_for, the progress of a resume with --keep-replay on, reads its last stop's (training/replay_file.py)."""
    storage = variant(args)[1](args.num_envs, args.buffer_size, args.n_step, args.gamma, rng)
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
        game or a life. The online network's quantiles Z_tau_i(s, a) at N fractions tau_i are fitted
        to them with the quantile Huber loss.
        """
        loss = self.gradient_step(replay)
        self.updates += 1
        if self.updates % self.args.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())
        return loss

    def gradient_step(self, replay):
        """The loss of one replayed batch, and one step of Adam on it."""
        batch = replay.sample(self.args.batch_size)
        to = lambda a: torch.from_numpy(a).to(self.device)
        loss = replay.mean_loss(batch, self.losses(batch, to))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.online.parameters(), self.args.max_grad_norm)
        self.optimizer.step()
        return loss.item()

    def losses(self, batch, to):
        """Each transition's quantile Huber loss, [B], against its target samples y_j (learn)."""
        with self.autocast():
            with torch.no_grad():
                target = self.target_samples(batch, to)
            taus = self.online.fractions(len(batch.actions), self.args.n_taus)
            predicted = of_action(self.online(to(batch.states), taus).float(), to(batch.actions))
        return quantile_huber_loss(predicted, target, taus)

    def target_samples(self, batch, to):
        """y_j = G + g^n Z_tau'_j(s', a*) at N' fractions drawn for the target network, [B, N']."""
        next_states = to(batch.next_states)
        next_quantiles = self.target(next_states, self.target.fractions(len(batch.actions), self.args.n_target_taus))
        next_quantiles = next_quantiles.float()
        if self.args.double_q == "on":  # the online network chooses a*, the target values it
            best = self.online.q_values(next_states).argmax(dim=1)
        else:
            best = next_quantiles.mean(dim=2).argmax(dim=1)
        return to(batch.returns)[:, None] + to(batch.discounts)[:, None] * of_action(next_quantiles, best)

    def autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.args.bf16)


# --- 6. the loop ----------------------------------------------------------------------------------

def epsilon_at(step, args):  # from --epsilon-start to --epsilon-end over --epsilon-steps, linearly
    return args.epsilon_start + min(step / args.epsilon_steps, 1.0) * (args.epsilon_end - args.epsilon_start)


def train(args):
    """Train on args.env; return the path of the best model.

    Order of steps: (1) seed and build everything, or restore it from the checkpoint; (2) each vector step:
    follow the schedules, act epsilon-greedily, step the games and store the transitions; once the buffer
    holds --learning-starts new transitions (--refill on a resume), one gradient update every --train-every
    steps (the target copied every --target-update updates); (3) logs, evaluations and checkpoints as their
    options say; (4) at the end, or on Ctrl-C / SIGTERM, a last checkpoint (--keep-replay on: and the buffer).
    """
    device = atari_model.pick_device(args.device)
    args.bf16 = atari_model.use_bf16(args.precision, device)
    torch.set_num_threads(args.threads)
    atari_model.keep_freed_memory()  # each update reuses the memory the last one freed: no page faults
    learner, games, replay, progress, rng, fill = start(args, device)  # (1)
    supervisor = Supervisor(args, progress, learner, rng, device)  # logs, evaluations, checkpoints; notes Ctrl-C
    try:
        while progress["step"] < args.steps and not supervisor.stopping and not supervisor.out_of_time():  # (2)
            replay = options.follow_schedules(args, progress, learner, games, replay, rng, supervisor.hours())
            epsilon = epsilon_at(progress["step"], args)
            actions = learner.act(games.stack.frames, epsilon, rng)
            ended_scores, frames_played = games.step(actions, replay)
            progress["games"] += len(ended_scores)
            progress["frames"] += frames_played
            progress["step"] += args.num_envs
            losses = []
            if replay.size * args.num_envs >= fill and replay.can_sample():
                # one update per --train-every steps, whatever the number of games
                updates = crossed(progress["step"], args.num_envs, args.train_every)
                losses = [learner.learn(replay) for _ in range(updates)]
            supervisor.step(epsilon, ended_scores, losses)  # (3)
    finally:
        games.envs.close()
        if supervisor.close() and args.keep_replay == "on":  # (4): a last checkpoint was written
            replay_file.save(args.out, replay, progress)
        supervisor.release_signals()
    if supervisor.stopping:
        raise KeyboardInterrupt(progress["step"])
    return supervisor.best_model()


def start(args, device):
    """Build (on --resume: restore from the checkpoint) the learner, the games and the replay buffer.
    Each start plays fresh games; learning waits for `fill` new transitions (0: --keep-replay's kept)."""
    state = checkpoint.begin(args)  # None for a new run
    replay_file.check_room(args.out, args.buffer_size, args.keep_replay)  # before hours of filling it
    rng = bot_common.seed_everything(args.seed)
    games = TrainingGames(args.env, args.num_envs, args.screen)
    learner = variant(args)[0](games.n_actions, args, device)
    progress = checkpoint.restore(state, learner, rng, args)
    progress["starts"] += 1
    replay, kept = make_replay(args, rng, progress if state is not None and args.keep_replay == "on" else None)
    games.start(args.seed + 1000 * (progress["starts"] - 1))
    refill = args.refill if state is not None else None  # the new transitions learning waits for, at most a buffer
    fill = min(max(args.learning_starts, refill or 0), replay.capacity * args.num_envs)
    return learner, games, replay, progress, rng, 0 if kept else fill


def variant(args):
    """The learner's and the buffer's classes: this file's, or a variant's subclasses (each in its own module)."""
    if args.teacher:  # distillation: the teacher's quantiles are the targets
        from training import distill
        return distill.Student, distill.TeacherLabels
    if args.munchausen == "on":
        from training import munchausen
        return munchausen.MunchausenLearner, ReplayBuffer
    return Learner, ReplayBuffer


def parse_args(argv=None):
    """The options; their defaults are the hyperparameters above (training/options.py)."""
    return options.parse_args(argv, sys.modules[__name__])


def main(argv=None):
    args = None
    try:
        args = parse_args(argv)
        bot_common.check_env_id(args.env)
        if args.average or args.export:  # write one network and exit (training/model_files.py)
            written = model_files.export_average(args) if args.average else model_files.export_last(args, build_network)
            print(f"wrote {written}")
            return
        model = train(args)
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    except KeyboardInterrupt as stop:
        checkpoint.say_interrupted(args, stop.args[0] if stop.args else None)
    print(f"best model: {model}")
    print("its evaluation:", json.dumps(atari_model.read_card(model).get("evaluation", {})))


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
