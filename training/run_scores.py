"""Training runs side by side: their training-game scores at equal frames and at equal hours.

    python -m training.run_scores results/runs/pilot-iqn results/runs/pilot-qr --png results/pilots.png

Each figure is the mean score of the training games (epsilon-greedy, all lives) that ended in a
window before the point: the last --frames-every million emulator frames, or the last
--hours-every training hours; the last column is the window that ends where the second-longest
run ends. Rows of train_log.csv are 10,000 steps each; a row's games are weighted by how many
ended in it, so a figure is the mean over those games, not over rows. A run that has not reached
a point shows "-".
"""

import argparse
import os

import numpy as np

import bot_common
from training import logs


def read_run(folder):
    """(frames, hours, games ended, mean score of those games) of each scored row of a run's log."""
    path = logs.train_log(folder)
    if not os.path.exists(path):
        raise bot_common.UserError(f"{folder} holds no {os.path.basename(path)}: not a training run's folder")
    rows = logs.read_rows(path, then="compare again")
    try:
        games = np.diff([0] + [int(r["games"]) for r in rows])
        scored = [(float(r["frames"]), float(r["hours"]), n, float(r["score_mean"]))
                  for r, n in zip(rows, games) if r["score_mean"] != "" and n > 0]
    except (KeyError, TypeError, ValueError) as error:
        raise bot_common.UserError(f"{path} is not a train_log.csv of bot_6_train.py ({bot_common.why(error)})") from None
    return np.array(scored, dtype=float).reshape(-1, 4)


def window_mean(run, column, end, width):
    """Mean score of the games that ended in (end - width, end] of `column` (0 frames, 1 hours);
    None when the run stops before `end`."""
    if not len(run) or run[-1, column] < end:
        return None
    inside = (run[:, column] > end - width) & (run[:, column] <= end)
    if not inside.any():
        return None
    return float(np.average(run[inside, 3], weights=run[inside, 2]))


def table(runs, column, points, width, labels, end, end_label):
    """Markdown: one row per run, one column per point, and a last one for the window that ends
    where the second-longest run ends (`end`), unless a point already lies there."""
    if len(points) and points[-1] < end:
        points, labels = np.append(points, end), labels + [end_label]
    if not len(points):
        return "(no point yet: the second-longest run has not reached the first)"
    lines = ["| run | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(points)]
    for name, run in runs.items():
        cells = [window_mean(run, column, p, width) for p in points]
        lines.append(f"| {name} | " + " | ".join("-" if c is None else f"{c:.0f}" for c in cells) + " |")
    return "\n".join(lines)


def plot(runs, png, smooth_rows=20):
    """Score against frames (left) and against hours (right), each run's rows smoothed over smooth_rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_frames, by_hours) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for name, run in runs.items():
        kernel = np.ones(min(smooth_rows, len(run)))
        games = np.convolve(run[:, 2], kernel, mode="valid")
        smoothed = np.convolve(run[:, 2] * run[:, 3], kernel, mode="valid") / games
        end = len(kernel) - 1
        by_frames.plot(run[end:, 0] / 1e6, smoothed, label=name)
        by_hours.plot(run[end:, 1], smoothed, label=name)
    for ax, label in ((by_frames, "emulator frames (millions)"), (by_hours, "training hours")):
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    by_frames.set_ylabel(f"training-game score (mean over {smooth_rows} log rows)")
    fig.tight_layout()
    bot_common.write_figure(fig, png)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="folders of training runs (each with its train_log.csv)")
    parser.add_argument("--frames-every", type=bot_common.positive_float, default=1.0,
                        help="millions of frames between the columns of the first table")
    parser.add_argument("--hours-every", type=bot_common.positive_float, default=0.5,
                        help="training hours between the columns of the second table")
    parser.add_argument("--png", help="also draw the runs' curves into this PNG file")
    args = parser.parse_args(argv)
    try:
        if args.png:  # before the tables: a figure that cannot be written is known now
            bot_common.check_output(args.png, "--png")
        runs = {os.path.basename(os.path.normpath(folder)): read_run(folder) for folder in args.runs}
        if not all(len(run) for run in runs.values()):
            raise bot_common.UserError("a run has no scored rows yet: " +
                                       ", ".join(name for name, run in runs.items() if not len(run)))
        # the tables go as far as the second-longest run: beyond it there is nothing to compare
        frames_end, hours_end = (sorted(run[-1, column] for run in runs.values())[-min(2, len(runs))]
                                 for column in (0, 1))
        frames = np.arange(1, int(frames_end / 1e6 / args.frames_every) + 1) * args.frames_every
        hours = np.arange(1, int(hours_end / args.hours_every) + 1) * args.hours_every
        print(f"Mean training-game score over the last {args.frames_every:g}M frames before each point:\n")
        end = frames_end / 1e6
        print(table(runs, 0, frames * 1e6, args.frames_every * 1e6, [f"{x:g}M" for x in frames],
                    frames_end, f"{end - args.frames_every:.2f}M-{end:.2f}M"))
        print(f"\nMean training-game score over the last {args.hours_every:g} training hours before each point:\n")
        print(table(runs, 1, hours, args.hours_every, [f"{x:g} h" for x in hours],
                    hours_end, f"{hours_end - args.hours_every:.2f}-{hours_end:.2f} h"))
        for name, run in runs.items():
            print(f"\n{name}: {run[-1, 0] / 1e6:.2f}M frames in {run[-1, 1]:.2f} training hours", end="")
        print()
        if args.png:
            plot(runs, args.png)
            print(f"wrote {args.png}")
    except bot_common.UserError as error:
        bot_common.fail(str(error))


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
