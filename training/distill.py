"""Distillation (`bot_6_train.py --teacher MODEL`): a network learns another network's quantiles
and its choices, not the rewards' returns.

A strong network's play is dear: the shipped one's IMPALA torso costs more per screen than the
emulator that draws it. A cheaper network (the student, any head and torso of the trainer's) can
learn to play as it does from it (policy distillation, Rusu et al. 2016). The trainer's loop stays
as it is: the student plays epsilon-greedily and fills the replay buffer, so it learns on the
states that its own play reaches (as DAgger does), and its evaluations and best network are the
trainer's. Only the loss changes. For each replayed state s, the teacher's quantiles of every
action a at N' evenly spaced fractions tau'_j = (2j + 1) / 2N' are

    y_{a,j} = Z^teacher_{tau'_j}(s, a),   Q^teacher(s, a) = mean_j y_{a,j}

(its values as it acts on N' fractions), and the student's loss is

    L(s) = mean_a L_quantile(Z_tau(s, a), y_a) / N + KL(pi^teacher(.|s) || pi(.|s)),
    pi(a|s) = softmax_a(Q(s, a) / T),   T = TEMPERATURE.

The first term fits the student's N quantiles to the teacher's with the quantile Huber loss (its
mean over them, not its sum): the shape of the return, which the values on a video show. It alone
does not teach the choices: the teacher's values of the six actions lie within about 0.02 of each
other, far less than what a student gets wrong of their common level early on, so that its greedy
action is the teacher's little more often than a random one. The second term is Rusu et al.'s: a
low temperature makes the softmax of values that close a clear ranking, and the KL divergence
pushes the student's values of each action apart as the teacher's are, whatever their common
level. The rewards, the target network and the n-step returns take no part. The temperature and
the quantile term's mean were chosen by `docs/experiments/09-distilled-students.md`.
The replay buffer keeps y of each state once the teacher has computed it (`TeacherLabels`).
"""

import numpy as np
import torch

import atari_model
import bot_6_train
import bot_common
from training.options import Option

# this variant's option (bot_6_train.py declares the others)
OPTIONS = (Option("teacher", None, str, "fixed", "a model file whose quantiles the network learns instead of the "
                  "rewards' (distillation)", metavar="MODEL"),)
TEMPERATURE = 0.003  # T of the policies compared: about a sixth of the median gap between the teacher's two best values


