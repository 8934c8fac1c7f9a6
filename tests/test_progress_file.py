"""--progress-file: long plays of bot_6 stop and go on to the games an unbroken run plays."""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import atari_model
import bot_6_dqn
import bot_common
import progress_file
import side_by_side
from conftest import ROOT


@pytest.fixture
def untrained(tmp_path):
    """A small untrained network (the Nature torso, 5 quantiles): cheap games whose course
    depends on its outputs and on the random actions."""
    torch.manual_seed(0)
    path = str(tmp_path / "untrained.safetensors")
    atari_model.save_model(atari_model.QNetwork(6, 5), path, {"env": "SpaceInvaders-v0"})
    return path


def stop_at(progress, call):
    """Make the progress file's play stop (as at a Ctrl-C) at its call-th check of due()."""
    due, calls = progress.due, []

    def counted():
        calls.append(1)
        if len(calls) == call:
            progress.stopping.append(signal.SIGINT)
        return due()

    progress.due = counted
    return progress


def test_a_stopped_play_goes_on_to_the_games_of_an_unbroken_one(untrained, tmp_path, monkeypatch):
    torch.set_num_threads(1)
    network = atari_model.load_model(untrained)
    monkeypatch.setattr(bot_6_dqn, "MAX_PARALLEL", 2)  # five games in two slots: ended games hand slots on
    games = dict(episodes=5, seed=3, epsilon=0.5, max_steps=120)
    unbroken = bot_6_dqn.play(network, **games)
    assert len(set(unbroken[0])) > 1  # games that differ: a resume that lost the course would show
    path, identity = str(tmp_path / "games.safetensors"), {"seed": 3}
    for call in (70, 150):  # stopped twice: once within the first games, once after slots changed hands
        with pytest.raises(progress_file.Stopped):
            bot_6_dqn.play(network, **games, progress=stop_at(progress_file.ProgressFile(path, identity), call))
    progress = progress_file.ProgressFile(path, identity)
    kept = progress.in_progress[0]
    going_on = {kept["game_of"][slot] for slot in kept["active"]}
    ended = progress.ended_scores(0)
    assert 0 < len(ended) < 5 and ended == [unbroken[0][game] for game in range(kept["next_game"])
                                             if game not in going_on]
    assert bot_6_dqn.play(network, **games, progress=progress) == unbroken  # the same scores and frames

    with pytest.raises(bot_common.UserError, match="its seed differ"):
        progress_file.ProgressFile(path, {"seed": 4})
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(bot_common.UserError, match="is not a file of games in progress"):
        progress_file.ProgressFile(str(tmp_path / "junk.safetensors"), identity)


def test_models_played_out_are_read_back_not_played(tmp_path):
    path = str(tmp_path / "games.safetensors")
    progress_file.ProgressFile(path, {"seed": 1}).model_played_out([10.0, 20.0], 900)

    def play_again():
        raise AssertionError("a model played out was played again")

    assert progress_file.play_once(progress_file.ProgressFile(path, {"seed": 1}), 0, play_again) == ([10.0, 20.0], 900)


def test_the_command_goes_on_from_its_file_and_refuses_another(run_here, untrained, tmp_path):
    path = str(tmp_path / "games.safetensors")
    command = ["--model", untrained, "--episodes", 4, "--max-steps", 100, "--epsilon", 0.5, "--seed", 5,
               "--threads", 1]
    unbroken = run_here("bot_6_dqn.py", *command)
    assert unbroken.returncode == 0, unbroken.stderr
    args = bot_6_dqn.parse_args([str(a) for a in command] + ["--progress-file", path])
    device = bot_6_dqn.prepare_play(args)
    progress = stop_at(bot_6_dqn.open_progress(args, [untrained], device), 60)
    with pytest.raises(progress_file.Stopped):
        bot_6_dqn.play(atari_model.load_model(untrained), 4, 5, epsilon=0.5, max_steps=100, progress=progress)

    other = run_here("bot_6_dqn.py", *command[:-4], "--seed", 6, "--threads", 1, "--progress-file", path)
    assert other.returncode == 1 and other.stdout == "" and "Traceback" not in other.stderr
    assert other.stderr.strip().splitlines()[-1].endswith("(its seed differ): delete it to play the games from "
                                                          "the start, or give another --progress-file")
    assert os.path.exists(path)  # refused, not overwritten

    blocked = tmp_path / "a-file"
    blocked.write_text("")
    unwritable = run_here("bot_6_dqn.py", *command, "--progress-file", blocked / "games.safetensors")
    assert unwritable.returncode == 1 and unwritable.stdout == ""  # refused before any game
    assert "could not be written" in unwritable.stderr.strip().splitlines()[-1]

    resumed = run_here("bot_6_dqn.py", *command, "--progress-file", path)
    assert resumed.returncode == 0 and "going on from" in resumed.stderr
    assert resumed.stdout.splitlines()[:5] == unbroken.stdout.splitlines()[:5]  # every game and the mean
    assert not os.path.exists(path)  # done: nothing left to go on from


