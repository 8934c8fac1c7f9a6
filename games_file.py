"""Games in progress kept in a file, so that a long play of bot_6 goes on after a stop.

A hundred games of a strong network take hours (about 5 ms of a core per point scored), longer
than a machine may stay up. With --games-file PATH, play() writes its games to PATH every few
minutes and when it is stopped (Ctrl-C, or kill's SIGTERM); the same command run again goes on
from them, and a run that finishes removes the file.

What the file keeps is the actions. Each slot of side_by_side.Games has its environment seeded
once (seed + slot) and its later games follow on without a new seed, so the games are fixed by
the actions of their steps: at each step, one byte for each slot still playing (a game of 30,000
steps is 30 KB). The file holds those, the state of play()'s generator of random actions (numpy's
public bit_generator.state) and a digest of where the games stood (Games.fingerprint: their
screens, scores, steps and frames). To go on, play() makes its Games afresh and gives them the
recorded steps again, with no network (emulation alone, about ten times as fast as play): the
emulators with their sticky actions and frame skips, the frame stacks and the scores come back
as the unbroken run had them, the games that had ended are reported again in the order they
ended, and the games go on from the same step with the same random actions. Nothing private of
ale-py is read; a replay that does not come to the digest (an ale-py or gymnasium that emulates
otherwise) is refused rather than given other games. The steps replayed are the recorded ones on
any machine; those after them are the unbroken run's where the network chooses as it did (the
same machine and --threads).

The file is safetensors (arrays and JSON text, nothing to unpickle), written atomically. It names
what fixes the games (the model files' SHA-256, the seed, the number of games, epsilon, ...), and a
command that differs in any of them is refused rather than given games it did not ask for. The
files of older bot_6 (v1, v2: emulator states) are refused with a word to delete them.
"""

import array
import contextlib
import json
import os
import signal
import sys
import time

import numpy as np

import bot_common

FORMAT = "bot6-games-in-progress-v3"  # v3: the actions of the steps, played again on a resume
OLDER_FORMATS = ("bot6-games-in-progress-v1", "bot6-games-in-progress-v2")  # emulator states
SAVE_MINUTES = 5.0  # minutes between writes of the file while the games go on
PLAY_KEYS = ("rng", "fingerprint", "ended")  # the metadata of a model in progress, besides its actions
START_ANEW = "delete it to play the games from the start"


class Stopped(Exception):
    """Ctrl-C or SIGTERM arrived during play(), and the games were written to the file first."""


