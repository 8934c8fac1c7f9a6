"""Distillation (`bot_6_train.py --teacher MODEL`): a network learns another network's quantiles,
not the rewards' returns.

A strong network's play is dear: the shipped one's IMPALA torso costs more per screen than the
emulator that draws it. A cheaper network (the student, any head and torso of the trainer's) can
learn to play as it does from it (policy distillation, Rusu et al. 2016). The trainer's loop stays
as it is: the student plays epsilon-greedily and fills the replay buffer, so it learns on the
states that its own play reaches (as DAgger does), and its evaluations and best network are the
trainer's. Only the target changes: for each replayed state s and every action a, the teacher's
quantiles at N' fractions tau'_j are the samples

    y_{a,j} = Z^teacher_{tau'_j}(s, a),

and the student's quantiles Z_{tau_i}(s, a) at its N fractions are fitted to them with the same
quantile Huber loss, averaged over the actions. The rewards, the target network and the n-step
returns take no part.
"""

import torch

import atari_model
import bot_common
import progress_file


def student(learner_class, quantile_huber_loss):
    """The trainer's learner class (bot_6_train.Learner), its targets the teacher's quantiles."""

    class Student(learner_class):
        def __init__(self, n_actions, args, device):
            super().__init__(n_actions, args, device)
            self.teacher = atari_model.load_model(args.teacher, device)
            if self.teacher.n_actions != n_actions:
                raise bot_common.UserError(f"--teacher {args.teacher} has {self.teacher.n_actions} actions, and "
                                           f"{args.env} {n_actions}: distil a network of the same game")
            if self.teacher.screen != args.screen:
                raise bot_common.UserError(f"--teacher {args.teacher} sees the {self.teacher.screen} screen: give "
                                           f"the student --screen {self.teacher.screen}, so that both see the same")

        def losses(self, batch, to):
            """Each replayed state's loss, [B]: the quantile Huber loss of the student's quantiles of
            each action against the teacher's, averaged over the actions."""
            states, size = to(batch.states), len(batch.actions)
            with self.autocast():
                with torch.no_grad():  # the teacher's fractions: drawn (IQN) or its own fixed ones (QR-DQN)
                    target = self.teacher(states, self.teacher.fractions(size, self.args.n_target_taus)).float()
                taus = self.online.fractions(size, self.args.n_taus)
                predicted = self.online(states, taus).float()  # [B, A, N]
            n_actions = predicted.shape[1]
            losses = quantile_huber_loss(predicted.flatten(0, 1), target.flatten(0, 1),
                                         taus.repeat_interleave(n_actions, dim=0))
            return losses.view(size, n_actions).mean(dim=1)

    return Student


def check_teacher(progress, teacher):
    """Note the teacher file's SHA-256 in the run's progress at its first start; refuse a resume
    whose teacher file is another network (replaced by a newer one, say)."""
    digest = progress_file.file_digest(teacher)
    if progress.setdefault("teacher_sha256", digest) != digest:
        raise bot_common.UserError(f"--teacher {teacher} is not the network this run began to learn (its SHA-256 "
                                   "differs): put that file back, or distil the new one in a new run")
