"""What every bot shares: seeding, the tutorial's report lines, common options, exact FrozenLake evaluation."""

# Only quick modules at the top: bot_6_dqn.py and bot_6_compare.py import this one first, then make
# a Ctrl-C while the heavy ones load end in one line (stop_quietly_while_loading); numpy (0.15 s or
# more) is imported by the functions that use it.
import argparse
import errno
import hashlib
import os
import random
import re
import signal
import sys
import tempfile

FROZEN_LAKE_IDS = {"4x4": "FrozenLake-v1", "8x8": "FrozenLake8x8-v1"}  # 100 and 200 steps per episode

class UserError(Exception):
    """Bad input from the user: reported as one line on stderr, with a non-zero exit."""


REPORT = "100-ep Average: %.2f . Best 100-ep Average: %.2f . Average: %.2f (Episode %d)"


# --- seeding ---------------------------------------------------------------------------------

def seed_everything(seed):
    """Seed Python's `random`, numpy's global generator and torch; return a numpy Generator.

    torch is seeded when the script uses it: the tabular bots do not pay for importing it.
    """
    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)
    return np.random.default_rng(seed)


def seed_env(env, seed):
    """Seed an environment the gymnasium way: one reset(seed=...) and its action space."""
    env.action_space.seed(seed)
    return env.reset(seed=seed)


# --- files ----------------------------------------------------------------------------------

def atomic_write(path, write, before_replace=None):
    """Call write(tmp_path), then rename over `path`: readers never see a half-written file.
    before_replace(): called once the new file is whole, just before it takes the name."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=os.path.basename(path))
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    try:
        write(tmp)
        # mkstemp's 0600 would make shared model files unreadable (and some writers create anew)
        os.chmod(tmp, 0o666 & ~umask)
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def why(error):
    """An exception in a few words, for a one-line error: the OS's reason where there is one."""
    text = str(getattr(error, "strerror", None) or (str(error).splitlines() or [type(error).__name__])[0])
    quoted = re.search(r'message: "([^"]+)"', text)  # safetensors wraps the OS's reason in its own words
    text = quoted.group(1) if quoted else text
    return text if len(text) <= 100 else text[:100].rsplit(" ", 1)[0] + " ..."  # a long one cut between words


def check_room(path, size=0):
    """Raise OSError unless the folder of `path` takes a new file of `size` bytes beside it: one is
    made there, written, synced and removed. The one test that tells true: os.access passes root in a
    read-only folder (and a read-only mount fails it only for some), and says nothing of a full disk."""
    fd, probe = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=".tmp-")
    try:
        left = b" " * size
        while left:
            left = left[os.write(fd, left):]
        try:
            os.fsync(fd)  # where space is found only as the data goes to disk (NFS, some FUSE)
        except OSError as error:
            if error.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):  # a folder that cannot sync
                raise
    finally:
        os.close(fd)
        os.remove(probe)


def output_problem(path, size=0):
    """Why `path` cannot take an output file (a folder; a folder missing, not writable or without
    room for `size` bytes), or None."""
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        return " is a folder: give a file name in it"
    if not os.path.isdir(folder):
        return f": the folder {folder} does not exist; create it first"
    try:
        check_room(path, size)
    except OSError as error:
        return f": the folder {folder} cannot be written to ({why(error)})"
    return None


def check_output(path, option):
    """Refuse, before any work, an output file that `path` cannot take (output_problem)."""
    problem = output_problem(path)
    if problem:
        raise UserError(f"{option} {path}{problem}")


