"""Games in progress kept in a file, so that a long play of bot_6 goes on after a stop.

A hundred games of a strong network take hours (about 5 ms of a core per point scored), longer
than a machine may stay up. With --progress-file PATH, play() writes the state of its games to
PATH every few minutes and when it is stopped (Ctrl-C, or kill's SIGTERM): each emulator's state
with its random generator (ALE's cloneState), the generator of each environment's frame skips,
the frames the network sees, the scores so far and the generator of the random actions. The same
command run again reads the file back and plays on; on the same machine with the same --threads
its games are those an unbroken run plays, bit for bit. A run that finishes removes the file.

The file is safetensors (arrays and JSON text, nothing to unpickle), written atomically. It names
what fixes the games (the model files' SHA-256, the seed, the number of games, epsilon, ...), and a
command that differs in any of them is refused rather than given games it did not ask for.
"""

import contextlib
import hashlib
import json
import os
import signal
import time

import numpy as np

import bot_common

FORMAT = "bot6-games-in-progress-v1"
SAVE_MINUTES = 5.0  # minutes between writes of the file while the games go on
GAMES = ("game_of", "scores", "steps", "game_frames", "next_game", "active", "frames")  # play()'s bookkeeping


class Stopped(Exception):
    """Ctrl-C or SIGTERM arrived during play(), and the games were written to the file first."""


def file_digest(path):
    """The SHA-256 of a file, in hex: the model a file was written for, whatever its name now."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class ProgressFile:
    """The games of one command: those of each model played out (`finished`) and, while a model
    plays, its games in progress."""

    def __init__(self, path, identity):
        self.path, self.identity = path, identity
        self.finished = []  # per model played out, in order: {"scores": [...], "frames": n}
        self.in_progress = None  # (bookkeeping, arrays) of the play the file stopped in
        self.earlier_seconds = 0.0  # the time the runs before this one played
        self.started = self.last_write = time.monotonic()
        self.stopping = []  # signals received
        if os.path.exists(path):
            self.read()
        else:  # a path that cannot be written is refused now, not after the first minutes of games
            self.write()

    def read(self):
        from safetensors import SafetensorError, safe_open

        start_anew = "delete it to play the games from the start, or give another --progress-file"
        try:
            with safe_open(self.path, framework="np") as f:
                metadata = f.metadata() or {}
                arrays = {key: f.get_tensor(key) for key in f.keys()}
            if metadata.get("format") != FORMAT:
                raise ValueError("not a file of games in progress")
            identity = json.loads(metadata["identity"])
            self.finished = json.loads(metadata["finished"])
            self.earlier_seconds = float(metadata["seconds"])
            if "play" in metadata:
                self.in_progress = (json.loads(metadata["play"]), arrays)
        except (SafetensorError, OSError, ValueError, KeyError, TypeError) as error:
            raise bot_common.UserError(f"--progress-file {self.path} cannot be read ({bot_common.why(error)}): "
                                       f"{start_anew}") from None
        differ = sorted(key for key in identity.keys() | self.identity.keys()
                        if identity.get(key) != self.identity.get(key))
        if differ:
            raise bot_common.UserError(f"--progress-file {self.path} holds the games of another command "
                                       f"(its {', '.join(differ)} differ): {start_anew}")

    def write(self, play=None, arrays=None):
        from safetensors.numpy import save_file

        metadata = {"format": FORMAT, "identity": json.dumps(self.identity), "finished": json.dumps(self.finished),
                    "seconds": repr(self.seconds())}
        if play is not None:
            metadata["play"] = json.dumps(play)
        try:
            bot_common.atomic_write(self.path, lambda tmp: save_file(arrays or {}, tmp, metadata=metadata))
        except OSError as error:
            raise bot_common.UserError(f"--progress-file {self.path} could not be written "
                                       f"({bot_common.why(error)})") from None
        self.last_write = time.monotonic()

    def seconds(self):
        """Seconds of play in all, the runs before this one included."""
        return self.earlier_seconds + time.monotonic() - self.started

    def ended_scores(self, index):
        """The scores, in game order, of the games of the index-th model that had ended."""
        if index < len(self.finished):
            return self.finished[index]["scores"]
        if index > len(self.finished) or self.in_progress is None:
            return []
        kept = self.in_progress[0]
        going_on = {kept["game_of"][slot] for slot in kept["active"]}
        return [kept["scores"][game] for game in range(kept["next_game"]) if game not in going_on]

    def going_on_line(self):
        """What the file holds, for stderr, or None where it held nothing yet."""
        if not self.finished and self.in_progress is None:
            return None
        ended = len(self.ended_scores(len(self.finished)))
        held = (f"{len(self.finished)} model(s) played out, {ended} game(s) of the next ended" if self.finished
                else f"{ended} game(s) ended")
        return f"going on from {self.path}: {held} ({self.earlier_seconds:.0f} s of play before)"

    # --- inside play() ---

    def due(self):
        """Whether play() should write its games now: every SAVE_MINUTES, and at once when stopped."""
        return bool(self.stopping) or time.monotonic() - self.last_write >= SAVE_MINUTES * 60

    def save(self, envs, stack, rng, games):
        """Write the games in progress (games: play()'s bookkeeping, the names of GAMES); raise
        Stopped after it if a signal asked to stop."""
        arrays = {"frames": stack.frames}
        for slot, env in enumerate(envs):
            state = env.unwrapped.ale.cloneState(include_rng=True)
            arrays[f"emulator.{slot}"] = np.frombuffer(state.serialize(), dtype=np.uint8)
        play = {"actions_rng": rng.bit_generator.state,
                "frame_skip_rngs": [env.unwrapped.np_random.bit_generator.state for env in envs], **games}
        self.write(play, arrays)
        if self.stopping:
            raise Stopped

    def restore(self, envs, stack):
        """Put the games the file stopped in back into play()'s environments and frame stack;
        return the generator of the random actions and the bookkeeping (a dict of GAMES)."""
        from ale_py import ALEState

        play, arrays = self.in_progress
        self.in_progress = None
        stack.frames[...] = arrays["frames"]
        for slot, env in enumerate(envs):
            env.unwrapped.ale.restoreState(ALEState(arrays[f"emulator.{slot}"].tobytes()))
            env.unwrapped.np_random.bit_generator.state = play["frame_skip_rngs"][slot]
        rng = np.random.default_rng()
        rng.bit_generator.state = play["actions_rng"]
        return rng, {name: play[name] for name in GAMES}

    # --- around play() ---

    def model_played_out(self, scores, frames):
        self.finished.append({"scores": scores, "frames": frames})
        self.write()

    def remove(self):
        if os.path.exists(self.path):
            os.remove(self.path)


def play_once(progress, index, play):
    """The scores and frames of the index-th model of a command: play() them, or read them from
    the progress file if an earlier run played them out. progress may be None (no file)."""
    if progress is None:
        return play()
    if index < len(progress.finished):
        done = progress.finished[index]
        return done["scores"], done["frames"]
    if progress.stopping:  # the stop came between two models: the next is not begun
        raise Stopped
    scores, frames = play()
    progress.model_played_out(scores, frames)
    return scores, frames


@contextlib.contextmanager
def stops_caught(progress):
    """While a command plays with a progress file, Ctrl-C and SIGTERM only note the stop: play()
    writes its games and raises Stopped. Without a file (progress None) they do what they did."""
    if progress is None:
        yield
        return
    handlers = {s: signal.signal(s, lambda signum, frame: progress.stopping.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)


def open_progress(path, identity):
    """A ProgressFile for path (read back if it exists), or None where no path is given."""
    return None if path is None else ProgressFile(path, identity)
