"""What a run cannot honour is refused in one line, with a non-zero exit, before any long work,
and loses nothing: options fixed by the run, unwritable places, damaged logs, a buffer too large."""

import pytest

import bot_6_train
from training import checkpoint


def last_line(result):
    assert "Traceback" not in result.stderr
    return result.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("option,value,has", [("--head", "iqn", "qr"), ("--torso", "impala", "nature"),
                                              ("--num-envs", 2, 4), ("--buffer-size", 10000, 4000),
                                              ("--gamma", 0.9, 0.99)])
def test_resume_refuses_to_change_what_the_run_fixed(run_here, tiny_run, option, value, has):
    written = (tiny_run / checkpoint.NAME).read_bytes()
    refused = run_here("bot_6_train.py", "--out", tiny_run, "--resume", "--steps", 2000, option, value)
    assert refused.returncode == 1
    line = last_line(refused)
    assert line == (f"error: --resume: {option} {value} cannot change the run in {tiny_run}, which has {option} "
                    f"{has} from its start; leave it out, or start a new run in another --out")
    assert (tiny_run / checkpoint.NAME).read_bytes() == written


def test_resume_takes_a_fixed_option_given_with_the_run_s_own_value(run_here, tiny_copy):
    resumed = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2000, "--num-envs", 4,
                       "--head", "qr")
    assert resumed.returncode == 0, resumed.stderr
    assert checkpoint.read(str(tiny_copy / checkpoint.NAME))["progress"]["step"] == 2000


def test_out_that_cannot_be_a_folder_is_refused(run_here, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    for out, message in ((afile, f"--out {afile} is a file, not a folder"),
                         (afile / "run", f"--out {afile / 'run'}: cannot write there (Not a directory)")):
        refused = run_here("bot_6_train.py", "--out", out, "--steps", 800)
        assert refused.returncode == 1 and message in last_line(refused)
    assert afile.read_text() == "not a folder"


def test_a_full_disk_is_one_line(run_here, tmp_path, monkeypatch):
    import safetensors
    import safetensors.torch

    def full(*args, **kwargs):
        raise safetensors.SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull, "
                                          "message: \"No space left on device\" })")

    monkeypatch.setattr(safetensors.torch, "save_file", full)
    out = tmp_path / "run"
    result = run_here("bot_6_train.py", "--out", out, "--steps", 800, "--buffer-size", 4000, "--learning-starts",
                      400, "--num-envs", 4, "--batch-size", 8, "--eval-every", 400, "--eval-games", 1,
                      "--eval-max-steps", 20, "--threads", 1)
    assert result.returncode == 1
    line = last_line(result)
    assert "could not be written" in line and "No space left on device" in line


def test_ctrl_c_before_training_began_says_nothing_was_saved(run_here, tmp_path, monkeypatch):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint, "begin", interrupted)
    result = run_here("bot_6_train.py", "--out", tmp_path / "run", "--steps", 800)
    assert result.returncode == 130
    assert last_line(result) == "error: interrupted before training began: nothing was saved"
    assert not (tmp_path / "run" / checkpoint.NAME).exists()


@pytest.mark.parametrize("garbage", [b"7340000,abc,\n", b"\xff\xfe\x00garbage\n"])
def test_a_damaged_log_row_is_named_and_left_as_it_is(run_here, tiny_copy, garbage):
    log = tiny_copy / "train_log.csv"
    lines = log.read_bytes().splitlines(keepends=True)
    damaged = b"".join(lines[:3] + [b"x" + garbage] + lines[3:])
    log.write_bytes(damaged)
    refused = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2000)
    assert refused.returncode == 1
    line = last_line(refused)
    assert str(log) in line and ("line 4: not a log row" in line or "cannot be read as a log" in line)
    assert log.read_bytes() == damaged


def test_a_buffer_larger_than_memory_is_refused_at_the_start(run_here, tmp_path):
    refused = run_here("bot_6_train.py", "--out", tmp_path / "run", "--buffer-size", 10**9)
    assert refused.returncode == 1
    line = last_line(refused)
    assert line.startswith("error: --buffer-size 1000000000: the replay buffer needs 6577.9 GiB of memory once full")
    assert "use --buffer-size" in line
    assert not (tmp_path / "run" / "train_log.csv").exists()


def test_a_buffer_larger_than_an_address_space_limit_is_refused_at_the_start(tmp_path):
    """Under `ulimit -v` (RLIMIT_AS) numpy's allocation itself would fail with a traceback: the
    limit counts as memory that is not available."""
    import resource
    import subprocess
    import sys

    from conftest import ROOT

    limit = 5 * 2**30  # room for torch and the games, not for 6.6 GiB of replay

    def limited():
        resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))

    refused = subprocess.run([sys.executable, "bot_6_train.py", "--out", str(tmp_path / "run"), "--buffer-size",
                              "1000000"], cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=limited)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr, refused.stderr
    line = refused.stderr.strip().splitlines()[-1]
    assert line.startswith("error: --buffer-size 1000000: the replay buffer needs 6.6 GiB of memory once full")
    assert "use --buffer-size" in line


def test_export_without_a_run_speaks_of_export(run_here, tmp_path):
    refused = run_here("bot_6_train.py", "--out", tmp_path / "missing", "--export")
    assert refused.returncode == 1 and "--resume" not in refused.stderr
    assert last_line(refused) == (f"error: --export: no checkpoint at {tmp_path / 'missing' / 'checkpoint.safetensors'}; "
                                  "train there first")
