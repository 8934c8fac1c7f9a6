"""--games-file: long plays of bot_6 stop and go on to the games an unbroken run plays."""

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import tracemalloc

import numpy as np
import pytest
import torch

import atari_model
import bot_6_compare
import bot_6_dqn
import bot_common
import games_file
import side_by_side
from conftest import ROOT


def untrained_model(path, seed):
    """A small untrained network (the Nature torso, 5 quantiles): cheap games whose course depends
    on its outputs and on the random actions."""
    torch.manual_seed(seed)
    atari_model.save_model(atari_model.QNetwork(6, 5), str(path), {"env": "SpaceInvaders-v0"})
    return str(path)


@pytest.fixture(autouse=True)
def one_thread():
    """The forward passes on one thread: tiny batches on a busy machine run far slower on more."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def untrained(tmp_path):
    return untrained_model(tmp_path / "untrained.safetensors", 0)


def glance(network, frames, bf16=False):
    """A cheap stand-in for the network's forward pass that still looks at the screens: the value
    of each action from a band of the newest frame's pixels."""
    newest = frames[:, -1].float()
    values = [newest[:, :, 12 * action:12 * action + 24].mean(dim=(1, 2)) for action in range(network.n_actions)]
    return torch.stack(values, dim=1).unsqueeze(2)


def stop_at(kept_games, call):
    """Make the games file's play stop (as at a Ctrl-C) at its call-th check of due(): after
    call - 1 steps of the games side by side (replayed steps not counted)."""
    due, calls = kept_games.due, []

    def counted():
        calls.append(1)
        if len(calls) == call:
            kept_games.stopping.append(signal.SIGINT)
        return due()

    kept_games.due = counted
    return kept_games


def played_in_stops(play, path, identity, stops):
    """Run play(kept_games) stopped after each number of steps in `stops` (counted from the first
    step, over the models one after the other), each time going on from the file, then to the end;
    return what the last run returned."""
    played = 0
    for stop in stops:
        with pytest.raises(games_file.Stopped):
            play(stop_at(games_file.GamesFile(path, identity), stop - played + 1))
        played = stop
    return play(games_file.GamesFile(path, identity))


def test_a_play_stopped_at_many_points_goes_on_to_the_games_of_an_unbroken_one(untrained, tmp_path, monkeypatch):
    """Five games in two slots, 120 steps each (360 steps): stopped before the first step, within the
    first games, at the steps around each hand-over of a slot, and before the last step. Each run
    reports the games ended as the unbroken run did (the replayed ones first, again) and the last
    ends with its scores and frames."""
    network = atari_model.load_model(untrained)
    monkeypatch.setattr(bot_6_dqn, "MAX_PARALLEL", 2)  # five games in two slots: ended games hand slots on
    games = dict(episodes=5, seed=3, epsilon=0.5, max_steps=120)
    reported = [[]]
    unbroken = bot_6_dqn.play(network, **games, on_game_end=lambda *game: reported[-1].append(game))
    assert len(set(unbroken[0])) > 1  # games that differ: a resume that lost the course would show
    unbroken_reports, reported = reported[0], [[]]

    def play(kept_games):
        reported.append([])
        return bot_6_dqn.play(network, **games, kept_games=kept_games,
                              on_game_end=lambda *game: reported[-1].append(game))

    path = str(tmp_path / "games.safetensors")
    stops = [0, 1, 57, 119, 120, 121, 200, 239, 240, 241, 359]
    assert played_in_stops(play, path, {"seed": 3}, stops) == unbroken  # the same scores and frames
    assert reported[-1] == unbroken_reports
    for reports in reported[1:]:
        assert reports == unbroken_reports[:len(reports)]
    assert [len(reports) for reports in reported[1:]] == [0, 0, 0, 0, 2, 2, 2, 2, 4, 4, 4, 5]


