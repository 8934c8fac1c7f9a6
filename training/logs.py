"""A training run's logs: the CSV rows, the training clock, and the learning curve drawn from them."""

import csv
import os
import threading
import time

import numpy as np

import bot_common
from training import options

TRAIN_FIELDS = ["step", "frames", "hours", "games", "score_mean", "score_min", "score_max", "epsilon",
                "loss", "steps_per_s", "learning_rate", "train_every", "screen", "replay", "double_q"]
EVAL_FIELDS = ["step", "frames", "hours", "games", "score_mean", "score_std", "score_min", "score_max"]
PUBLISHED_SCORES = ((148, "random agent"), (1669, "human"))  # the DQN papers' tables, drawn on the curve
TICK_SECONDS = 1.0  # the training clock's background thread looks at the time this often ...
PAUSE_SECONDS = 10.0  # ... and a gap this long between two looks is a pause (SIGSTOP, a suspended machine)


def train_log(out):
    return os.path.join(out, "train_log.csv")


def eval_log(out):
    return os.path.join(out, "eval_log.csv")


def curve(out):
    return os.path.join(out, "learning_curve.png")


def start_logs(out, step, schedules, out_made=False):
    """Keep log rows up to `step` (the checkpoint's): the curve stays continuous over resumes.

    Rows written before a scheduled option's column existed get the value of its schedule. A log
    that cannot be written (a full disk) gives a UserError, the logs left as they were; a new run's
    folder, empty then, is removed if this run made it (`out_made`): a folder the user made stays."""
    for path, fields in ((train_log(out), TRAIN_FIELDS), (eval_log(out), EVAL_FIELDS)):
        rows = [r for r in read_rows(path) if int(r["step"]) <= step] if os.path.exists(path) else []
        for key in options.SCHEDULED:
            if key in fields:
                for r in rows:
                    r[key] = r.get(key) or options.scheduled_value(schedules[key], int(r["step"]))

        def write(tmp, rows=rows, fields=fields):
            with open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields)
                writer.writeheader()
                writer.writerows(rows)

        try:
            bot_common.atomic_write(path, write)
        except OSError as error:
            removed = ""
            if out_made and step == 0 and os.path.isdir(out) and not os.listdir(out):  # nothing of a run in it
                try:
                    os.rmdir(out)
                    removed = f"; the new run's folder {out} is removed"
                except OSError:
                    pass
            raise bot_common.UserError(f"{path} could not be written ({bot_common.why(error)}){removed}: "
                                       "free space there, or pick another --out") from None


def read_rows(path, then="resume"):
    """The rows of a log, each with a whole-number step; UserError naming the first row that is not
    one (the file is left as it is, to be mended by hand, and `then` says what to do next)."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except UnicodeDecodeError as error:
        raise bot_common.UserError(f"{path} cannot be read as a log: it is not text (byte {error.start} is not "
                                   f"UTF-8); give the {os.path.basename(path)} of a run") from None
    except (OSError, csv.Error) as error:
        raise bot_common.UserError(f"{path} cannot be read as a log ({bot_common.why(error)})") from None
    for number, row in enumerate(rows, 2):  # line 1 is the header
        try:
            int(row["step"])
        except (KeyError, TypeError, ValueError):
            raise bot_common.UserError(f"{path}, line {number}: not a log row of bot_6_train.py; mend or delete "
                                       f"that line, then {then}") from None
    return rows


def append(path, fields, row):
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=fields).writerow(row)


class Stopwatch:
    """Training hours over all starts: the checkpoint's, plus this start's so far, less the time
    the process stood still (paused with SIGSTOP while something else used the cores): a
    background thread ticks once a second, and a tick that comes far too late marks a pause."""

    def __init__(self, progress):
        self.progress, self.since, self.paused = progress, time.monotonic(), 0.0
        threading.Thread(target=self._tick, daemon=True).start()

    def _tick(self):
        last = time.monotonic()
        while True:
            time.sleep(TICK_SECONDS)
            now = time.monotonic()
            if now - last > PAUSE_SECONDS:
                self.paused += now - last - TICK_SECONDS
            last = now

    def hours(self):
        return self.progress["hours"] + (time.monotonic() - self.since - self.paused) / 3600

    def bank(self):
        """Move this start's time so far into progress["hours"] (before a checkpoint)."""
        now, paused = time.monotonic(), self.paused
        self.progress["hours"] += (now - self.since - paused) / 3600
        self.since, self.paused = now, self.paused - paused


