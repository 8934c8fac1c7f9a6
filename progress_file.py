"""Games in progress kept in a file, so that a long play of bot_6 goes on after a stop.

A hundred games of a strong network take hours (about 5 ms of a core per point scored), longer
than a machine may stay up. With --progress-file PATH, play() writes the state of its games to
PATH every few minutes and when it is stopped (Ctrl-C, or kill's SIGTERM): each emulator's state
with its random generator (ALE's cloneState), the action each emulator holds for its sticky
actions (which cloneState leaves out: `held_action`), the generator of each environment's frame
skips, the frames the network sees, the scores so far and the generator of the random actions.
The same command run again reads the file back and plays on; on the same machine with the same
--threads its games are those an unbroken run plays, bit for bit. A run that finishes removes
the file.

The file is safetensors (arrays and JSON text, nothing to unpickle), written atomically. It names
what fixes the games (the model files' SHA-256, the seed, the number of games, epsilon, ...), and a
command that differs in any of them is refused rather than given games it did not ask for.
"""

import contextlib
import hashlib
import json
import os
import random
import re
import signal
import sys
import tempfile
import time

import numpy as np

import bot_common

FORMAT = "bot6-games-in-progress-v2"  # v2: with the action each emulator holds (v1 files lack it)
OLDER_FORMATS = ("bot6-games-in-progress-v1",)
SAVE_MINUTES = 5.0  # minutes between writes of the file while the games go on
# play()'s bookkeeping; last_steps: per slot, [action, frames] of its game's last step (None: none yet)
GAMES = ("game_of", "scores", "steps", "game_frames", "next_game", "active", "frames", "last_steps")
PLAY_KEYS = GAMES + ("actions_rng", "frame_skip_rngs", "held_actions")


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

        where = f"--progress-file {self.path}"
        if not os.path.isfile(self.path):  # a folder, a device such as /dev/null: never a file to replace
            raise bot_common.UserError(f"{where} is not a file: give the path of a new file")
        try:
            with safe_open(self.path, framework="np") as f:
                metadata = f.metadata() or {}
                arrays = {key: f.get_tensor(key) for key in f.keys()}
        except (SafetensorError, OSError, ValueError) as error:
            raise bot_common.UserError(f"{where} is not a file of games in progress ({bot_common.why(error)}): "
                                       "give another --progress-file") from None
        if metadata.get("format") in OLDER_FORMATS:
            raise bot_common.UserError(f"{where} was written by an older bot_6, which did not keep what a resumed "
                                       "game needs to go on exactly: delete it to play the games from the start")
        if metadata.get("format") != FORMAT:
            raise bot_common.UserError(f"{where} is not a file of games in progress (no {FORMAT} in its "
                                       "metadata): give another --progress-file")
        start_anew = "delete it to play the games from the start, or give another --progress-file"
        try:
            identity = json.loads(metadata["identity"])
            self.finished = json.loads(metadata["finished"])
            self.earlier_seconds = float(metadata["seconds"])
            if "play" in metadata:
                self.in_progress = (json.loads(metadata["play"]), arrays)
                check_play(*self.in_progress)
        except (ValueError, KeyError, TypeError) as error:
            raise bot_common.UserError(f"{where} is damaged ({bot_common.why(error)}): {start_anew}") from None
        differ = sorted(key for key in identity.keys() | self.identity.keys()
                        if identity.get(key) != self.identity.get(key))
        if differ:
            raise bot_common.UserError(f"{where} holds the games of another command "
                                       f"(its {', '.join(differ)} differ): {start_anew}")
        check_writable(self.path)  # before the games, not at their first write minutes later

    def write(self, play=None, arrays=None):
        from safetensors.numpy import save_file

        metadata = {"format": FORMAT, "identity": json.dumps(self.identity), "finished": json.dumps(self.finished),
                    "seconds": repr(self.seconds())}
        if play is not None:
            metadata["play"] = json.dumps(play)
        from safetensors import SafetensorError

        try:
            bot_common.atomic_write(self.path, lambda tmp: save_file(arrays or {}, tmp, metadata=metadata))
        except (OSError, SafetensorError) as error:  # safetensors reports a full disk in its own error
            raise bot_common.UserError(f"--progress-file {self.path} could not be written "
                                       f"({bot_common.why(error)}); the file there before is kept") from None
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
        Stopped after it if a signal asked to stop. Returns False, writing nothing, at the rare
        step after which an emulator's held action cannot be known: play() tries again at the next."""
        # a slot whose games are all played never steps again: what its emulator holds does not matter
        held = [held_action(env, last_step) if slot in games["active"] else 0
                for slot, (env, last_step) in enumerate(zip(envs, games["last_steps"]))]
        if None in held:
            return False
        arrays = {"frames": stack.frames}
        for slot, env in enumerate(envs):
            state = env.unwrapped.ale.cloneState(include_rng=True)
            arrays[f"emulator.{slot}"] = np.frombuffer(state.serialize(), dtype=np.uint8)
        play = {"actions_rng": rng.bit_generator.state, "held_actions": held,
                "frame_skip_rngs": [env.unwrapped.np_random.bit_generator.state for env in envs], **games}
        self.write(play, arrays)
        if self.stopping:
            raise Stopped
        return True

    def restore(self, envs, stack):
        """Put the games the file stopped in back into play()'s environments and frame stack;
        return the generator of the random actions and the bookkeeping (a dict of GAMES)."""
        from ale_py import ALEState

        play, arrays = self.in_progress
        if len(play["frame_skip_rngs"]) != len(envs) or arrays["frames"].shape != stack.frames.shape:
            raise bot_common.UserError(f"--progress-file {self.path} holds {len(play['frame_skip_rngs'])} games "
                                       f"side by side, and this command plays {len(envs)}: it was written by "
                                       "another version of bot_6; delete it to play the games from the start")
        self.in_progress = None
        stack.frames[...] = arrays["frames"]
        for slot, env in enumerate(envs):
            hold_action(env, play["held_actions"][slot])  # before the state: restoring it leaves the held action
            try:
                env.unwrapped.ale.restoreState(ALEState(arrays[f"emulator.{slot}"].tobytes()))
                env.unwrapped.np_random.bit_generator.state = play["frame_skip_rngs"][slot]
            except (RuntimeError, SystemError, ValueError, TypeError) as error:
                raise bot_common.UserError(f"--progress-file {self.path}: game {slot}'s emulator state cannot be "
                                           f"restored ({bot_common.why(error)}); delete it to play the games "
                                           "from the start") from None
        rng = np.random.default_rng()
        rng.bit_generator.state = play["actions_rng"]
        return rng, {name: play[name] for name in GAMES}

    # --- around play() ---

    def model_played_out(self, scores, frames):
        self.finished.append({"scores": scores, "frames": frames})
        self.write()

    def remove(self):
        """The games are done and reported: the file goes (a failure to remove it is only said)."""
        try:
            if os.path.exists(self.path):
                os.remove(self.path)
        except OSError as error:
            print(f"note: --progress-file {self.path} could not be removed ({bot_common.why(error)}): "
                  "its games are all played; delete it by hand", file=sys.stderr)


