"""Which distillation loss teaches a student the teacher's choices soonest: each one trained from
the same start on the same states, then scored by how often its greedy action is the teacher's.

    python benchmarks/distill_loss.py                      # 10 games of 500 steps, 1,500 updates each
    python benchmarks/distill_loss.py --updates 400
    python benchmarks/distill_loss.py --student models/distill-nature-qr/last.safetensors
                                                           # a trained student instead, on all the states
    python benchmarks/distill_loss.py --games 16 --steps 1000 --updates 8000 --curve 1000
                                                           # how far the trainer's loss takes a student:
                                                           # its agreement every 1,000 updates, on states
                                                           # it learns from and on 4 games it never sees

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


def trainers_loss(temperature=distill.TEMPERATURE):
    """training/distill.py's loss: the quantiles' term averaged over the 50, plus the KL term at `temperature`."""
    return lambda p, y: quantile_loss_sum(p, y) / p.shape[2] + kl(temperature)(p, y)


LOSSES = {
    "quantiles (sum over the 50)": quantile_loss_sum,
    "quantiles (sum) + KL at T = 0.01": lambda p, y: quantile_loss_sum(p, y) + kl(0.01)(p, y),
    "quantiles (mean) + KL at T = 0.01": trainers_loss(0.01),
    f"quantiles (mean) + KL at T = {distill.TEMPERATURE} (distill.py)": trainers_loss(),
}


def random_shift(states, pixels, generator=None):
    """Each frame stack [B, 4, 84, 84] moved by up to `pixels` in each direction at random, the edge
    pixels repeated into the gap (DrQ's augmentation, Kostrikov et al. 2021), uint8."""
    size, _, height, width = states.shape
    padded = torch.nn.functional.pad(states.float(), (pixels,) * 4, mode="replicate")
    rows, cols = torch.randint(0, 2 * pixels + 1, (2, size), generator=generator).tolist()
    return torch.stack([padded[b, :, r:r + height, c:c + width] for b, (r, c) in enumerate(zip(rows, cols))]).to(
        states.dtype)


def train_student(loss, states, quantiles, learn_from, updates, seed=0, every=None, report=None, augment=None,
                  torso="nature"):
    """A QR-DQN student trained on batches of 64 of the states `learn_from`, the same for every call
    (report(updates_done, student) after every `every` updates, where given; the student sees
    augment(states) instead of the states, where given)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    student = atari_model.QNetwork(quantiles.shape[1], 50, screen="average", torso=torso)
    optimizer = torch.optim.Adam(student.parameters(), lr=bot_6_train.LEARNING_RATE[0][1], eps=bot_6_train.ADAM_EPS)
    for done in range(updates):
        if every and done and done % every == 0:
            report(done, student)
        batch = rng.choice(learn_from, bot_6_train.BATCH_SIZE)
        batch_states = torch.from_numpy(states[batch])
        value = loss(student(augment(batch_states) if augment else batch_states), quantiles[batch]).mean()
        optimizer.zero_grad()
        value.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), bot_6_train.MAX_GRAD_NORM)
        optimizer.step()
    return student


def agreement(student, states, rows, teacher_values):
    """How often the student's greedy action is the teacher's on states[rows], the mean gap of their
    values, and what the student's choice loses in the teacher's values: max_a Q_T(s, a) - Q_T(s, a_student),
    averaged (where the teacher's best two lie within a hair, choosing either loses next to nothing)."""
    with torch.no_grad():
        values = torch.cat([student.q_values(torch.from_numpy(states[part]))
                            for part in np.array_split(rows, max(1, len(rows) // 100))])
    teacher = teacher_values[rows]
    chosen = values.argmax(1)
    agree = (chosen == teacher.argmax(1)).float().mean().item()
    lost = (teacher.max(1).values - teacher.gather(1, chosen[:, None])[:, 0]).mean().item()
    return agree, (values - teacher).abs().mean().item(), lost


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=bot_6_dqn.MODEL_PATH, help="the teacher")
    parser.add_argument("--games", type=bot_common.positive_int, default=10, help="games the teacher plays side by side")
    parser.add_argument("--steps", type=bot_common.positive_int, default=500, help="steps of each of its games")
    parser.add_argument("--updates", type=bot_common.positive_int, default=1500, help="updates of each student")
    parser.add_argument("--threads", type=bot_common.positive_int, default=bot_common.cpu_cores())
    parser.add_argument("--student", metavar="MODEL", default=None,
                        help="score this network on the teacher's states instead of training students")
    parser.add_argument("--curve", metavar="UPDATES", type=bot_common.positive_int, default=None,
                        help="train one student with training/distill.py's loss, and every UPDATES updates give its "
                             "agreement on 1,000 of the states it learns from and on those of 4 other games")
    parser.add_argument("--temperature", type=bot_common.positive_float, default=distill.TEMPERATURE,
                        help="with --curve: the KL term's temperature T")
    parser.add_argument("--torso", choices=atari_model.TORSOS, default="nature", help="with --curve: the student's torso")
    parser.add_argument("--shift", metavar="PIXELS", type=bot_common.non_negative_int, default=0,
                        help="with --curve: shift each screen the student learns from by up to PIXELS at random")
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
        agree, gap, lost = agreement(student, states, np.arange(len(states)), values)
        print(f"{args.student}: greedy action the teacher's on {agree:.1%} of them; mean |Q - Q_teacher| {gap:.3f}; "
              f"its choices lose {lost:.4f} of the teacher's values a state")
        return
    if args.curve:
        learning_curve(teacher, states, quantiles, args)
        return
    order = np.random.default_rng(0).permutation(len(states))
    held_out, learn_from = order[:HELD_OUT], order[HELD_OUT:]
    print(f"| loss ({args.updates} updates of 64) | greedy action the teacher's | mean |Q - Q_teacher| | seconds |")
    print("|---|---|---|---|")
    for name, loss in LOSSES.items():
        start = time.perf_counter()
        agree, gap, _ = agreement(train_student(loss, states, quantiles, learn_from, args.updates), states, held_out,
                                  values)
        print(f"| {name} | {agree:.1%} | {gap:.3f} | {time.perf_counter() - start:.0f} |", flush=True)


def learning_curve(teacher, states, quantiles, args):
    """--curve: one student, its agreement on states it learns from and on games it never sees."""
    unseen, unseen_quantiles = teacher_states(teacher, 4, args.steps, seed=41 + args.games)
    seen = np.random.default_rng(0).choice(len(states), HELD_OUT, replace=False)
    every_unseen = np.arange(len(unseen))
    print(f"{len(unseen)} states of 4 other games held out")
    print(f"random shifts of the student's screens: up to {args.shift} pixels" if args.shift else "no random shifts")
    seen_values, unseen_values = quantiles.mean(2), unseen_quantiles.mean(2)
    print(f"a QR-DQN student on the {args.torso} torso; the KL term at T = {args.temperature}; on the other games "
          f"a random choice loses {(unseen_values.max(1).values[:, None] - unseen_values).mean():.4f} of the "
          "teacher's value a state")
    print("| updates of 64 | greedy action the teacher's: states learned from | other games | "
          "teacher's value its choices lose there | mean |Q - Q_teacher| there |")
    print("|---|---|---|---|---|")

    def report(done, student):
        learned = agreement(student, states, seen, seen_values)[0]
        other, gap, lost = agreement(student, unseen, every_unseen, unseen_values)
        print(f"| {done} | {learned:.1%} | {other:.1%} | {lost:.4f} | {gap:.3f} |", flush=True)

    shifts = torch.Generator().manual_seed(0)
    augment = (lambda batch_states: random_shift(batch_states, args.shift, shifts)) if args.shift else None
    report(args.updates, train_student(trainers_loss(args.temperature), states, quantiles, np.arange(len(states)),
                                       args.updates, every=args.curve, report=report, augment=augment,
                                       torso=args.torso))


if __name__ == "__main__":
    main()
