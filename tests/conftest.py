import contextlib
import importlib
import io
import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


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