def test_compare_stopped_at_many_points_ranks_as_an_unbroken_one(tmp_path, monkeypatch):
    """Two models, three games each in two slots (120 steps a model): stopped within each model, at
    the first step of the second, and between the two (the stop comes as the first is written
    played out)."""
    monkeypatch.setattr(bot_6_dqn, "MAX_PARALLEL", 2)
    paths = [untrained_model(tmp_path / f"untrained-{seed}.safetensors", seed) for seed in (0, 1)]
    games = dict(episodes=3, seed=4, epsilon=0.3, max_steps=60)
    unbroken = bot_6_compare.compare(paths, **games)
    assert unbroken[0]["mean"] != unbroken[1]["mean"]
    path, identity = str(tmp_path / "games.safetensors"), {"seed": 4}
    compare = lambda kept_games: bot_6_compare.compare(paths, **games, kept_games=kept_games)  # noqa: E731
    assert played_in_stops(compare, path, identity, [5, 61, 119, 120, 121, 200]) == unbroken

    played_out = games_file.GamesFile.model_played_out

    def stop_as_played_out(self, scores, frames):
        played_out(self, scores, frames)
        self.stopping.append(signal.SIGTERM)

    os.remove(path)  # played out: from the start again
    with monkeypatch.context() as patch:
        patch.setattr(games_file.GamesFile, "model_played_out", stop_as_played_out)
        with pytest.raises(games_file.Stopped):
            compare(games_file.GamesFile(path, identity))
    kept_games = games_file.GamesFile(path, identity)
    assert len(kept_games.finished) == 1 and kept_games.in_progress is None
    assert compare(kept_games) == unbroken


def test_the_file_keeps_the_actions_and_nothing_of_the_emulators(untrained, tmp_path):
    from safetensors import safe_open

    path, network = str(tmp_path / "games.safetensors"), atari_model.load_model(untrained)
    with pytest.raises(games_file.Stopped):
        bot_6_dqn.play(network, 3, 0, max_steps=30, kept_games=stop_at(games_file.GamesFile(path, {}), 21))
    with safe_open(path, framework="np") as f:
        assert list(f.keys()) == ["actions"] and f.get_tensor("actions").tolist() != [0] * 60
        assert f.get_tensor("actions").dtype == np.uint8 and len(f.get_tensor("actions")) == 3 * 20
        assert sorted(json.loads(f.metadata()["play"])) == sorted(games_file.PLAY_KEYS)
    for module in (games_file, side_by_side):
        source = open(module.__file__).read()
        assert not any(private in source for private in ("cloneState", "restoreState", "_action_set", "serialize"))


def tampered(path, change):
    """Rewrite a games file with its actions changed by change(actions) -> actions."""
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(path, framework="np") as f:
        metadata, arrays = f.metadata(), {key: f.get_tensor(key) for key in f.keys()}
    arrays["actions"] = change(arrays["actions"].copy())
    save_file(arrays, path, metadata=metadata)


def test_a_replay_that_does_not_come_to_the_games_kept_is_refused(untrained, tmp_path):
    """One action dropped (the steps after it shifted), one action changed, one too many, one out of
    range: the file is refused in one line, before any game is reported again. (SpaceInvaders takes
    no notice of the actions of its first 45 steps: the changes come at step 60 of 80.)"""
    network, identity = atari_model.load_model(untrained), {"seed": 2}
    original = str(tmp_path / "games.safetensors")
    games = dict(episodes=3, seed=2, epsilon=0.5, max_steps=100)
    with pytest.raises(games_file.Stopped):
        bot_6_dqn.play(network, **games, kept_games=stop_at(games_file.GamesFile(original, identity), 81))
    kept = open(original, "rb").read()
    changes = [(lambda a: np.append(np.delete(a, 180), a[-1]), "did not come to the games it kept"),
               (lambda a: np.where(np.arange(len(a)) == 180, (a + 1) % 6, a).astype(np.uint8), "did not come to"),
               (lambda a: np.append(a, a[-1]), "its actions end within a step"),
               (lambda a: np.where(np.arange(len(a)) == 5, 6, a).astype(np.uint8),
                "its actions go up to 6, and the game has 6")]
    for change, message in changes:
        path = str(tmp_path / "tampered.safetensors")
        open(path, "wb").write(kept)
        tampered(path, change)
        reported = []
        with pytest.raises(bot_common.UserError, match=message) as refused:
            bot_6_dqn.play(network, **games, kept_games=games_file.GamesFile(path, identity),
                           on_game_end=lambda *game: reported.append(game))
        assert "delete it to play the games from the start" in str(refused.value) and reported == []
    assert bot_6_dqn.play(network, **games, kept_games=games_file.GamesFile(original, identity)) == \
        bot_6_dqn.play(network, **games)  # the file untouched goes on to the unbroken games


