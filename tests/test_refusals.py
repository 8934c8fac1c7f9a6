"""Bad input, a full disk, a read-only folder, an early Ctrl-C: one line on stderr, a non-zero exit, nothing lost."""

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile

import pytest
import torch

import atari_model
import bot_6_dqn
from conftest import ROOT, TINY

SHIPPED = os.path.join(ROOT, "models", "SpaceInvaders-v0.safetensors")
ALE_BANNER = ("A.L.E: Arcade Learning Environment", "[Powered by Stella]")  # the emulator's, on stderr


def last_line(result):
    assert "Traceback" not in result.stderr, result.stderr
    return result.stderr.strip().splitlines()[-1]


def tiny_model(folder, card=None, name="m.safetensors"):
    """An untrained network of the cheapest shape and its card: whole games in seconds."""
    torch.manual_seed(0)
    path = str(folder / name)
    atari_model.save_model(atari_model.QNetwork(6, 2), path, card or {"env": "SpaceInvaders-v0"})
    return path


def card_bytes(model):
    with open(atari_model.card_path(model), "rb") as f:
        return f.read()


# --- 1. and 2.: --save-score keeps the card it cannot read, and finds out first if it cannot write it -------

def test_save_score_refuses_a_card_it_cannot_read_before_playing(run_here, tmp_path):
    model = tiny_model(tmp_path)
    text = card_bytes(model).decode()
    broken = text.replace(",", "", 1)  # one comma deleted
    with open(atari_model.card_path(model), "w") as f:
        f.write(broken)
    refused = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--epsilon", 1, "--save-score")
    assert refused.returncode == 1 and refused.stdout == ""  # before the first game
    line = last_line(refused)
    assert line.startswith(f"error: --save-score: the card {atari_model.card_path(model)} is not valid JSON")
    assert "left as it is" in line
    assert card_bytes(model).decode() == broken  # never rewritten
    for other in ("[1, 2]", "\xff\xfe"):  # JSON but not a card; not text
        with open(atari_model.card_path(model), "w", encoding="latin-1") as f:
            f.write(other)
        refused = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--epsilon", 1, "--save-score")
        assert refused.returncode == 1 and refused.stdout == ""
        assert atari_model.card_path(model) in last_line(refused)
        assert card_bytes(model) == other.encode("latin-1")
    # played without --save-score, the card is only read: the games go on, and it is said what it was taken for
    played = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 5)
    assert played.returncode == 0, played.stderr
    assert (f"note: the card {atari_model.card_path(model)} is not text (byte 0 is not UTF-8): the game it was "
            "trained on is not known") in played.stderr


def readonly(monkeypatch, folder):
    """The folder cannot take new files: by its mode bits for a user, and for root (whom they do
    not stop) as a read-only mount would refuse them."""
    os.chmod(folder, 0o500)
    if os.access(folder, os.W_OK):  # root
        mkstemp = tempfile.mkstemp

        def refuse(*args, dir=None, **kwargs):
            if dir is not None and os.path.abspath(dir) == os.path.abspath(folder):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS))
            return mkstemp(*args, dir=dir, **kwargs)

        monkeypatch.setattr(tempfile, "mkstemp", refuse)


def test_save_score_refuses_a_read_only_folder_before_playing(run_here, tmp_path, monkeypatch):
    folder = tmp_path / "models"
    folder.mkdir()
    model = tiny_model(folder)
    before = card_bytes(model)
    readonly(monkeypatch, folder)
    try:
        refused = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--epsilon", 1, "--save-score")
    finally:
        os.chmod(folder, 0o700)
    assert refused.returncode == 1 and refused.stdout == ""  # before the first game
    line = last_line(refused)
    assert line.startswith(f"error: --save-score: the card {atari_model.card_path(model)} cannot be replaced")
    assert card_bytes(model) == before


def full_disk(limit):
    def limit_files():  # files stop growing at `limit` bytes; the write then fails instead of killing the process
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    return limit_files