class GamesFile:
    """The games of one command: those of each model played out (`finished`) and, while a model
    plays, the steps of its games so far."""

    def __init__(self, path, identity):
        self.path, self.identity = path, identity
        # per model played out, in order: {"frames": n, "games": [...], "scores": [...]}, its games as they ended
        self.finished = []
        self.in_progress = None  # (metadata, actions) of the model the file stopped in
        self.earlier_seconds = 0.0  # the time the runs before this one played
        self.started = self.last_write = time.monotonic()
        self.stopping = []  # signals received
        self.games = self.rng = None  # the Games play() plays and its generator of random actions (follow)
        if os.path.exists(path):
            self.read()
        else:  # written at the first save; a path that cannot take it is refused now, not minutes later
            check_new(path)

    def read(self):
        from safetensors import SafetensorError, safe_open

        where = f"--games-file {self.path}"
        if not os.path.isfile(self.path):  # a folder, a device such as /dev/null: never a file to replace
            raise bot_common.UserError(f"{where} is not a file: give the path of a new file")
        try:
            with safe_open(self.path, framework="np") as f:
                metadata = f.metadata() or {}
                arrays = {key: f.get_tensor(key) for key in f.keys()}
        except (SafetensorError, OSError, ValueError) as error:
            raise bot_common.UserError(f"{where} is not a file of games in progress ({bot_common.why(error)}): "
                                       "give another --games-file") from None
        if metadata.get("format") in OLDER_FORMATS:
            raise bot_common.UserError(f"{where} was written by an older bot_6 ({metadata['format']}), whose files "
                                       f"this one does not read: {START_ANEW}")
        if metadata.get("format") != FORMAT:
            raise bot_common.UserError(f"{where} is not a file of games in progress (no {FORMAT} in its "
                                       "metadata): give another --games-file")
        start_anew = f"{START_ANEW}, or give another --games-file"
        try:
            identity = json.loads(metadata["identity"])
            self.finished = [{"frames": int(done["frames"]), **ended_games(arrays, f"finished.{index}.")}
                             for index, done in enumerate(json.loads(metadata["finished"]))]
            self.earlier_seconds = float(metadata["seconds"])
            if "play" in metadata:
                self.in_progress = (json.loads(metadata["play"]), arrays.get("actions"))
                check_play(*self.in_progress)
        except (ValueError, KeyError, TypeError) as error:
            raise bot_common.UserError(f"{where} is damaged ({bot_common.why(error)}): {start_anew}") from None
        differ = sorted(key for key in identity.keys() | self.identity.keys()
                        if identity.get(key) != self.identity.get(key))
        if differ:
            raise bot_common.UserError(f"{where} holds the games of another command "
                                       f"(its {', '.join(differ)} differ): {start_anew}")
        check_writable(self.path, "cannot be written again", "copy it where it can, and give that path")

    def write(self, play=None, arrays=None):
        from safetensors import SafetensorError
        from safetensors.numpy import save_file

        metadata = {"format": FORMAT, "identity": json.dumps(self.identity), "seconds": repr(self.seconds()),
                    "finished": json.dumps([{"frames": done["frames"]} for done in self.finished])}
        tensors = dict(arrays or {})
        for index, done in enumerate(self.finished):
            tensors[f"finished.{index}.games"] = np.asarray(done["games"], dtype=np.int64)
            tensors[f"finished.{index}.scores"] = np.asarray(done["scores"], dtype=np.float64)
        if play is not None:
            metadata["play"] = json.dumps(play)
        kept = "the file there before is kept" if os.path.exists(self.path) else "the games so far are not kept"
        try:
            bot_common.atomic_write(self.path, lambda tmp: save_file(tensors, tmp, metadata=metadata))
        except (OSError, SafetensorError) as error:  # safetensors reports a full disk in its own error
            raise bot_common.UserError(f"--games-file {self.path} could not be written "
                                       f"({bot_common.why(error)}); {kept}") from None
        self.last_write = time.monotonic()

    def seconds(self):
        """Seconds of play in all, the runs before this one included (not the replays of a resume)."""
        return self.earlier_seconds + time.monotonic() - self.started

    def ended_scores(self, index):
        """The scores of the index-th model's ended games that play() does not report, in the order
        they ended: all those of a model played out; none of a model in progress, whose games play()
        reports again (on_game_end) as its replay ends them."""
        return self.finished[index]["scores"].tolist() if index < len(self.finished) else []

    def going_on_line(self):
        """What the file holds, for stderr, or None where it held nothing yet."""
        if not self.finished and self.in_progress is None:
            return None
        ended = self.in_progress[0]["ended"] if self.in_progress is not None else 0
        held = (f"{len(self.finished)} model(s) played out, {ended} game(s) of the next ended" if self.finished
                else f"{ended} game(s) ended")
        return f"going on from {self.path}: {held} ({self.earlier_seconds:.0f} s of play before)"

    # --- inside play() ---

    def follow(self, games, rng, on_game_end=None, on_frames=None):
        """Keep, from now on, the actions of the steps of `games` (fresh side_by_side.Games) and `rng`
        (play()'s generator of random actions) for save(). Where the file stopped in this model's
        games, first play its steps again and put rng back as it stood: the games go on from there.
        on_frames hears the frames replayed as they go; on_game_end the games that had ended, in the
        order they ended, once the replay has come to the games the file kept."""
        self.games, self.rng = games, rng
        games.log = bytearray()
        if self.in_progress is None:
            return
        (play, actions), self.in_progress = self.in_progress, None
        replay_started, ended_frames = time.monotonic(), array.array("q")
        try:
            whole = games.replay(actions, lambda game, score, frames: ended_frames.append(frames), on_frames,
                                 stop=lambda: bool(self.stopping))
        except ValueError as error:
            raise self.damaged(bot_common.why(error)) from None
        if not whole:  # stopped: the file stands as it was, with nothing new to keep
            raise Stopped
        if games.fingerprint() != play["fingerprint"]:
            raise bot_common.UserError(f"--games-file {self.path}: its steps played again did not come to the games "
                                       f"it kept (written with another ale-py or gymnasium?): {START_ANEW}")
        try:
            rng.bit_generator.state = play["rng"]
        except (ValueError, TypeError, KeyError) as error:
            raise self.damaged(bot_common.why(error)) from None
        for game, score, frames in zip(games.ended_games, games.ended_scores, ended_frames):
            if on_game_end:
                on_game_end(game, score, frames)
        self.started += time.monotonic() - replay_started  # seconds() counts the time of play
        self.last_write = time.monotonic()  # the file holds the games as they stand now

    def damaged(self, why):
        return bot_common.UserError(f"--games-file {self.path} is damaged ({why}): {START_ANEW}")

    def due(self):
        """Whether play() should write its games now: every SAVE_MINUTES, and at once when stopped."""
        return bool(self.stopping) or time.monotonic() - self.last_write >= SAVE_MINUTES * 60

    def save(self):
        """Write the games play() follows as they stand: the actions of their steps, the state of its
        random actions and the digest of where they stand; raise Stopped after it if a signal asked."""
        games = self.games
        play = {"rng": self.rng.bit_generator.state, "fingerprint": games.fingerprint(),
                "ended": len(games.ended_games)}
        self.write(play, {"actions": np.frombuffer(bytes(games.log), dtype=np.uint8)})
        if self.stopping:
            raise Stopped

    # --- around play() ---

    def model_played_out(self, scores, frames):
        """A model's games are all played (scores in game order): kept, with the order they ended in."""
        if self.games is not None:
            games, ended = np.array(self.games.ended_games), np.array(self.games.ended_scores)
        else:  # not followed by play(): the order they ended in is not known
            games, ended = np.arange(len(scores)), np.asarray(scores, dtype=np.float64)
        self.finished.append({"frames": int(frames), "games": games, "scores": ended})
        self.games = self.rng = None
        self.write()

    def remove(self):
        """The games are done and reported: the file goes (a failure to remove it is only said)."""
        try:
            if os.path.exists(self.path):
                os.remove(self.path)
        except OSError as error:
            print(f"note: --games-file {self.path} could not be removed ({bot_common.why(error)}): "
                  "its games are all played; delete it by hand", file=sys.stderr)