class TeacherLabels(bot_6_train.ReplayBuffer):
    """The replay buffer of bot_6_train.py, keeping the teacher's quantiles [A, N'] of a stored
    state, computed the first time the state is replayed and kept until its slot is written anew.
    The teacher and its fractions are fixed, so a state's quantiles are the same at every replay:
    the teacher's forward pass, most of what a distillation update cost, then runs about once for
    each state stored instead of once for each replay of it (8 times with --batch-size 64
    --train-every 8). They take A x N' floats a slot (190 MB for a million states of Space Invaders
    at N' = 8), beside the frames' 7 GB. A slot's state is its frame and the 3 before it: writing
    slot p changes the states of slots p..p+3, but p+1..p+3 are then the oldest, which replay no
    longer draws and which are written next."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.known = np.zeros((self.n_envs, self.capacity), dtype=bool)  # which slots' quantiles are kept
        self.kept = None  # [games, slots, A, N'], made at the first batch (its shape is the teacher's)

    def add(self, frames, first, actions, rewards, terminal):
        self.known[:, self.pos] = False
        super().add(frames, first, actions, rewards, terminal)

    def teacher_quantiles(self, where, states, teacher):
        """The quantiles of the states [B, 4, 84, 84] in slots where = (games, slots), [B, A, N']:
        kept ones, and teacher(states) of the others, which are kept from then on."""
        games, slots = where
        new = np.flatnonzero(~self.known[games, slots])
        if len(new):
            computed = teacher(states[torch.from_numpy(new).to(states.device)])
            if self.kept is None:
                self.kept = computed.new_zeros((self.n_envs, self.capacity) + computed.shape[1:])
            self.kept[torch.from_numpy(games[new]), torch.from_numpy(slots[new])] = computed
            self.known[games[new], slots[new]] = True
        return self.kept[torch.from_numpy(games), torch.from_numpy(slots)]


class Student(bot_6_train.Learner):
    """The learner of bot_6_train.py, its targets the teacher's quantiles (--teacher MODEL)."""

    def __init__(self, n_actions, args, device):
        super().__init__(n_actions, args, device)
        self.teacher = atari_model.load_model(args.teacher, device)
        self.storage = None  # the replay buffer of the last update: a TeacherLabels keeps the teacher's quantiles
        if self.teacher.n_actions != n_actions:
            raise bot_common.UserError(f"--teacher {args.teacher} has {self.teacher.n_actions} actions, and "
                                       f"{args.env} {n_actions}: distil a network of the same game")
        if self.teacher.screen != args.screen:
            raise bot_common.UserError(f"--teacher {args.teacher} sees the {self.teacher.screen} screen: give "
                                       f"the student --screen {self.teacher.screen}, so that both see the same")

    def learn(self, replay):
        self.storage = getattr(replay, "storage", replay)  # prioritized replay wraps the buffer
        return super().learn(replay)

    def teacher_quantiles(self, states):
        """The teacher's quantiles at N' evenly spaced fractions, [B, A, N']."""
        with torch.no_grad(), self.autocast():
            fractions = atari_model.midpoint_fractions(self.args.n_target_taus, states.device)
            return self.teacher(states, fractions.expand(len(states), -1)).float()

    def losses(self, batch, to):
        """Each replayed state's loss, [B]: the quantile Huber loss of the student's quantiles of
        each action against the teacher's, averaged over the actions, plus the KL divergence of
        the student's policy from the teacher's."""
        states, size = to(batch.states), len(batch.actions)
        if batch.where is not None and hasattr(self.storage, "teacher_quantiles"):  # kept in the buffer
            target = self.storage.teacher_quantiles(batch.where, states, self.teacher_quantiles)
        else:
            target = self.teacher_quantiles(states)
        with self.autocast():
            taus = self.online.fractions(size, self.args.n_taus)
            predicted = self.online(states, taus).float()  # [B, A, N]
        return fitted_quantiles(predicted, target, taus) + policy_divergence(target.mean(dim=2), predicted.mean(dim=2))


def fitted_quantiles(predicted, target, taus):
    """The quantile Huber loss of each state's quantiles [B, A, N] at fractions taus [B, N] against
    the teacher's [B, A, N'], averaged over the actions and over the N quantiles, [B]."""
    size, n_actions, n = predicted.shape
    losses = bot_6_train.quantile_huber_loss(predicted.flatten(0, 1), target.flatten(0, 1), taus.repeat_interleave(n_actions, dim=0))
    return losses.view(size, n_actions).mean(dim=1) / n


def policy_divergence(teacher_values, values, temperature=TEMPERATURE):
    """KL(pi^teacher || pi) for each row of action values [B, A], pi = softmax(values / temperature)."""
    teacher_log_pi = torch.log_softmax(teacher_values / temperature, dim=1)
    log_pi = torch.log_softmax(values / temperature, dim=1)
    return (teacher_log_pi.exp() * (teacher_log_pi - log_pi)).sum(dim=1)


def check_teacher(progress, teacher):
    """Note the teacher file's SHA-256 in the run's progress at its first start; refuse a resume
    whose teacher file is another network (replaced by a newer one, say)."""
    digest = bot_common.file_digest(teacher)
    if progress.setdefault("teacher_sha256", digest) != digest:
        raise bot_common.UserError(f"--teacher {teacher} is not the network this run began to learn (its SHA-256 "
                                   "differs): put that file back, or distil the new one in a new run")