def test_kill_keeps_the_games_and_compare_goes_on(untrained, tmp_path):
    shipped = os.path.join(ROOT, "models", "SpaceInvaders-v0.safetensors")
    path = str(tmp_path / "games.safetensors")
    command = [sys.executable, os.path.join(ROOT, "bot_6_compare.py"), untrained, shipped, "--episodes", "3",
               "--max-steps", "150", "--threads", "1", "--progress-file", path]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = process.stdout.readline()  # the untrained model's line: the shipped network's games have begun
    assert first.endswith(f"{untrained}\n"), process.stderr.read()
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130 and "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1] == (f"error: stopped: the games so far are kept in {path}; run the "
                                               f"same command again to go on from them")
    resumed = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
    unbroken = subprocess.run(command[:-2], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and "1 model(s) played out" in resumed.stderr, resumed.stderr
    lines, unbroken_lines = resumed.stdout.splitlines(), unbroken.stdout.splitlines()
    assert len(lines) == 6 and lines[:2] + lines[3:] == unbroken_lines[:2] + unbroken_lines[3:]  # all but the time
    assert not os.path.exists(path)


def unbroken_course(seed, steps):
    """A game of SpaceInvaders-v0 with seeded random actions: before each step, its emulator's
    state (the generator included), its frame-skip generator and the action its emulator holds."""
    env = atari_model.make_env("SpaceInvaders-v0", "average", disable_env_checker=True)
    bot_common.seed_env(env, seed)
    actions = np.random.default_rng(seed).integers(env.action_space.n, size=steps)
    course, last_step = [], None
    for action in actions:
        course.append((env.unwrapped.ale.cloneState(include_rng=True).serialize(),
                       env.unwrapped.np_random.bit_generator.state, progress_file.held_action(env, last_step)))
        before = env.unwrapped.ale.getEpisodeFrameNumber()
        env.step(int(action))
        last_step = [int(action), env.unwrapped.ale.getEpisodeFrameNumber() - before]
    env.close()
    return actions, course


def diverging_stops(actions, course, hold, after=8):
    """The stop points (before step t) where an emulator restored from the course, holding its held
    action if `hold`, goes on other than the unbroken game within `after` steps."""
    from ale_py import ALEState

    env = atari_model.make_env("SpaceInvaders-v0", "average", disable_env_checker=True)
    bot_common.seed_env(env, 0)
    diverged, stops = [], [t for t in range(1, len(actions) - after) if course[t][2] is not None]
    for t in stops:
        state, frame_skips, held = course[t]
        if hold:
            progress_file.hold_action(env, held)
        env.unwrapped.ale.restoreState(ALEState(state))
        env.unwrapped.np_random.bit_generator.state = frame_skips
        for k in range(t, t + after):
            env.step(int(actions[k]))
            if env.unwrapped.ale.cloneState(include_rng=True).serialize() != course[k + 1][0]:
                diverged.append(t)
                break
    env.close()
    return stops, diverged


def test_a_restored_emulator_holds_the_sticky_action_of_the_unbroken_game():
    """ALE's cloneState leaves out the action a sticky frame repeats; a restore that does not put it
    back goes on other than the unbroken game at some stops. Checked at every step of 400 where the
    held action is known (about 97% of them)."""
    actions, course = unbroken_course(seed=11, steps=400)
    stops, diverged = diverging_stops(actions, course, hold=True)
    assert len(stops) > 0.9 * 390 and diverged == []
    _, without_holding = diverging_stops(actions, course, hold=False)
    assert len(without_holding) > 5  # the test can tell: without it, games part ways


def stopped_file(network, path, identity, games):
    with pytest.raises(progress_file.Stopped):
        bot_6_dqn.play(network, **games, progress=stop_at(progress_file.ProgressFile(path, identity), 40))


def test_what_is_not_a_progress_file_is_refused_without_asking_to_delete_it(untrained, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    for path, message in ((os.devnull, "is not a file: give the path of a new file"),
                          (str(folder), "is not a file: give the path of a new file"),
                          (untrained, "is not a file of games in progress (no bot6-games-in-progress-v2")):
        with pytest.raises(bot_common.UserError) as refused:
            progress_file.ProgressFile(path, {"seed": 1})
        assert message in str(refused.value) and "delete" not in str(refused.value)
    assert os.path.exists(untrained) and folder.is_dir()


def test_a_damaged_progress_file_is_refused_in_one_line(untrained, tmp_path):
    from safetensors.numpy import save_file
    from safetensors import safe_open

    network, path, identity = atari_model.load_model(untrained), str(tmp_path / "games.safetensors"), {"seed": 3}
    games = dict(episodes=2, seed=3, epsilon=0.5, max_steps=100)
    stopped_file(network, path, identity, games)
    with safe_open(path, framework="np") as f:
        metadata, arrays = f.metadata(), {key: f.get_tensor(key) for key in f.keys()}
    play = json.loads(metadata["play"])
    del play["held_actions"]
    save_file(arrays, path, metadata=dict(metadata, play=json.dumps(play)))
    with pytest.raises(bot_common.UserError, match=r"is damaged \(it lacks held_actions\): delete it"):
        progress_file.ProgressFile(path, identity)

    os.remove(path)
    stopped_file(network, path, identity, games)  # a whole file again, then one emulator's state is garbage
    with safe_open(path, framework="np") as f:
        metadata, arrays = f.metadata(), {key: f.get_tensor(key) for key in f.keys()}
    arrays["emulator.1"] = np.zeros(100, dtype=np.uint8)
    save_file(arrays, path, metadata=metadata)
    with pytest.raises(bot_common.UserError, match="game 1's emulator state cannot be restored"):
        bot_6_dqn.play(network, **games, progress=progress_file.ProgressFile(path, identity))


def test_a_progress_file_that_cannot_be_written_again_is_refused_before_the_games(untrained, tmp_path, monkeypatch):
    import errno

    from safetensors import SafetensorError

    network, path, identity = atari_model.load_model(untrained), str(tmp_path / "games.safetensors"), {"seed": 3}
    games = dict(episodes=2, seed=3, epsilon=0.5, max_steps=100)
    stopped_file(network, path, identity, games)
    before = open(path, "rb").read()

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    with monkeypatch.context() as patch:  # a read-only folder: found when the file is opened
        patch.setattr(progress_file.tempfile, "mkstemp", read_only)
        with pytest.raises(bot_common.UserError, match=r"cannot be written again \(Read-only file system\)"):
            progress_file.ProgressFile(path, identity)

    def full_disk(*args, **kwargs):  # safetensors reports the disk's error in its own exception
        raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, '
                              'message: "No space left on device" })')

    progress = progress_file.ProgressFile(path, identity)
    monkeypatch.setattr("safetensors.numpy.save_file", full_disk)
    with pytest.raises(bot_common.UserError, match=r"could not be written \(No space left on device\); the file"):
        bot_6_dqn.play(network, **games, progress=stop_at(progress, 10))
    assert open(path, "rb").read() == before  # the file there before is whole


def test_a_save_waits_only_for_the_held_actions_of_slots_still_playing(untrained, tmp_path, monkeypatch):
    """A step after which an emulator's held action cannot be known puts the save off to the next
    step; a slot whose games are all played never steps again, so it never holds a save up."""
    network, path = atari_model.load_model(untrained), str(tmp_path / "games.safetensors")
    unknown_in = []
    real = progress_file.held_action
    monkeypatch.setattr(progress_file, "held_action",
                        lambda env, last_step: None if env in unknown_in else real(env, last_step))
    games = side_by_side.Games("SpaceInvaders-v0", network.screen, 3, 0, 2)
    games.step([0, 0])
    progress = progress_file.ProgressFile(path, {"seed": 0})
    unknown_in.append(games.envs[1])
    assert progress.save(games.envs, games.stack, np.random.default_rng(0), games.bookkeeping()) is False
    games.active = [0]  # slot 1's games are over
    assert progress.save(games.envs, games.stack, np.random.default_rng(0), games.bookkeeping()) is True
    assert progress_file.ProgressFile(path, {"seed": 0}).in_progress[0]["held_actions"][1] == 0
    games.close()