def write_figure(fig, png):
    """Save a matplotlib figure as a PNG file atomically, and close it; UserError where the disk refuses."""
    import matplotlib.pyplot as plt

    try:
        atomic_write(png, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    except OSError as error:
        raise UserError(f"{png} could not be written ({why(error)})") from None
    finally:
        plt.close(fig)


def atomic_write_text(path, text):
    """Write `text` to `path` atomically (atomic_write)."""
    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(path, write)


def file_digest(path):
    """The SHA-256 of a file, in hex: which network a file holds, whatever its name now."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# --- the tutorial's reports ----------------------------------------------------------------

def report_line(rewards, episode):
    """The tutorial's training report for the episode rewards so far (any number >= 1).

    100-ep Average: mean of the last 100 episodes (of all of them while there are fewer);
    Best 100-ep Average: the best mean over any 100 consecutive episodes, the last window
    included (the single window of all episodes while there are fewer than 100);
    Average: mean of all episodes.
    """
    import numpy as np

    rewards = np.asarray(rewards, dtype=float)
    window = min(100, len(rewards))
    sums = np.convolve(rewards, np.ones(window), mode="valid")
    return REPORT % (rewards[-window:].mean(), sums.max() / window, rewards.mean(), episode)


def print_report(rewards, episode):
    print(report_line(rewards, episode), flush=True)


def end_episode(rewards, episode_reward, episode, report_every, on_episode, q_table):
    """What a FrozenLake learner does after each episode: record it, report every
    `report_every` episodes (0: never), and call on_episode(episode, q_table) if given."""
    rewards.append(episode_reward)
    if report_every and episode % report_every == 0:
        print_report(rewards, episode)
    if on_episode:
        on_episode(episode, q_table)


def print_game_rewards(rewards):
    """The Atari bots' closing line, after one `Reward: N` line per game."""
    print("Average reward: %.2f" % (sum(rewards) / len(rewards)))


# --- FrozenLake: environments and exact evaluation --------------------------------------------

def make_frozen_lake(map_name="4x4", slippery=True):
    """FrozenLake-v1 (4x4, 100 steps) or FrozenLake8x8-v1 (8x8, 200 steps)."""
    return make_env(FROZEN_LAKE_IDS[map_name], is_slippery=slippery)


def _success_within_limit(env, choose):
    """P(reaching the goal from the start within the step limit), by backward induction.

    success_k(s) = sum over (p, s', r, terminated) in P[s][a] of p * (1 if r > 0 else
    (0 if terminated else success_{k-1}(s'))), with a = choose(s, success_{k-1}), success_0 = 0.
    """
    import numpy as np

    model = env.unwrapped.P
    n_states = env.observation_space.n
    n_actions = env.action_space.n
    # transition[s, a, s'] probability and goal[s, a] probability of stepping onto the goal
    transition = np.zeros((n_states, n_actions, n_states))
    goal = np.zeros((n_states, n_actions))
    for s in range(n_states):
        for a in range(n_actions):
            for p, s2, r, terminated in model[s][a]:
                if r > 0:
                    goal[s, a] += p
                elif not terminated:
                    transition[s, a, s2] += p
    success = np.zeros(n_states)
    for _ in range(env.spec.max_episode_steps):
        success = choose(goal + transition @ success)
    start = np.flatnonzero(env.unwrapped.initial_state_distrib)
    return float(env.unwrapped.initial_state_distrib[start] @ success[start])


def greedy_success(env, q_table):
    """Exact probability that the greedy policy argmax_a Q[s, a] reaches the goal in time."""
    import numpy as np

    policy = np.argmax(np.asarray(q_table), axis=1)
    rows = np.arange(len(policy))
    return _success_within_limit(env, lambda values: values[rows, policy])


def optimal_success(env):
    """The best any policy can do within the step limit (finite-horizon value iteration)."""
    return _success_within_limit(env, lambda values: values.max(axis=1))


def print_greedy_success(env, q_table):
    print("Greedy policy success: %.3f (optimal: %.3f)" % (greedy_success(env, q_table), optimal_success(env)))


def frozen_lake_parser(description, episodes, discount_factor, learning_rate, learning_rate_type=None):
    """The FrozenLake bots' options: --episodes, --seed, --map, --no-slippery, --report-every,
    --discount-factor and --learning-rate (each bot adds its own others)."""
    parser = make_parser(description, episodes)
    parser.add_argument("--map", choices=sorted(FROZEN_LAKE_IDS), default="4x4",
                        help="lake size; 8x8 episodes last up to 200 steps, 4x4 up to 100 (default 4x4)")
    parser.add_argument("--no-slippery", dest="slippery", action="store_false",
                        help="make moves deterministic (the ice is slippery by default)")
    parser.add_argument("--report-every", type=positive_int, default=500,
                        help="episodes between report lines (default 500)")
    parser.add_argument("--discount-factor", type=probability, default=discount_factor,
                        help="discount factor (default %(default)s)")
    parser.add_argument("--learning-rate", type=learning_rate_type or probability, default=learning_rate,
                        help="learning rate (default %(default)s)")
    return parser


def run_frozen_lake_bot(args, train, **hyperparameters):
    """Seed, train on the lake that args choose, print the final report and the exact greedy success."""
    rng = seed_everything(args.seed)
    env = make_frozen_lake(args.map, args.slippery)
    seed_env(env, args.seed)
    rewards, q_table = train(env, args.episodes, args.discount_factor, args.learning_rate, rng=rng,
                             report_every=args.report_every, **hyperparameters)
    print_report(rewards, -1)
    print_greedy_success(env, q_table)
    return rewards, q_table


# --- command-line options --------------------------------------------------------------------

def cpu_cores():
    """The cores this process may run on: fewer than the machine's under taskset or a container's
    cpuset, where a thread per core of the machine would only wait for its turn."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _number(convert, kind, accept, requirement):
    """An argparse type: text -> convert(text), which must satisfy accept(value)."""

    def parse(text):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not accept(value):
            raise argparse.ArgumentTypeError(f"{requirement}, got {text}")
        return value

    return parse


positive_int = _number(int, "a whole number", lambda v: v >= 1, "must be at least 1")
at_least_two_int = _number(int, "a whole number", lambda v: v >= 2, "must be at least 2")
non_negative_int = _number(int, "a whole number", lambda v: v >= 0, "must be 0 or more")
seed_int = _number(int, "a whole number", lambda v: 0 <= v < 2**31, "must be between 0 and 2**31-1")
positive_float = _number(float, "a number", lambda v: 0 < v < float("inf"), "must be a positive number")
non_negative_float = _number(float, "a number", lambda v: 0 <= v < float("inf"), "must be 0 or more")
probability = _number(float, "a number", lambda v: 0.0 <= v <= 1.0, "must be between 0 and 1")


def make_parser(description, episodes, seed=0):
    """A parser with the options every bot has: --episodes and --seed."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--episodes", type=positive_int, default=episodes,
                        help=f"number of episodes (games) to play (default {episodes})")
    parser.add_argument("--seed", type=seed_int, default=seed,
                        help=f"seed for random, numpy, torch and the environment (default {seed})")
    return parser


