"""Which distillation loss teaches a student the teacher's choices soonest: each one trained from
the same start on the same states, then scored by how often its greedy action is the teacher's.

    python benchmarks/distill_loss.py                      # 10 games of 500 steps, 1,500 updates each
    python benchmarks/distill_loss.py --updates 400
    python benchmarks/distill_loss.py --student models/distill-nature-qr/last.safetensors
                                                           # a trained student instead, on all the states

1. The teacher (the shipped network, acting on 8 fractions) plays --games games side by side for
   --steps steps, epsilon 0.05 (seeds 41 on); every state it sees is kept, with its quantiles of
   each action at 8 evenly spaced fractions, as training/distill.py takes them.
2. 1,000 of the states are held out; each loss trains a QR-DQN student on the Nature torso (50
   quantiles, bot_6_train's Adam and gradient clipping) for --updates batches of 64 drawn from
   the others, the same batches for every loss.
3. For each: how often the student's greedy action is the teacher's on the held-out states, and
   how far its values lie from the teacher's.

The states of one game follow each other, so held-out states have neighbours among those learned
from: the figures compare the losses, they do not predict a student's play. Nothing else should
run on the cores.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import atari_model  # noqa: E402
import bot_6_dqn  # noqa: E402
import bot_6_train  # noqa: E402
import bot_common  # noqa: E402
import side_by_side  # noqa: E402
from training import distill  # noqa: E402

TEACHER_FRACTIONS = 8
HELD_OUT = 1000


def teacher_states(teacher, games, steps, seed=41, epsilon=0.05):
    """The frame stacks the teacher's own play shows it, uint8 [S, 4, 84, 84], and its quantiles there
    [S, A, 8]: those it acts on (show_screen gave it TEACHER_FRACTIONS), as training/distill.py takes them."""
    play = side_by_side.Games(bot_6_dqn.ENV_ID, teacher.screen, games, seed, games)
    rng, states, quantiles = np.random.default_rng(seed), [], []
    for _ in range(steps):
        stacks = play.stack.frames[play.active].copy()
        with torch.no_grad():
            quantiles.append(teacher.quantiles(torch.from_numpy(stacks)))
        states.append(stacks)
        actions = quantiles[-1].mean(dim=2).argmax(dim=1).numpy()
        explore = rng.random(len(actions)) < epsilon
        actions[explore] = rng.integers(play.n_actions, size=int(explore.sum()))
        play.step(actions)
        if not play.active:
            break
    play.close()
    return np.concatenate(states), torch.cat(quantiles)


def quantile_loss_sum(predicted, target):
    """The quantile Huber loss of a QR-DQN student's quantiles [B, A, N], summed over them, averaged over the actions."""
    size, _, n = predicted.shape
    taus = atari_model.midpoint_fractions(n, "cpu").expand(size, -1)
    return distill.fitted_quantiles(predicted, target, taus, bot_6_train.quantile_huber_loss) * n


def kl(temperature):
    return lambda predicted, target: distill.policy_divergence(target.mean(2), predicted.mean(2), temperature)


LOSSES = {
    "quantiles (sum over the 50)": quantile_loss_sum,
    "quantiles (sum) + KL at T = 0.01": lambda p, y: quantile_loss_sum(p, y) + kl(0.01)(p, y),
    "quantiles (mean) + KL at T = 0.01": lambda p, y: quantile_loss_sum(p, y) / p.shape[2] + kl(0.01)(p, y),
    f"quantiles (mean) + KL at T = {distill.TEMPERATURE} (distill.py)":
        lambda p, y: quantile_loss_sum(p, y) / p.shape[2] + kl(distill.TEMPERATURE)(p, y),
}


def train_student(loss, states, quantiles, learn_from, updates, seed=0):
    """A QR-DQN student trained on batches of 64 of the states `learn_from`, the same for every call."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    student = atari_model.QNetwork(quantiles.shape[1], 50, screen="average")
    optimizer = torch.optim.Adam(student.parameters(), lr=bot_6_train.LEARNING_RATE, eps=bot_6_train.ADAM_EPS)
    for _ in range(updates):
        batch = rng.choice(learn_from, bot_6_train.BATCH_SIZE)
        value = loss(student(torch.from_numpy(states[batch])), quantiles[batch]).mean()
        optimizer.zero_grad()
        value.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), bot_6_train.MAX_GRAD_NORM)
        optimizer.step()
    return student


def agreement(student, states, rows, teacher_values):
    """How often the student's greedy action is the teacher's on states[rows], and the mean gap of their values."""
    with torch.no_grad():
        values = torch.cat([student.q_values(torch.from_numpy(states[part]))
                            for part in np.array_split(rows, max(1, len(rows) // 100))])
    agree = (values.argmax(1) == teacher_values[rows].argmax(1)).float().mean().item()
    return agree, (values - teacher_values[rows]).abs().mean().item()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=bot_6_dqn.MODEL_PATH, help="the teacher")
    parser.add_argument("--games", type=bot_common.positive_int, default=10, help="games the teacher plays side by side")
    parser.add_argument("--steps", type=bot_common.positive_int, default=500, help="steps of each of its games")
    parser.add_argument("--updates", type=bot_common.positive_int, default=1500, help="updates of each student")
    parser.add_argument("--threads", type=bot_common.positive_int, default=bot_common.cpu_cores())
    parser.add_argument("--student", metavar="MODEL", default=None,
                        help="score this network on the teacher's states instead of training students")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        teacher = bot_6_dqn.show_screen(atari_model.load_model(args.model), "model", TEACHER_FRACTIONS)
        student = atari_model.load_model(args.student) if args.student else None
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    states, quantiles = teacher_states(teacher, args.games, args.steps)
    if len(states) <= HELD_OUT + bot_6_train.BATCH_SIZE:
        bot_common.fail(f"{len(states)} states: give more --games or --steps")
    values = quantiles.mean(2)
    ranked = values.sort(1).values
    print(f"{len(states)} states of the teacher's play; the median gap between its two best values: "
          f"{(ranked[:, -1] - ranked[:, -2]).median():.4f}", flush=True)
    if student is not None:
        agree, gap = agreement(student, states, np.arange(len(states)), values)
        print(f"{args.student}: greedy action the teacher's on {agree:.1%} of them; mean |Q - Q_teacher| {gap:.3f}")
        return
    order = np.random.default_rng(0).permutation(len(states))
    held_out, learn_from = order[:HELD_OUT], order[HELD_OUT:]
    print(f"| loss ({args.updates} updates of 64) | greedy action the teacher's | mean |Q - Q_teacher| | seconds |")
    print("|---|---|---|---|")
    for name, loss in LOSSES.items():
        start = time.perf_counter()
        agree, gap = agreement(train_student(loss, states, quantiles, learn_from, args.updates), states, held_out, values)
        print(f"| {name} | {agree:.1%} | {gap:.3f} | {time.perf_counter() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