def test_a_stop_during_the_replay_keeps_the_file_as_it_was_and_closes_the_emulators(untrained, tmp_path, monkeypatch):
    """Each stop, in the games and in the replay of the kept steps, closes the slots' environments:
    compare plays model after model in one process."""
    network, path = atari_model.load_model(untrained), str(tmp_path / "games.safetensors")
    closed, close = [], side_by_side.Games.close
    monkeypatch.setattr(side_by_side.Games, "close", lambda games: closed.append(len(games.envs)) or close(games))
    with pytest.raises(games_file.Stopped):  # stopped while it plays
        bot_6_dqn.play(network, 2, 0, max_steps=50, kept_games=stop_at(games_file.GamesFile(path, {}), 30))
    before = open(path, "rb").read()
    kept_games = games_file.GamesFile(path, {})
    kept_games.stopping.append(signal.SIGINT)
    with pytest.raises(games_file.Stopped):  # stopped while it plays the kept steps again
        bot_6_dqn.play(network, 2, 0, max_steps=50, kept_games=kept_games)
    assert open(path, "rb").read() == before
    assert closed == [2, 2]


def stop_the_command_at(monkeypatch, call):
    """Make the next command with a --games-file stop (as at a Ctrl-C) at its call-th check of due()."""
    opened = games_file.GamesFile.__init__

    def init(self, *args):
        opened(self, *args)
        stop_at(self, call)

    monkeypatch.setattr(games_file.GamesFile, "__init__", init)


def test_a_resumed_command_prints_the_lines_of_an_unbroken_one(run_here, untrained, tmp_path, monkeypatch):
    """Three games in two slots that end out of their order (game 1 at step 529, game 0 at 925,
    game 2 at 1040), stopped at step 960: the resumed command's lines are the unbroken one's, in
    the same order (not the games ended in game order, then the others)."""
    monkeypatch.setattr(bot_6_dqn, "MAX_PARALLEL", 2)
    monkeypatch.setattr(bot_6_dqn, "predict_quantiles", glance)
    path = str(tmp_path / "games.safetensors")
    command = ["--model", untrained, "--episodes", 3, "--epsilon", 0.3, "--seed", 3, "--threads", 1]
    unbroken = run_here("bot_6_dqn.py", *command)
    assert unbroken.returncode == 0, unbroken.stderr
    rewards = unbroken.stdout.splitlines()[:3]
    assert rewards == ["Reward: 110", "Reward: 455", "Reward: 20"]  # games 1, 0 and 2

    with monkeypatch.context() as patch:
        stop_the_command_at(patch, 961)
        stopped = run_here("bot_6_dqn.py", *command, "--games-file", path)
    assert stopped.returncode == 130 and stopped.stdout.splitlines() == rewards[:2]
    assert stopped.stderr.strip().splitlines()[-1] == (f"error: stopped: the games so far are kept in {path}; "
                                                       "run the same command again to go on from them")

    other = run_here("bot_6_dqn.py", *command[:-4], "--seed", 6, "--threads", 1, "--games-file", path)
    assert other.returncode == 1 and other.stdout == "" and "Traceback" not in other.stderr
    assert other.stderr.strip().splitlines()[-1].endswith("(its seed differ): delete it to play the games from "
                                                          "the start, or give another --games-file")
    assert os.path.exists(path)  # refused, not overwritten

    resumed = run_here("bot_6_dqn.py", *command, "--games-file", path)
    assert resumed.returncode == 0 and "going on from" in resumed.stderr and "2 game(s) ended" in resumed.stderr
    assert resumed.stdout.splitlines()[:-1] == unbroken.stdout.splitlines()[:-1]  # all but the time
    assert not os.path.exists(path)  # done: nothing left to go on from


def test_a_played_out_model_is_reported_in_the_order_its_games_ended(tmp_path, untrained, monkeypatch):
    """A command killed after its model was written played out, before the file went: the run
    after prints the games as they ended, as the unbroken run did."""
    monkeypatch.setattr(bot_6_dqn, "MAX_PARALLEL", 2)
    monkeypatch.setattr(bot_6_dqn, "predict_quantiles", glance)
    path = str(tmp_path / "games.safetensors")
    kept_games = games_file.GamesFile(path, {"seed": 3})
    reported = []
    scores, frames = games_file.play_once(kept_games, 0, lambda: bot_6_dqn.play(
        atari_model.load_model(untrained), 3, 3, epsilon=0.3, on_game_end=lambda game, score, _: reported.append(score),
        kept_games=kept_games))
    assert reported == [110.0, 455.0, 20.0] and scores == [455.0, 110.0, 20.0]
    again = games_file.GamesFile(path, {"seed": 3})
    assert again.ended_scores(0) == reported
    assert games_file.play_once(again, 0, None) == (scores, frames)