def quit_quietly_when_output_closes():
    """Let a script whose output is piped into `head` (or any reader that stops early) end
    silently, as other command-line tools do, instead of with a BrokenPipeError traceback; and one
    whose output cannot be written (redirected to a full disk) end in one line (OutputGuard)."""
    if hasattr(signal, "SIGPIPE"):  # not on Windows, where there is no such signal
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if not isinstance(sys.stdout, OutputGuard) and sys.stdout is not None:
        sys.stdout = OutputGuard(sys.stdout)


class OutputGuard:
    """sys.stdout, each line written through at once: where it cannot be (a full disk, an I/O error),
    the script ends with one line on stderr and exit 1, at the print that failed, instead of a
    traceback there or at the exit's flush. What was not written goes to the null device."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text):
        try:
            written = self.stream.write(text)
            self.stream.flush()
            return written
        except OSError as error:
            self.failed(error)

    def flush(self):
        try:
            self.stream.flush()
        except OSError as error:
            self.failed(error)

    def failed(self, error):
        try:  # the buffer still holds what failed: the exit's flush would fail on it again
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self.stream.fileno())
            os.close(null)
        except (OSError, ValueError, AttributeError):
            pass
        if isinstance(error, BrokenPipeError) or getattr(error, "errno", None) == errno.EPIPE:
            raise SystemExit(1)  # the reader stopped: nothing to say (where SIGPIPE does not end the script)
        fail(f"the output could not be written ({why(error)})")

    def __getattr__(self, name):  # fileno, isatty, encoding, ...: the stream's
        return getattr(self.stream, name)


def stop_quietly_while_loading():
    """Until a script's main() begins, end a Ctrl-C in one line (exit 130), not in a traceback from
    whatever library was loading (torch takes a second or two); main() gives Ctrl-C back to Python."""
    def stop(signum, frame):
        print("error: interrupted while loading, before anything began", file=sys.stderr)
        raise SystemExit(130)

    signal.signal(signal.SIGINT, stop)


def fail(message, code=1):
    """Print a one-line error on stderr and exit non-zero."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


def register_atari():
    """Make ale-py's games (SpaceInvaders-v0 among them) known to gymnasium."""
    import gymnasium as gym

    try:
        import ale_py
    except ImportError:
        return
    gym.register_envs(ale_py)


def check_env_id(env_id):
    """Raise UserError with a one-line message when gymnasium (with ale-py's games) lacks env_id."""
    import gymnasium as gym

    register_atari()
    if env_id not in gym.registry:
        raise UserError(f"unknown environment {env_id!r}: see gymnasium.registry for the ids on this install")


def make_env(env_id, **kwargs):
    """gym.make for the tutorial's environments, quiet about v0 being old: it is the tutorial's."""
    import warnings

    import gymnasium as gym

    check_env_id(env_id)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        return gym.make(env_id, **kwargs)