def test_save_score_refuses_a_full_disk_before_playing(tmp_path):
    """A full disk, as a limit on the size of the files the process writes (RLIMIT_FSIZE): the card,
    larger than the limit, could not be written after the games."""
    model = tiny_model(tmp_path, {"env": "SpaceInvaders-v0", "notes": "x" * 6000})
    before = card_bytes(model)
    refused = subprocess.run([sys.executable, "bot_6_dqn.py", "--model", model, "--episodes", "1", "--epsilon", "1",
                              "--threads", "1", "--save-score"], cwd=ROOT, capture_output=True, text=True,
                             timeout=300, preexec_fn=full_disk(4096))
    assert refused.returncode == 1 and refused.stdout == "", refused.stderr  # before the first game
    assert last_line(refused).startswith(f"error: --save-score: the card {atari_model.card_path(model)} "
                                         "cannot be replaced")
    assert card_bytes(model) == before
    assert sorted(os.listdir(tmp_path)) == ["m.json", "m.safetensors"]  # no temporary file left


def test_save_score_that_fails_at_the_end_leaves_the_card_and_says_the_score(run_here, tmp_path, monkeypatch):
    model = tiny_model(tmp_path)
    before = card_bytes(model)
    replace = os.replace

    def disk_full_by_then(source, destination, **kwargs):
        if os.path.abspath(destination) == os.path.abspath(atari_model.card_path(model)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return replace(source, destination, **kwargs)

    monkeypatch.setattr(os, "replace", disk_full_by_then)
    failed = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--epsilon", 1, "--threads", 1,
                      "--save-score")
    assert failed.returncode == 1
    [reward] = [line for line in failed.stdout.splitlines() if line.startswith("Reward: ")]  # the game was played
    line = last_line(failed)
    assert line.startswith(f"error: --save-score: the card {atari_model.card_path(model)} could not be written "
                           "(No space left on device)")
    assert f"mean {float(reward.split()[1]):.2f}" in line and "left as it was" in line
    assert "written into" not in failed.stderr
    assert card_bytes(model) == before
    assert sorted(os.listdir(tmp_path)) == ["m.json", "m.safetensors"]  # no temporary file left


# --- 3. a training run's logs on a full disk -------------------------------------------------------

def test_training_logs_on_a_full_disk_are_one_line_and_remove_only_their_own_folder(run_here, tmp_path, monkeypatch):
    from training import logs

    out = tmp_path / "run"
    real_open = open

    def full(path, mode="r", *args, **kwargs):
        if "w" in mode or "a" in mode:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr(logs, "open", full, raising=False)  # the logs' writes, as a full disk refuses them
    failed = run_here("bot_6_train.py", "--out", out, *[str(a) for a in TINY], "--num-envs", 1)
    assert failed.returncode == 1
    line = last_line(failed)
    assert line.startswith(f"error: {logs.train_log(str(out))} could not be written (No space left on device)")
    assert not out.exists()  # no empty run folder left behind
    out.mkdir()  # but a folder the user made stays, empty as it came
    failed = run_here("bot_6_train.py", "--out", out, *[str(a) for a in TINY], "--num-envs", 1)
    assert failed.returncode == 1 and "is removed" not in last_line(failed)
    assert out.is_dir() and not any(out.iterdir())


# --- 5. output that cannot be written ------------------------------------------------------------------

@pytest.mark.parametrize("script", ["bot_2_random.py", "bot_6_dqn.py"])
def test_output_to_a_full_disk_is_one_line(tmp_path, script):
    args = ["--episodes", "1"]
    if script == "bot_6_dqn.py":
        args += ["--model", tiny_model(tmp_path), "--max-steps", "5", "--epsilon", "1", "--threads", "1"]
    with open("/dev/full", "w") as full:
        failed = subprocess.run([sys.executable, script, *args], cwd=ROOT, stdout=full, stderr=subprocess.PIPE,
                                text=True, timeout=300)
    assert failed.returncode == 1
    said = [line for line in failed.stderr.strip().splitlines() if not line.startswith(ALE_BANNER)]
    assert said == ["error: the output could not be written (No space left on device)"]


# --- 6. Ctrl-C while the first modules load ----------------------------------------------------------

