"""How far resumes of one checkpoint part ways: weights, losses and greedy actions side by side.

    python benchmarks/compare_resumes.py START REFERENCE OTHER [OTHER ...] [--states DIR]

START is the checkpoint all of them resumed from, REFERENCE and each OTHER the run folder of one
resume (`bot_6_train.py --out DIR --resume --steps N`). For each OTHER it prints the distance of
its online network from REFERENCE's, as a fraction of how far REFERENCE moved from START; the
mean loss of the log rows after START; and, on real states (the frame stacks of a replay buffer
kept with --keep-replay on, in --states DIR/replay), how often its greedy action is REFERENCE's and
the mean absolute difference of their Q-values. A resume from the same file with another seed
shows how far two resumes part ways by chance alone (models/TRAINING.md, section 6).
"""

import argparse
import csv
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import bot_6_train  # noqa: E402
from training import checkpoint, options  # noqa: E402


def network_of(path):
    """The online network of a checkpoint file, built for its run's options."""
    state = checkpoint.read(path)
    args = bot_6_train.parse_args([])
    options.restore(args, state, renew=False)
    network = bot_6_train.build_network(args, int(state["online"]["head.bias"].numel()) //
                                        (args.n_quantiles if args.head == "qr" else 1))
    network.load_state_dict(state["online"])
    return network.eval(), state


def flat(network):
    return torch.cat([p.detach().reshape(-1) for p in network.parameters()])


def losses_after(folder, step):
    with open(os.path.join(folder, "train_log.csv"), newline="") as f:
        return [float(r["loss"]) for r in csv.DictReader(f) if int(r["step"]) > step and r["loss"]]


def kept_states(folder, count, rng):
    """`count` frame stacks of 4 consecutive frames of one game from a kept buffer's frames.npy."""
    frames = np.load(os.path.join(folder, "replay", "frames.npy"), mmap_mode="r")
    first = np.load(os.path.join(folder, "replay", "first.npy"), mmap_mode="r")
    games, slots = rng.integers(frames.shape[0], size=count * 2), rng.integers(3, frames.shape[1], size=count * 2)
    inside = ~np.array([first[g, s - 2:s + 1].any() for g, s in zip(games, slots)])  # no game begins within
    games, slots = games[inside][:count], slots[inside][:count]
    return torch.from_numpy(np.stack([frames[g, s - 3:s + 1] for g, s in zip(games, slots)]))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("start", help="the checkpoint every run resumed from")
    parser.add_argument("reference", help="run folder of the reference resume")
    parser.add_argument("others", nargs="+", help="run folders of the resumes to compare with it")
    parser.add_argument("--states", help="a run folder whose kept replay buffer gives the states")
    parser.add_argument("--count", type=int, default=2000, help="states for the greedy actions")
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    start, start_state = network_of(args.start)
    reference, _ = network_of(os.path.join(args.reference, checkpoint.NAME))
    moved = (flat(reference) - flat(start)).norm().item()
    states = kept_states(args.states, args.count, np.random.default_rng(0)) if args.states else None
    step = start_state["progress"]["step"]
    print(f"from step {step}; {args.reference} moved {moved:.4f} from the start (L2 over all weights)")
    print("| run | last step | distance from the reference / its move | mean loss after the start | "
          "greedy action as the reference's | mean abs. Q difference |")
    print("|---|---|---|---|---|---|")
    runs = [(args.start, (start, start_state))] + [
        (folder, network_of(os.path.join(folder, checkpoint.NAME))) for folder in [args.reference] + args.others]
    for folder, (network, state) in runs:
        distance = (flat(network) - flat(reference)).norm().item() / moved
        losses = losses_after(folder, step) if os.path.isdir(folder) else []
        cells = [folder, str(state["progress"]["step"]), f"{distance:.3f}",
                 f"{np.mean(losses):.4f} ({len(losses)} rows)" if losses else "-"]
        if states is not None:
            q, q_reference = network.q_values(states), reference.q_values(states)
            same = (q.argmax(1) == q_reference.argmax(1)).float().mean().item()
            cells += [f"{same:.3f}", f"{(q - q_reference).abs().mean().item():.4f}"]
        else:
            cells += ["-", "-"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