class LogWindow:
    """What happened since the last row of train_log.csv: ended games, losses, speed."""

    def __init__(self, step, stopwatch):
        self.scores, self.losses, self.step, self.stopwatch = [], [], step, stopwatch
        self.hours = stopwatch.hours()

    def row(self, progress, epsilon, args):
        """The CSV row for the window that ends now; starts the next window."""
        hours = self.stopwatch.hours()
        speed = (progress["step"] - self.step) / max((hours - self.hours) * 3600, 1e-9)
        row = {"step": progress["step"], "frames": progress["frames"], "hours": round(hours, 4),
               "games": progress["games"], "epsilon": round(epsilon, 4),
               "loss": round(float(np.mean(self.losses)), 5) if self.losses else "",
               "steps_per_s": round(speed, 1), "score_mean": "", "score_min": "", "score_max": "",
               **{key: getattr(args, key) for key in options.SCHEDULED}}
        if self.scores:
            row.update(score_mean=round(float(np.mean(self.scores)), 1),
                       score_min=min(self.scores), score_max=max(self.scores))
        self.__init__(progress["step"], self.stopwatch)
        return row


def plot_curve(train_csv, eval_csv, png, title):
    """Game score against emulator frames (left) and evaluation score against training hours (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def read(path):
        if not os.path.exists(path):
            return []
        with open(path, newline="") as f:
            return [r for r in csv.DictReader(f) if r["score_mean"] != ""]

    def column(rows, key, scale=1.0):
        return np.array([float(r[key]) / scale for r in rows])

    train, evals = read(train_csv), read(eval_csv)
    fig, (by_frames, by_hours) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    axes = ((by_frames, "frames", 1e6), (by_hours, "hours", 1.0))  # each panel: its x column and scale
    if train:
        by_frames.plot(column(train, "frames", 1e6), column(train, "score_mean"), color="tab:blue", alpha=0.5,
                       linewidth=1, label="training games (epsilon-greedy)")
        for before, row in zip(train, train[1:]):  # where a scheduled option changed
            changes = [label(row[key]) for key, (_, label) in options.SCHEDULED.items()
                       if row.get(key) != before.get(key)]
            if changes:
                for ax, x_key, scale in axes:
                    ax.axvline(float(before[x_key]) / scale, color="tab:green", linestyle="--", linewidth=1)
                # written downwards from the top along the line, so that changes close together stay
                # legible, where the scores (which rise over a run) leave the panel emptiest
                by_frames.annotate(", ".join(changes), (float(before["frames"]) / 1e6, 1),
                                   xycoords=("data", "axes fraction"), xytext=(2, -3), textcoords="offset points",
                                   rotation=90, ha="left", va="top", fontsize=8, color="tab:green",
                                   bbox=dict(facecolor="white", edgecolor="none", alpha=0.7, pad=1))
    games = "/".join(sorted({r["games"] for r in evals}, key=int))  # the count may change on resume
    for ax, x_key, scale in axes:
        if evals:
            x, mean, std = column(evals, x_key, scale), column(evals, "score_mean"), column(evals, "score_std")
            ax.plot(x, mean, "o-", color="tab:red", label=f"evaluation ({games} games: mean, ± 1 std)")
            ax.fill_between(x, mean - std, mean + std, color="tab:red", alpha=0.15)
        for score, _ in PUBLISHED_SCORES:
            ax.axhline(score, color="grey", linestyle=":", linewidth=1)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # the hours panel has nothing to name before the first evaluation
            ax.legend(loc="upper left", fontsize=8)
    # the published scores named once, outside the shared y axis's right end, where no score is drawn;
    # the lowest line's name below it and the others' above, so that close lines keep theirs apart
    lowest = min(score for score, _ in PUBLISHED_SCORES)
    for score, who in PUBLISHED_SCORES:
        below = score == lowest
        by_hours.annotate(f"{who} ({score})", (1, score), xycoords=("axes fraction", "data"),
                          xytext=(3, -1 if below else 1), textcoords="offset points", ha="left",
                          va="top" if below else "bottom", fontsize=8, color="grey", annotation_clip=False)
    by_frames.set_xlabel("emulator frames (millions)")
    by_frames.set_ylabel("game score (all lives)")
    by_hours.set_xlabel("training hours")
    fig.suptitle(title)
    fig.tight_layout()
    bot_common.write_figure(fig, png)