def ended_games(arrays, prefix):
    """The games a file holds as ended (prefix "finished.N."): their numbers and scores, as they ended."""
    missing = [prefix + name for name in ("games", "scores") if prefix + name not in arrays]
    if missing:
        raise ValueError(f"it lacks {', '.join(missing)}")
    games, scores = arrays[prefix + "games"], arrays[prefix + "scores"]
    if games.ndim != 1 or games.shape != scores.shape:
        raise ValueError(f"its {prefix}games and {prefix}scores do not agree")
    return {"games": games, "scores": scores}


def check_play(play, actions):
    """Raise ValueError where a file's model in progress lacks what follow() reads."""
    missing = [key for key in PLAY_KEYS if key not in play] + (["actions"] if actions is None else [])
    if missing:
        raise ValueError(f"it lacks {', '.join(missing)}")
    if actions.dtype != np.uint8 or actions.ndim != 1:
        raise ValueError(f"its actions are {actions.dtype} of {actions.ndim} dimensions, not bytes")


def check_new(path):
    """Raise UserError where `path` cannot take a new games file: no file named, a folder
    missing (as --record, it is not made), or one that cannot be written."""
    if not os.path.basename(path):
        raise bot_common.UserError(f"--games-file {path!r} names no file: give the path of a file")
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise bot_common.UserError(f"--games-file {path}: {folder} is a file, not a folder")
    problem = bot_common.output_problem(path)  # it makes a file there and removes it: a read-only folder fails
    if problem:
        raise bot_common.UserError(f"--games-file {path}{problem}")


def check_writable(path, cannot, advice):
    """Raise UserError where the folder of path cannot take a new file (a read-only folder): found
    now, not at the first write after minutes of games."""
    try:
        bot_common.check_room(path)
    except OSError as error:
        raise bot_common.UserError(f"--games-file {path} {cannot} ({bot_common.why(error)}): {advice}") from None


def play_once(kept_games, index, play):
    """The scores (in game order) and frames of the index-th model of a command: play() them, or
    read them from the games file if an earlier run played them out. kept_games may be None."""
    if kept_games is None:
        return play()
    if index < len(kept_games.finished):
        done = kept_games.finished[index]
        return done["scores"][np.argsort(done["games"], kind="stable")].tolist(), done["frames"]
    if kept_games.stopping:  # the stop came between two models: the next is not begun
        raise Stopped
    scores, frames = play()
    kept_games.model_played_out(scores, frames)
    return scores, frames


@contextlib.contextmanager
def stops_caught(kept_games):
    """While a command plays with a games file, Ctrl-C and SIGTERM only note the stop: play()
    writes its games and raises Stopped. Without a file (kept_games None) they do what they did."""
    if kept_games is None:
        yield
        return
    handlers = {s: signal.signal(s, lambda signum, frame: kept_games.stopping.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)


def open_games_file(path, identity):
    """A GamesFile for path (read back if it exists), or None where no path is given."""
    return None if path is None else GamesFile(path, identity)
