"""What one gradient update and one acting pass cost, by head and torso, with bot_6_train's own Learner.

    python benchmarks/update_cost.py                  # QR-DQN and IQN with N = N' = 8, 16, 32, 64;
                                                      # then both with IMPALA's torso (IQN: N = N' = 8)
    python benchmarks/update_cost.py --batch-size 64
    python benchmarks/update_cost.py --batch-size 64 --teacher models/SpaceInvaders-v0.safetensors
                                                      # students of a network (distillation): QR-DQN and
                                                      # IQN (N' = 8) on the Nature and half-width IMPALA torsos
    python benchmarks/update_cost.py --compare "" "--torso impala-pooled" "--batch-size 128 --train-every 32"
                                                      # the trainer's options, each set beside the first's

Random frames in a replay buffer of 16,000 transitions; each figure is the mean over --repeats
calls after up to 5 to warm up. A student's update is timed twice: with every replayed state new to the
teacher, and with the teacher's quantiles of every state kept, as a run's buffer keeps them
(training/distill.py), beside the teacher's pass over the 8 states that a step of 8 games stores.
A run's update costs about the second plus the third times the states stored per update. Run it
with nothing else busy on the cores.

--compare times sets of bot_6_train's options (the defaults, with each set's changes) in turns, a
round of each after the other, so that a machine whose speed drifts by a third from minute to
minute (shared cores do) slows them alike. Per set: an update's least and median time over the
rounds, and what learning and acting cost per agent step (an update per --train-every steps, one
acting pass per step of --num-envs games), the step beside the first set's.
"""

import argparse
import os
import shlex
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import atari_model  # noqa: E402
import bot_6_train  # noqa: E402
from training import distill  # noqa: E402

def iqn(n):
    return ["--head", "iqn", "--n-taus", str(n), "--n-target-taus", str(n)]


# each row names its head and torso: the trainer's defaults are one recipe's and may change
QR, NATURE = ["--head", "qr"], ["--torso", "nature"]
IMPALA, IMPALA_HALF = ["--torso", "impala"], ["--torso", "impala-half"]
NETWORKS = ([("qr, 50 quantiles", QR + NATURE)] + [(f"iqn, N = N' = {n}", iqn(n) + NATURE) for n in (8, 16, 32, 64)]
            + [("qr, impala torso", QR + IMPALA), ("iqn 8, impala torso", iqn(8) + IMPALA)])
STUDENTS = [("qr student, nature", QR + NATURE), ("iqn 8 student, nature", iqn(8) + NATURE),
            ("qr student, impala-half", QR + IMPALA_HALF)]


def filled_replay(rng, n_envs=8, steps=2000, buffer_class=bot_6_train.ReplayBuffer):
    replay = buffer_class(n_envs, n_envs * steps, 3, 0.99, rng)
    for step in range(steps):
        replay.add(rng.integers(0, 256, (n_envs, 84, 84), dtype=np.uint8), np.full(n_envs, step == 0),
                   rng.integers(6, size=n_envs), np.zeros(n_envs, np.float32), np.zeros(n_envs, bool))
    return replay


def labelled_replay(rng, student, n_envs=8, steps=64):
    """A distillation's buffer of 512 states, the teacher's quantiles of every one of them kept already."""
    replay = filled_replay(rng, n_envs, steps, distill.TeacherLabels)
    games, slots = np.divmod(np.arange(n_envs * steps), steps)
    for rows in np.array_split(np.arange(len(games)), 8):
        where = games[rows], slots[rows]
        replay.teacher_quantiles(where, torch.from_numpy(replay.stacks(*where)), student.teacher_quantiles)
    return replay


def timed(call, repeats, warm_up=5):
    for _ in range(min(warm_up, repeats)):
        call()
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - start) / repeats * 1000


def cpu_learner(argv, learning=bot_6_train.Learner):
    """The trainer's learner (or a variant's) for these bot_6_train options, on the CPU in the
    arithmetic --precision picks there."""
    options = bot_6_train.parse_args(argv)
    options.bf16 = atari_model.use_bf16(options.precision, torch.device("cpu"))
    return learning(6, options, torch.device("cpu")), options


def compared(option_sets, rounds, repeats, rng, replay):
    """Rows of (options, update ms: least and median, acting ms, agent step ms: least), the sets timed in turns."""
    learners = []
    for text in option_sets:
        learner, options = cpu_learner(shlex.split(text))
        stacks = np.zeros((options.num_envs, atari_model.STACK, 84, 84), np.uint8)
        timed(lambda: learner.learn(replay), 2, warm_up=0)
        learners.append((learner, options, stacks, [], []))
    for _ in range(rounds):
        for learner, options, stacks, updates, acts in learners:
            updates.append(timed(lambda: learner.learn(replay), repeats, warm_up=0))
            acts.append(timed(lambda: learner.act(stacks, 0.01, rng), repeats, warm_up=0))
    rows = []
    for (learner, options, stacks, updates, acts), text in zip(learners, option_sets):
        step = min(updates) / options.train_every + min(acts) / options.num_envs
        rows.append((text, min(updates), statistics.median(updates), min(acts), step))
    return rows


def print_compared(rows):
    first_step = rows[0][-1]
    for text, least, median, act, step in rows:
        print(f"{text or '(the defaults)':40s} update {least:6.1f} ms (median {median:6.1f})   act {act:5.2f} ms   "
              f"per agent step {step:5.2f} ms, {first_step / step:4.2f}x the first's speed", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--teacher", metavar="MODEL", default=None,
                        help="time students of this network instead (bot_6_train.py --teacher)")
    parser.add_argument("--compare", nargs="+", metavar="OPTIONS", default=None,
                        help="time these sets of bot_6_train options in turns instead (\"\" for its defaults)")
    parser.add_argument("--rounds", type=int, default=8, help="--compare: rounds of --repeats calls for each set")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    replay = filled_replay(rng)
    if args.compare:
        return print_compared(compared(args.compare, args.rounds, args.repeats, rng, replay))
    stacks = np.zeros((8, 4, 84, 84), np.uint8)
    teacher = ["--teacher", args.teacher, "--screen", atari_model.load_model(args.teacher).screen] if args.teacher else []
    learning = distill.Student if args.teacher else bot_6_train.Learner
    for name, network in STUDENTS if args.teacher else NETWORKS:
        learner, _ = cpu_learner(["--batch-size", str(args.batch_size), *network, *teacher], learning)
        update = timed(lambda: learner.learn(replay), args.repeats)
        act = timed(lambda: learner.act(stacks, 0.01, rng), args.repeats)
        print(f"{name:20s} update (batch {args.batch_size}) {update:6.1f} ms   act (8 games) {act:5.2f} ms", flush=True)
        if args.teacher:  # a run's buffer keeps the teacher's quantiles: about one teacher pass per state stored
            labelled = labelled_replay(rng, learner)
            kept = timed(lambda: learner.learn(labelled), args.repeats)
            label = timed(lambda: learner.teacher_quantiles(torch.from_numpy(stacks)), args.repeats)
            print(f"{'':20s} with the teacher's quantiles kept: update {kept:6.1f} ms, the teacher on the 8 states "
                  f"of a step {label:5.1f} ms", flush=True)


if __name__ == "__main__":
    main()
