"""What one gradient update and one acting pass cost, by head and torso, with bot_6_train's own Learner.

    python benchmarks/update_cost.py                  # QR-DQN and IQN with N = N' = 8, 16, 32, 64;
                                                      # then both with IMPALA's torso (IQN: N = N' = 8)
    python benchmarks/update_cost.py --batch-size 64
    python benchmarks/update_cost.py --batch-size 64 --teacher models/SpaceInvaders-v0.safetensors
                                                      # students of a network (distillation): QR-DQN and
                                                      # IQN (N' = 8) on the Nature and half-width IMPALA torsos

Random frames in a replay buffer of 16,000 transitions; each figure is the mean over --repeats
calls after up to 5 to warm up. A student's update is timed twice: with every replayed state new to the
teacher, and with the teacher's quantiles of every state kept, as a run's buffer keeps them
(training/distill.py), beside the teacher's pass over the 8 states that a step of 8 games stores.
A run's update costs about the second plus the third times the states stored per update. Run it
with nothing else busy on the cores.
"""

import argparse
import os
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


def timed(call, repeats):
    for _ in range(min(5, repeats)):
        call()
    start = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - start) / repeats * 1000


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--teacher", metavar="MODEL", default=None,
                        help="time students of this network instead (bot_6_train.py --teacher)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    replay = filled_replay(rng)
    stacks = np.zeros((8, 4, 84, 84), np.uint8)
    teacher = ["--teacher", args.teacher, "--screen", atari_model.load_model(args.teacher).screen] if args.teacher else []
    learning = distill.Student if args.teacher else bot_6_train.Learner
    for name, network in STUDENTS if args.teacher else NETWORKS:
        options = bot_6_train.parse_args(["--batch-size", str(args.batch_size), *network, *teacher])
        options.bf16 = atari_model.use_bf16(options.precision, torch.device("cpu"))
        learner = learning(6, options, torch.device("cpu"))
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