def test_the_shared_module_loads_nothing_heavy():
    """bot_6_dqn.py and bot_6_compare.py import bot_common first, then make a Ctrl-C end in one line:
    until then nothing slow may load (numpy took 0.15 s, and a Ctrl-C in it gave a traceback)."""
    probe = ("import sys; import bot_common; "
             "print(sorted(m for m in ('numpy', 'torch', 'gymnasium', 'cv2') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "[]"


# --- 7. a card whose "env" is not a game's id ------------------------------------------------------

@pytest.mark.parametrize("env", [["SpaceInvaders-v0"], 5, None, ""])
def test_a_card_whose_game_is_not_an_id_is_named(run_here, tmp_path, env):
    model = tiny_model(tmp_path, {"env": env})
    for script, args in (("bot_6_dqn.py", ["--model", model, "--episodes", 1, "--max-steps", 5]),
                         ("bot_6_compare.py", [model, SHIPPED, "--episodes", 2, "--max-steps", 5])):
        refused = run_here(script, *args)
        assert refused.returncode == 1 and refused.stdout == ""
        assert last_line(refused) == (f"error: the card {atari_model.card_path(model)} names the game "
                                      f"{json.dumps(env)}, not an environment id: mend its \"env\", or give --env")


# --- 8. --record '' ------------------------------------------------------------------------------------

def test_record_to_no_name_is_refused_before_playing(run_here):
    refused = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 5, "--record", "")
    assert refused.returncode == 2 and refused.stdout == ""
    assert "--record" in last_line(refused) and "names no file" in last_line(refused)


# --- 9. lines that say what did happen ------------------------------------------------------------------

def test_an_unknown_game_is_not_said_to_be_played(run_here):
    refused = run_here("bot_6_dqn.py", "--env", "Nope-v0", "--episodes", 1)
    assert refused.returncode == 1 and "as --env asks" not in refused.stderr
    assert last_line(refused).startswith("error: unknown environment 'Nope-v0'")


def test_published_curves_with_no_rows(capsys, tmp_path):
    from training import dopamine

    with pytest.raises(SystemExit) as exit:
        dopamine.main([str(tmp_path), "--published", os.devnull])
    assert exit.value.code == 1
    assert capsys.readouterr().err.strip() == (f"error: {os.devnull} holds no rows of Dopamine's curves: give "
                                               "them with --published (the columns agent, torso, frames_m, mean, "
                                               "min_seed, max_seed)")


def test_ctrl_c_while_the_video_is_written_does_not_suggest_a_games_file(run_here, tmp_path, monkeypatch):
    video = tmp_path / "game.gif"
    video.write_bytes(b"an older video")

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(bot_6_dqn, "encode_video", interrupted)
    stopped = run_here("bot_6_dqn.py", "--model", tiny_model(tmp_path), "--episodes", 1, "--max-steps", 5,
                       "--record", video)
    assert stopped.returncode == 130
    assert last_line(stopped) == (f"error: interrupted: the games so far are not kept, and --record {video} was "
                                  "not written (an older file there is left as it was)")
    assert video.read_bytes() == b"an older video"


def test_a_device_as_a_model_is_not_said_missing(run_here):
    for script, args in (("bot_6_dqn.py", ["--model", os.devnull]), ("bot_6_compare.py", [os.devnull, SHIPPED])):
        refused = run_here(script, *args, "--episodes", 2)
        assert refused.returncode == 1 and refused.stdout == ""
        line = last_line(refused)
        assert line.startswith(f"error: model file {os.devnull} is not a regular file") and "not found" not in line
        assert "bot_6_train.py" in line  # says what to do


def test_a_binary_log_is_said_whole(capsys, tmp_path):
    from training import run_scores

    (tmp_path / "train_log.csv").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(SystemExit) as exit:
        run_scores.main([str(tmp_path)])
    assert exit.value.code == 1
    assert capsys.readouterr().err.strip() == (f"error: {tmp_path / 'train_log.csv'} cannot be read as a log: it "
                                               "is not text (byte 0 is not UTF-8); give the train_log.csv of a run")
