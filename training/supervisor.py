"""What watches over bot_6_train's loop: log rows, evaluations, checkpoints, the progress bar and Ctrl-C."""

import os
import signal
import sys

from training import checkpoint, logs, model_files


def crossed(step, advance, every):
    """How many multiples of `every` the step counter passed in its last advance."""
    return step // every - (step - advance) // every


class Supervisor:
    """(3) and (4): the log rows, evaluations and checkpoints of the loop, and the progress bar."""

    def __init__(self, args, progress, learner, rng, device):
        from tqdm import tqdm

        self.args, self.progress, self.learner, self.rng, self.device = args, progress, learner, rng, device
        # the same run goes several times slower on a CPU without fast bf16: say which arithmetic it got
        print(f"training on {model_files.note_machine(progress, args)} (--precision {args.precision})",
              file=sys.stderr, flush=True)
        logs.start_logs(args.out, progress["step"], args.schedules, args.out_made)
        model_files.note_missing_best(args, progress)
        self.stopwatch = logs.Stopwatch(progress)
        self.window = logs.LogWindow(progress["step"], self.stopwatch)
        # games that ended after the last log row and before the checkpoint go in the next row
        self.window.scores += progress.pop("window_scores", [])
        self.start_step, self.last_checkpoint = progress["step"], self.stopwatch.hours()
        self.plotted_step = None  # an evaluation draws the curve; a stop right after it need not again
        self.bar = tqdm(total=args.steps, initial=progress["step"], unit="step", dynamic_ncols=True,
                        mininterval=1.0 if sys.stderr.isatty() else 30.0, desc="training")
        # Ctrl-C and SIGTERM only note the stop: the loop ends at its step, with a last checkpoint
        self.stopping = []
        self.handlers = {s: signal.signal(s, lambda signum, frame: self.stopping.append(signum))
                         for s in (signal.SIGINT, signal.SIGTERM)}
        learner.stop_requested = lambda: bool(self.stopping)  # re-estimating Adam's moments stops too

    def step(self, epsilon, ended_scores, losses):
        args, progress, learner = self.args, self.progress, self.learner
        self.bar.update(args.num_envs)
        self.window.scores += ended_scores
        self.window.losses += losses
        if losses:
            progress["trained"] = {"step": progress["step"], "frames": progress["frames"],
                                   "hours": round(self.stopwatch.hours(), 4)}
        if crossed(progress["step"], args.num_envs, args.log_every):
            row = self.window.row(progress, epsilon, args)
            if row["score_mean"] != "":
                self.bar.set_postfix(score=row["score_mean"], refresh=False)
            logs.append(logs.train_log(args.out), logs.TRAIN_FIELDS, row)
        # while the buffer refills the network stays as it was: evaluated once, not again
        evaluation_due = crossed(progress["step"], args.num_envs, args.eval_every)
        if evaluation_due and learner.updates != progress["evaluated_updates"]:
            model_files.evaluate(learner, args, progress, self.stopwatch, self.device)
            self.plotted_step = progress["step"]
        if (self.stopwatch.hours() - self.last_checkpoint) * 60 > args.checkpoint_minutes:
            self.checkpoint()

    def hours(self):
        """The run's training hours so far, over all its starts."""
        return self.stopwatch.hours()

    def out_of_time(self):
        return self.args.hours is not None and self.hours() >= self.args.hours

    def checkpoint(self):
        self.stopwatch.bank()
        self.progress["updates"] = self.learner.updates  # the learner counts them; the checkpoint keeps them
        window_scores = [float(score) for score in self.window.scores]  # counted in "games", not yet logged
        checkpoint.save(self.args.out, self.args, dict(self.progress, window_scores=window_scores),
                        self.learner, self.rng)
        self.last_checkpoint = self.stopwatch.hours()

    def close(self):
        """The bar closed; a last checkpoint and the curve (unless an evaluation drew it at this
        step), if the run went on since it started. Returns whether it wrote them."""
        self.bar.close()
        if self.out_of_time():
            print(f"stopped at step {self.progress['step']}: the run has trained its {self.args.hours:g} hours "
                  "(--hours)", file=sys.stderr, flush=True)
        if self.progress["step"] > self.start_step:
            self.checkpoint()
            if self.plotted_step != self.progress["step"]:
                model_files.plot(self.args)
            return True
        return False

    def release_signals(self):
        """Ctrl-C and SIGTERM do again what they did before the loop (the last files are written)."""
        for s, handler in self.handlers.items():
            signal.signal(s, handler)

    def best_model(self):
        model = model_files.best_model(self.args.out, self.args.model_name)
        if not os.path.exists(model):  # a run too short to reach an evaluation still leaves a model
            model_files.evaluate(self.learner, self.args, self.progress, self.stopwatch, self.device)
        return model
