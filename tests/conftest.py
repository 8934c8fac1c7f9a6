import contextlib
import importlib
import io
import os
import shutil
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import bot_common

# pytest.ini runs the tests in one worker process per core (pytest-xdist's -n auto), up to four:
# past a few, the longest test decides the time, and each worker holds a torch of its own. Each
# worker keeps to its share of the cores, and so do the scripts it starts (their default --threads
# is the cores they may use): two workers of two threads each on two cores would spend their time
# waiting for each other's threads.
MOST_WORKERS = 4
threads = bot_common.cpu_cores()
if "PYTEST_XDIST_WORKER" in os.environ:
    workers, worker = int(os.environ["PYTEST_XDIST_WORKER_COUNT"]), int(os.environ["PYTEST_XDIST_WORKER"][2:])
    if hasattr(os, "sched_setaffinity"):  # Linux: this worker's own cores, which its scripts inherit
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, cores[worker % len(cores)::min(workers, len(cores))])
        threads = bot_common.cpu_cores()
    else:
        threads = max(1, threads // workers)
torch.set_num_threads(threads)


def pytest_xdist_auto_num_workers(config):
    return min(bot_common.cpu_cores(), MOST_WORKERS)


def run_script(script, *args, timeout=300, env=None):
    """Run one of the project's scripts as a user would; return the CompletedProcess."""
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def run_script_in_process(script, *args):
    """Call the script's main() in the test's own process, from the same directory as run_script,
    with its exit code and output caught as run_script returns them. For the calls that read
    options and files and then refuse, export or play a game: a new process would spend most of
    its time importing torch again. An exception main() does not turn into a one-line error fails
    the test."""
    argv = [str(arg) for arg in args]
    module = importlib.import_module(os.path.splitext(script)[0])
    stdout, stderr, code = io.StringIO(), io.StringIO(), 0
    saved_argv, sys.argv = sys.argv, [os.path.join(ROOT, script), *argv]  # argparse names the script from it
    threads = torch.get_num_threads()  # scripts set their own; the tests after this one keep pytest's
    try:
        with contextlib.chdir(ROOT), contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            module.main(argv)
    except SystemExit as exit:
        code = exit.code if isinstance(exit.code, int) else int(exit.code is not None)
    finally:
        sys.argv = saved_argv
        torch.set_num_threads(threads)
    return subprocess.CompletedProcess([script, *argv], code, stdout.getvalue(), stderr.getvalue())


@pytest.fixture
def run():
    return run_script


@pytest.fixture
def run_here():
    return run_script_in_process


# Small training runs: QR-DQN on the Nature torso and batches of 8 (the defaults' IQN on IMPALA's
# torso and batches of 64 would make updates most of a test's time),
# short evaluation games, a buffer of 4000 transitions, Adam's moments re-estimated from 10 batches
# on a resume (the default 1000 would be most of a resume's time)
CHEAP_NETWORK = ["--head", "qr", "--torso", "nature"]
TINY = ["--threads", 1, *CHEAP_NETWORK, "--steps", 3200, "--buffer-size", 4000, "--learning-starts", 800,
        "--num-envs", 4, "--batch-size", 8, "--eval-every", 1600, "--eval-games", 1, "--eval-max-steps", 100,
        "--log-every", 400, "--epsilon-steps", 2000, "--moment-updates", 10]


def tiny(**changes):
    """TINY with some options changed: tiny(steps=1600) gives --steps 1600."""
    args = [str(value) for value in TINY]
    for key, value in changes.items():
        flag = "--" + key.replace("_", "-")
        if flag in args:
            args[args.index(flag) + 1] = str(value)
        else:
            args += [flag, str(value)]
    return args


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One small QR-DQN run of 1600 steps (learning from step 800, evaluated at 1600), made once
    for the tests that read it; those that change it work on a copy (tiny_copy)."""
    out = tmp_path_factory.mktemp("shared") / "run"
    result = run_script_in_process("bot_6_train.py", "--out", out, *tiny(steps=1600))
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture
def tiny_copy(tiny_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(tiny_run, copy)
    return copy