def check_play(play, arrays):
    """Raise ValueError where a file's games in progress lack what restore() reads."""
    missing = [key for key in PLAY_KEYS if key not in play]
    missing += [key for key in ["frames"] + [f"emulator.{slot}" for slot in range(len(play.get("frame_skip_rngs", [])))]
                if key not in arrays]
    if missing:
        raise ValueError(f"it lacks {', '.join(missing)}")
    if len(play["held_actions"]) != len(play["frame_skip_rngs"]) or len(arrays["frames"]) != len(play["held_actions"]):
        raise ValueError("its games do not agree on how many play side by side")


def check_writable(path):
    """Raise UserError where the folder of an existing progress file cannot take a new version of
    it (a read-only folder): found now, not at the first write after minutes of games."""
    try:
        fd, probe = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".tmp-")
        os.close(fd)
        os.remove(probe)
    except OSError as error:
        raise bot_common.UserError(f"--progress-file {path} cannot be written again ({bot_common.why(error)}): "
                                   "copy it where it can, and give that path") from None


# --- the held action: what ALE's sticky actions repeat, and what cloneState leaves out ---------------

def generator_words(ale):
    """The state of the emulator's random generator (a std::mt19937): its 624 words, then its
    position in them. cloneState(include_rng=True) ends with them as text, before two numbers of
    four bytes (the paddles' range)."""
    parts = ale.cloneState(include_rng=True).serialize()[:-8].rsplit(b" ", 624)
    first = re.search(rb"\d{1,10}$", parts[0][-11:]) if len(parts) == 625 else None
    words = [first.group()] + parts[1:] if first else []
    if not words or not all(word.isdigit() for word in words) or int(words[-1]) > 624:
        raise bot_common.UserError("this ale-py's emulator state has no random generator where bot_6 reads it: "
                                   "--progress-file needs the ale-py of requirements.txt")
    return [int(word) for word in words]


def temper(word):
    """The Mersenne twister's output for one word of its state."""
    word ^= word >> 11
    word ^= (word << 7) & 0x9D2C5680
    word ^= (word << 15) & 0xEFC60000
    return word ^ (word >> 18)


def held_action(env, last_step):
    """The action an ALE emulator holds after its game's last step, [action, frames] (None: no step
    since the game's reset, which holds NOOP); None where it cannot be known.

    With sticky actions, each emulator frame first draws u from the emulator's generator (then a
    second draw for player two): u >= p (the repeat probability) takes the step's action, u < p
    repeats the action held. So after a step the held action is the step's own if any of its frames
    drew u >= p. The step's draws are the last 2 * frames outputs of the generator, tempered from
    its state words, unless it refilled its words during the step; then, and where every frame
    repeated (p^frames, about 3% of steps), the held action is not known."""
    if last_step is None:
        return 0  # reset_game holds NOOP
    action, frames = last_step
    ale = env.unwrapped.ale
    words = generator_words(ale)
    first = words[624] - 2 * frames  # the position of the step's first draw
    threshold = ale.getFloat("repeat_action_probability") * 2**32
    if first < 0:
        return None
    if any(temper(words[first + 2 * frame]) >= threshold for frame in range(frames)):
        return int(env.unwrapped._action_set[action].value)
    return None


def hold_action(env, held):
    """Make a fresh emulator hold `held` (an ALE action), as the one saved did: act() with it until
    a frame's draw takes it (the draws are known ahead from the generator's state). The frames this
    emulates are undone by the restore of the saved state that must follow."""
    from ale_py import Action

    ale = env.unwrapped.ale
    words = generator_words(ale)
    generator = random.Random()
    generator.setstate((3, tuple(words), None))
    threshold = ale.getFloat("repeat_action_probability") * 2**32
    while True:
        taken = generator.getrandbits(32) >= threshold
        generator.getrandbits(32)  # player two's draw
        ale.act(Action(held), 1.0)
        if taken:
            return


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
