"""A run's training games beside Dopamine's published curve of the same agent, at equal frames.

    python -m training.dopamine results/runs/spaceinvaders-iqn-impala --agent IQN --torso impala --png beside-dopamine.png

Dopamine's baselines give, for each iteration of 1M emulator frames (sticky actions 0.25, frame
skip 4: SpaceInvaders-v0's settings), the mean score of the training games of each of 5 seeds;
results/dopamine-spaceinvaders.csv keeps their mean and the lowest and highest seed. A run's figure
at the same point is the mean of its own training games that ended in those 1M frames, weighted
as in run_scores. Both are epsilon-greedy games played while learning, so they sit below an
evaluation's scores; what they share is the frame count, not the machine, the replay ratio or
the hours.
"""

import argparse
import csv
import os

import numpy as np

import bot_common
from training import run_scores

PUBLISHED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results",
                         "dopamine-spaceinvaders.csv")


def read_published(path, agent, torso):
    """{frames in millions at the iteration's end: (mean, lowest seed, highest seed)} of one agent."""
    if not os.path.exists(path):
        raise bot_common.UserError(f"{path} does not exist: give Dopamine's curves with --published")
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(line for line in f if not line.startswith("#"))]
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise bot_common.UserError(f"{path} is not a table of Dopamine's curves ({bot_common.why(error)})") from None
    try:
        curve = {int(r["frames_m"]): (float(r["mean"]), float(r["min_seed"]), float(r["max_seed"]))
                 for r in rows if r["agent"] == agent and r["torso"] == torso}
    except KeyError as error:
        raise bot_common.UserError(f"{path} is not a table of Dopamine's curves (it has no column {error})") from None
    except (TypeError, ValueError) as error:
        raise bot_common.UserError(f"{path} is not a table of Dopamine's curves ({bot_common.why(error)})") from None
    if not rows:
        raise bot_common.UserError(f"{path} holds no rows of Dopamine's curves: give them with --published (the "
                                   "columns agent, torso, frames_m, mean, min_seed, max_seed)")
    if not curve:
        known = sorted({f"{r['agent']} on {r['torso']}" for r in rows})
        raise bot_common.UserError(f"{path} has no curve of {agent} on {torso}: it has {', '.join(known)}")
    return curve


def beside(run, curve):
    """[(frames in millions, the run's mean over those 1M frames, Dopamine's mean, low, high)] for
    every iteration both reach (the run's mean None where none of its games ended in it)."""
    reached = int(run[-1, 0] // 1e6) if len(run) else 0
    return [(m, run_scores.window_mean(run, 0, m * 1e6, 1e6), *curve[m])
            for m in sorted(curve) if m <= reached]


def table(points, every):
    """Markdown: every `every` millions of frames and the last point."""
    chosen = [p for p in points if p[0] % every == 0 or p is points[-1]]
    lines = ["| frames | this run | Dopamine: mean of 5 seeds | lowest and highest seed | run / Dopamine |",
             "|---|---|---|---|---|"]
    for m, mine, mean, low, high in chosen:
        ours = "-" if mine is None else f"{mine:.0f}"
        ratio = "-" if mine is None else f"{mine / mean:.2f}"
        lines.append(f"| {m - 1}M-{m}M | {ours} | {mean:.0f} | {low:.0f} to {high:.0f} | {ratio} |")
    return "\n".join(lines)


def plot(points, png, name, label):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames, mine, mean, low, high = (np.array([p[i] for p in points], dtype=float) for i in range(5))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.fill_between(frames, low, high, color="tab:grey", alpha=0.25, label=f"{label}: lowest to highest of 5 seeds")
    ax.plot(frames, mean, color="tab:grey", label=f"{label}: mean of 5 seeds")
    ax.plot(frames, mine, "o-", color="tab:blue", markersize=3, label=f"{name} (2 CPU cores)")
    ax.set_xlabel("emulator frames (millions)")
    ax.set_ylabel("training-game score, mean over each 1M frames")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    bot_common.write_figure(fig, png)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="folder of a training run (with its train_log.csv)")
    parser.add_argument("--agent", default="IQN", help="Dopamine's agent: DQN, C51, QR-DQN, IQN or Rainbow")
    parser.add_argument("--torso", default="impala", choices=["impala", "nature"], help="Dopamine's network")
    parser.add_argument("--published", default=PUBLISHED, help="Dopamine's curves (default: %(default)s)")
    parser.add_argument("--every", type=bot_common.positive_int, default=5,
                        help="millions of frames between the rows of the table (and the last point)")
    parser.add_argument("--png", help="also draw both curves into this PNG file")
    args = parser.parse_args(argv)
    try:
        if args.png:  # before the tables: a figure that cannot be written is known now
            bot_common.check_output(args.png, "--png")
        curve = read_published(args.published, args.agent, args.torso)
        run = run_scores.read_run(args.run)
        points = beside(run, curve)
        if not points:
            raise bot_common.UserError(f"{args.run} has not reached 1M frames yet")
        name = os.path.basename(os.path.normpath(args.run))
        print(f"Training-game score of {name} and of Dopamine's {args.agent} on the {args.torso} torso, "
              "each over the same 1M frames:\n")
        print(table(points, args.every))
        if args.png:
            plot(points, args.png, name, f"Dopamine's {args.agent}, {args.torso} torso")
            print(f"\nwrote {args.png}")
    except bot_common.UserError as error:
        bot_common.fail(str(error))


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