def test_models_played_out_are_read_back_not_played(tmp_path):
    path = str(tmp_path / "games.safetensors")
    games_file.GamesFile(path, {"seed": 1}).model_played_out([10.0, 20.0], 900)

    def play_again():
        raise AssertionError("a model played out was played again")

    assert games_file.play_once(games_file.GamesFile(path, {"seed": 1}), 0, play_again) == ([10.0, 20.0], 900)


def test_kill_keeps_the_games_and_compare_goes_on(tmp_path):
    paths = [untrained_model(tmp_path / f"untrained-{seed}.safetensors", seed) for seed in (0, 1)]
    path = str(tmp_path / "games.safetensors")
    command = [sys.executable, os.path.join(ROOT, "bot_6_compare.py"), *paths, "--episodes", "3",
               "--max-steps", "150", "--threads", "1", "--games-file", path]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = process.stdout.readline()  # the first model's line: the second one's games have begun
    assert first.endswith(f"{paths[0]}\n"), process.stderr.read()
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


def test_a_huge_episodes_is_refused_in_one_line_before_playing(run_here):
    for episodes in (100_000_000_000, 10_000_001):  # one past side_by_side.MAX_EPISODES
        refused = run_here("bot_6_dqn.py", "--episodes", episodes, "--max-steps", 1)
        assert refused.returncode == 1 and refused.stdout == "" and "Traceback" not in refused.stderr
        assert refused.stderr.strip().splitlines()[-1] == (
            f"error: --episodes {episodes}: one run plays at most 10,000,000 games (it keeps the score of each); "
            "play them as several runs, their --seed 16 or more apart")


def test_the_games_to_come_take_no_memory():
    """What Games keeps grows with the slots and the games ended, not with the games to come."""
    tracemalloc.start()
    try:
        games = side_by_side.Games("SpaceInvaders-v0", "average", 10_000_000, 0, 2, max_steps=2)
        for _ in range(4):
            games.step([0] * len(games.active))
        size, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000 and len(games.scores()) == 4
    games.close()


def test_a_games_file_is_refused_where_record_would_be(run_here, untrained, tmp_path, monkeypatch):
    """A new file in a missing folder, under a file, with no name, in a read-only folder: refused in
    one line before any game, none of which says a file was kept, and no folder made."""
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    read_only = tmp_path / "read-only"
    read_only.mkdir()
    mkstemp = tempfile.mkstemp

    def refusing(*args, dir=None, **kwargs):  # root writes in a chmod-ed folder: the folder's refusal is made up
        if dir == str(read_only):
            raise OSError(errno.EROFS, "Read-only file system")
        return mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", refusing)
    command = ["--model", untrained, "--episodes", 1, "--max-steps", 5, "--threads", 1]
    for path, message in ((tmp_path / "missing" / "games.safetensors",
                           f": the folder {tmp_path / 'missing'} does not exist; create it first"),
                          (blocked / "games.safetensors", f": {blocked} is a file, not a folder"),
                          ("", "'' names no file: give the path of a file"),
                          (read_only / "games.safetensors", "(Read-only file system)")):
        refused = run_here("bot_6_dqn.py", *command, "--games-file", path)
        assert refused.returncode == 1 and refused.stdout == "" and "Traceback" not in refused.stderr
        last = refused.stderr.strip().splitlines()[-1]
        assert last.startswith(f"error: --games-file {path}") and message in last and "kept" not in last, last
    assert not (tmp_path / "missing").exists() and os.listdir(read_only) == []


def test_what_is_not_a_games_file_is_refused_without_asking_to_delete_it(untrained, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    for path, message in ((os.devnull, "is not a file: give the path of a new file"),
                          (str(folder), "is not a file: give the path of a new file"),
                          (str(tmp_path / "junk.safetensors"), "is not a file of games in progress"),
                          (untrained, "is not a file of games in progress (no bot6-games-in-progress-v3")):
        with pytest.raises(bot_common.UserError) as refused:
            games_file.GamesFile(path, {"seed": 1})
        assert message in str(refused.value) and "delete" not in str(refused.value)
    assert os.path.exists(untrained) and folder.is_dir()


def test_files_of_an_older_bot_6_are_refused_with_a_word_to_delete_them(run_here, untrained, tmp_path):
    from safetensors.numpy import save_file

    for version in ("v1", "v2"):
        path = str(tmp_path / f"{version}.safetensors")
        save_file({"frames": np.zeros((2, 4, 84, 84), np.uint8), "emulator.0": np.zeros(10, np.uint8)}, path,
                  metadata={"format": f"bot6-games-in-progress-{version}", "identity": "{}", "finished": "[]",
                            "seconds": "1.0"})
        refused = run_here("bot_6_dqn.py", "--model", untrained, "--episodes", 1, "--games-file", path)
        assert refused.returncode == 1 and refused.stdout == "" and "Traceback" not in refused.stderr
        assert refused.stderr.strip().splitlines()[-1] == (
            f"error: --games-file {path} was written by an older bot_6 (bot6-games-in-progress-{version}), "
            "whose files this one does not read: delete it to play the games from the start")
        assert os.path.exists(path)


def test_a_damaged_games_file_is_refused_in_one_line(untrained, tmp_path):
    from safetensors import safe_open
    from safetensors.numpy import save_file

    network, path, identity = atari_model.load_model(untrained), str(tmp_path / "games.safetensors"), {"seed": 3}
    with pytest.raises(games_file.Stopped):
        bot_6_dqn.play(network, 2, 3, max_steps=50, kept_games=stop_at(games_file.GamesFile(path, identity), 10))
    with safe_open(path, framework="np") as f:
        metadata, arrays = f.metadata(), {key: f.get_tensor(key) for key in f.keys()}
    play = json.loads(metadata["play"])
    del play["fingerprint"]
    save_file(arrays, path, metadata=dict(metadata, play=json.dumps(play)))
    with pytest.raises(bot_common.UserError, match=r"is damaged \(it lacks fingerprint\): delete it"):
        games_file.GamesFile(path, identity)
    save_file({"actions": arrays["actions"].astype(np.int64)}, path, metadata=metadata)
    with pytest.raises(bot_common.UserError, match=r"is damaged \(its actions are int64 .*\): delete it"):
        games_file.GamesFile(path, identity)
    save_file(arrays, path, metadata=dict(metadata, play=json.dumps(dict(play, fingerprint="", rng={"state": 1}))))
    with pytest.raises(bot_common.UserError, match="did not come to the games it kept"):
        bot_6_dqn.play(network, 2, 3, max_steps=50, kept_games=games_file.GamesFile(path, identity))


def test_a_games_file_that_cannot_be_written_is_refused_and_says_what_is_kept(untrained, tmp_path, monkeypatch):
    from safetensors import SafetensorError

    network, path, identity = atari_model.load_model(untrained), str(tmp_path / "games.safetensors"), {"seed": 3}
    games = dict(episodes=2, seed=3, epsilon=0.5, max_steps=100)

    def full_disk(*args, **kwargs):  # safetensors reports the disk's error in its own exception
        raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, '
                              'message: "No space left on device" })')

    with monkeypatch.context() as patch:  # a new file on a full disk: there was none before to keep
        patch.setattr("safetensors.numpy.save_file", full_disk)
        with pytest.raises(bot_common.UserError) as refused:
            bot_6_dqn.play(network, **games, kept_games=stop_at(games_file.GamesFile(path, identity), 10))
    assert str(refused.value).endswith("could not be written (No space left on device); the games so far are not kept")
    assert not os.path.exists(path)

    with pytest.raises(games_file.Stopped):
        bot_6_dqn.play(network, **games, kept_games=stop_at(games_file.GamesFile(path, identity), 40))
    before = open(path, "rb").read()

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    with monkeypatch.context() as patch:  # a read-only folder: found when the file is opened
        patch.setattr(tempfile, "mkstemp", read_only)
        with pytest.raises(bot_common.UserError, match=r"cannot be written again \(Read-only file system\)"):
            games_file.GamesFile(path, identity)

    kept_games = games_file.GamesFile(path, identity)
    monkeypatch.setattr("safetensors.numpy.save_file", full_disk)
    with pytest.raises(bot_common.UserError, match=r"could not be written \(No space left on device\); the file"):
        bot_6_dqn.play(network, **games, kept_games=stop_at(kept_games, 10))
    assert open(path, "rb").read() == before  # the file there before is whole
