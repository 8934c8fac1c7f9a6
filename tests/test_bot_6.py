"""bot_6: preprocessing, the networks, play with the shipped model, bad model files, comparing models."""

import os
import pickle
import platform
import re

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import atari_model
import bot_6_compare
import bot_6_dqn
from conftest import ROOT

SHIPPED = os.path.join(ROOT, "models", "SpaceInvaders-v0.safetensors")
REWARD = re.compile(r"^Reward: (\d+)$")
SPEED = re.compile(r"^Played (\d+) frames in \d+\.\d s: \d+ frames/s, (bf16 autocast|float32)$")


def play_lines(result, games):
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    scores = [int(REWARD.match(line).group(1)) for line in lines[:games]]
    assert lines[games] == "Average reward: %.2f" % (sum(scores) / games)
    assert SPEED.match(lines[games + 1])
    assert len(lines) == games + 2
    return scores, lines


def test_preprocessing_shapes_and_dtypes():
    frame = np.random.default_rng(0).integers(0, 256, (210, 160, 3), dtype=np.uint8)
    small = atari_model.preprocess(frame)
    assert small.shape == (84, 84) and small.dtype == np.uint8
    stack = atari_model.FrameStack(2)
    stack.reset(0, small)
    stack.reset(1, np.zeros((84, 84), np.uint8))
    assert (stack.frames[0] == small).all()
    new = np.stack([np.full((84, 84), 7, np.uint8), np.full((84, 84), 9, np.uint8)])
    stack.push(new, np.array([True, False]))
    assert (stack.frames[0, :3] == small).all() and (stack.frames[0, 3] == 7).all()
    assert (stack.frames[1] == 0).all()
    network = atari_model.QNetwork(6, 5)
    out = network(torch.from_numpy(stack.frames))
    assert out.shape == (2, 6, 5) and network.q_values(torch.from_numpy(stack.frames)).shape == (2, 6)


def test_shipped_model_plays_a_capped_game(run):
    result = run("bot_6_dqn.py", "--episodes", 2, "--max-steps", 150)
    play_lines(result, 2)


def test_shipped_model_card_is_true():
    """The card names the network in the file, and the preprocessing that play gives it: the
    colour conversion and the resizing it names, done with OpenCV here, are what preprocess()
    does; the stack begins as it says; the screen it names is the one make_env shows."""
    import cv2

    card = atari_model.read_card(SHIPPED)
    network = atari_model.load_model(SHIPPED)
    assert card["env"] == "SpaceInvaders-v0"
    assert card["network"] == network.config()
    said = card["preprocessing"]
    assert set(said) == {"frame_size", "stack", "colour", "resize", "stack_start", "screen"}
    named = lambda text: getattr(cv2, re.fullmatch(r".*\bcv2\.(\w+)\)?", text).group(1))
    frame = np.random.default_rng(0).integers(0, 256, (210, 160, 3), dtype=np.uint8)
    by_card = cv2.resize(cv2.cvtColor(frame, named(said["colour"])), (said["frame_size"], said["frame_size"]),
                         interpolation=named(said["resize"]))
    small = atari_model.preprocess(frame)
    assert np.array_equal(small, by_card)
    stack = atari_model.FrameStack(1)
    stack.reset(0, small)
    assert said["stack_start"] == "first frame repeated" and stack.frames.shape[1] == said["stack"]
    assert all(np.array_equal(stack.frames[0, k], small) for k in range(said["stack"]))
    env = atari_model.make_env(card["env"], network.screen)
    averaged = env.unwrapped.ale.getBool("color_averaging")
    env.close()
    assert said["screen"] == atari_model.SCREENS["average" if averaged else "last"]
    assert card["trained_frames"] > 0 and card["training_hours"] > 0


def test_averaged_screen_changes_the_picture_not_the_game():
    """The averaged screen shows SpaceInvaders' lasers, drawn on alternate frames only, on every
    screen; the game (rewards, lives, frames, its end) is the plain environment's."""
    envs = {screen: atari_model.make_env("SpaceInvaders-v0", screen) for screen in ("average", "last")}
    actions = np.random.default_rng(0).integers(6, size=400)
    seen = {}
    for screen, env in envs.items():
        obs, info = env.reset(seed=5)
        steps = []
        for action in actions:
            obs, reward, terminated, truncated, info = env.step(int(action))
            steps.append((obs, reward, terminated, truncated, info["lives"], info["episode_frame_number"]))
            if terminated or truncated:
                break
        env.close()
        seen[screen] = steps
    assert [s[1:] for s in seen["average"]] == [s[1:] for s in seen["last"]]
    assert any(s[1] > 0 for s in seen["last"])  # the random player did score
    assert sum((a[0] != b[0]).any() for a, b in zip(seen["average"], seen["last"])) > len(actions) // 2
    # one frame per step: the averaged screen lights exactly the pixels lit in either of the last
    # two frames, and the lasers come and go on the plain one
    frames = {}
    for screen in ("average", "last"):
        env = atari_model.make_env("SpaceInvaders-v0", screen, frameskip=1)
        env.reset(seed=5)
        frames[screen] = np.array([env.step(int(action))[0] for action in actions[:200]]).any(axis=-1)
        env.close()
    lit, lit_before = frames["last"][1:], frames["last"][:-1]
    assert np.array_equal(frames["average"][1:], lit | lit_before)
    assert (lit != lit_before).any(axis=(1, 2)).mean() > 0.25
    with pytest.raises(atari_model.bot_common.UserError, match="not an Atari game"):
        atari_model.make_env("FrozenLake-v1", "average")


def test_model_files_keep_their_screen(run_here, tmp_path):
    network = atari_model.QNetwork(6, 5, screen="average")
    path = str(tmp_path / "average.safetensors")
    atari_model.save_model(network, path, {"env": "SpaceInvaders-v0"})
    assert atari_model.load_model(path).screen == "average"
    assert atari_model.read_card(path)["preprocessing"]["screen"] == atari_model.SCREENS["average"]
    tensors = {k: v.contiguous() for k, v in network.state_dict().items()}
    older = str(tmp_path / "older.safetensors")  # written before the screen was recorded
    save_file(tensors, older, metadata={"format": atari_model.FORMAT, "network": '{"n_actions": 6, "n_quantiles": 5}'})
    assert atari_model.load_model(older).screen == "last"
    odd = str(tmp_path / "odd.safetensors")
    save_file(tensors, odd, metadata={"format": atari_model.FORMAT, "screen": "blurred",
                                      "network": '{"n_actions": 6, "n_quantiles": 5}'})
    with pytest.raises(atari_model.ModelError, match="no valid network description"):
        atari_model.load_model(odd)
    refused = run_here("bot_6_dqn.py", "--model", path, "--screen", "last", "--save-score")
    assert refused.returncode == 2 and "--save-score" in refused.stderr.strip().splitlines()[-1]
    # by default a network sees the screen it was trained on; --screen last shows it another (the
    # video holds the screens the network was shown)
    shown, seen = {}, {}
    for screen in ("model", "average", "last"):
        video = tmp_path / f"{screen}.mp4"
        played = run_here("bot_6_dqn.py", "--model", path, "--screen", screen, "--episodes", 1, "--max-steps", 60,
                          "--epsilon", 0, "--record", video)
        shown[screen], seen[screen] = play_lines(played, 1)[1][:-1], video_frames(video)  # the timing line aside
        assert len(seen[screen]) == 61
    assert shown["model"] == shown["average"]
    assert all(np.array_equal(a, b) for a, b in zip(seen["model"], seen["average"]))
    assert sum(not np.array_equal(a, b) for a, b in zip(seen["model"], seen["last"])) > 10
    not_atari = run_here("bot_6_dqn.py", "--env", "FrozenLake-v1", "--model", path, "--episodes", 1)
    assert not_atari.returncode == 1 and "not an Atari game" in not_atari.stderr.strip().splitlines()[-1]


def video_frames(path):
    """Every frame of a video, as OpenCV decodes it (BGR)."""
    import cv2

    capture, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


def test_same_seed_same_play_another_seed_other_games(run_here, tmp_path):
    """The scores and the emulator frames (sticky actions and 2-4 frames a step are random) of two
    games: the same for the same --seed, others for another. Played by a cheap network: the seed
    reaches the games the same way whatever the network."""
    model = tmp_path / "m.safetensors"
    torch.manual_seed(0)
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="average"), str(model), {"env": "SpaceInvaders-v0"})

    def games(seed):
        scores, lines = play_lines(run_here("bot_6_dqn.py", "--model", model, "--episodes", 2, "--max-steps", 50,
                                            "--epsilon", 0.1, "--seed", seed), 2)
        return scores, int(SPEED.match(lines[-1]).group(1))

    first = games(1)
    assert games(1) == first
    assert games(2) != first


def test_record_video(run_here, tmp_path):
    import cv2

    video = tmp_path / "game.mp4"
    result = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 60, "--record", video)
    play_lines(result, 1)
    assert f"video of the first game written to {video}" in result.stderr
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 61  # the first frame and one per step
    assert (capture.get(cv2.CAP_PROP_FRAME_WIDTH), capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (160, 210)


class Exploit:
    """Unpickling this would create the file `path`: proof that a loader executed the file."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def bad_models(tmp_path):
    good = open(SHIPPED, "rb").read()
    (tmp_path / "truncated.safetensors").write_bytes(good[: len(good) // 2])
    (tmp_path / "random.safetensors").write_bytes(np.random.default_rng(0).bytes(5000))
    marker = tmp_path / "executed"
    with open(tmp_path / "pickled.safetensors", "wb") as f:
        pickle.dump({"weights": Exploit(str(marker))}, f)
    save_file({"w": torch.zeros(3)}, str(tmp_path / "foreign.safetensors"))
    network = atari_model.QNetwork(6, 3)
    tensors = {k: v.contiguous() for k, v in network.state_dict().items()}
    tensors["head.weight"] = torch.zeros(7, 512)
    save_file(tensors, str(tmp_path / "shapes.safetensors"),
              metadata={"format": atari_model.FORMAT, "network": '{"n_actions": 6, "n_quantiles": 3}'})
    save_file(tensors, str(tmp_path / "undescribed.safetensors"),  # neither quantiles nor atoms
              metadata={"format": atari_model.FORMAT, "network": '{"n_actions": 6}'})
    return marker


@pytest.mark.parametrize("name,message", [
    ("missing", "not found"), ("truncated", "not a readable safetensors model"),
    ("random", "not a readable safetensors model"), ("pickled", "not a readable safetensors model"),
    ("foreign", f"not a {atari_model.FORMAT} model"), ("shapes", "do not match the network"),
    ("undescribed", "no valid network description")])
def test_bad_model_files(run_here, tmp_path, name, message):
    marker = bad_models(tmp_path)
    path = tmp_path / f"{name}.safetensors"
    result = run_here("bot_6_dqn.py", "--episodes", 1, "--model", path)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and str(path) in last and message in last
    assert "bot_6_train.py" in last  # says what to do
    assert not marker.exists()


def test_bad_options(run_here):
    for args in (["--episodes", "0"], ["--record", "x.png"], ["--env", "Nope-v0"], ["--seed", "-1"]):
        result = run_here("bot_6_dqn.py", *args)
        assert result.returncode != 0 and "Traceback" not in result.stderr
        assert "error" in result.stderr.strip().splitlines()[-1]
    for args, message in ((["--steps", "0"], "--steps"), (["--export", "--average", "2"], "not allowed with")):
        result = run_here("bot_6_train.py", *args)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert message in result.stderr.strip().splitlines()[-1]


def test_save_score_writes_the_card(run_here, tmp_path):
    model = tmp_path / "m.safetensors"
    torch.manual_seed(0)  # an untrained network: whole games in seconds, a card of its own to write
    atari_model.save_model(atari_model.QNetwork(6, 5), str(model), {"env": "SpaceInvaders-v0"})
    result = run_here("bot_6_dqn.py", "--model", model, "--episodes", 2, "--epsilon", 0.5, "--save-score")
    scores, _ = play_lines(result, 2)
    score = atari_model.read_card(str(model))["score"]
    assert score["games"] == 2 and score["mean"] == pytest.approx(np.mean(scores))
    assert score["env"] == "SpaceInvaders-v0" and score["epsilon"] == 0.5
    assert score["arithmetic"] == SPEED.match(result.stdout.splitlines()[-1]).group(2)  # as the games were played


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_gpu(run_here):
    for script in ("bot_6_dqn.py", "bot_6_train.py"):
        result = run_here(script, "--device", "cuda", *(["--out", "/nonexistent/x"] if "train" in script else []))
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines()[-1] == \
            "error: --device cuda was asked for, but torch sees no CUDA GPU"


LEADS = re.compile(r"^  1\. leads (\d+)\. by (-?\d+\.\d)(?: ± (\d+\.\d): -?\d+\.\d standard errors of the difference|"
                   r": every game of each scored alike, so there is no standard error to weigh it by)$")
RANKED = re.compile(r"^ *(\d+)\. +(\d+\.\d) ± +\d+\.\d  \(std \d+\.\d, min \d+, max \d+\)  (\S+)$")


def test_compare_ranks_the_candidates(run_here, tmp_path):
    """bot_6_compare plays every model on the same games and ranks them by mean score."""
    copy, untrained = tmp_path / "copy.safetensors", tmp_path / "untrained.safetensors"
    atari_model.copy_model(SHIPPED, str(copy))
    torch.manual_seed(0)
    atari_model.save_model(atari_model.QNetwork(6, 50), str(untrained), {"env": "SpaceInvaders-v0"})
    result = run_here("bot_6_compare.py", untrained, SHIPPED, copy, "--episodes", 2, "--max-steps", 200,
                 "--epsilon", 0, "--threads", 1)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 9 and lines[3].startswith("Ranking, 2 games each on seed 1000")
    ranking = [RANKED.match(line).groups() for line in lines[4:7]]
    assert [int(place) for place, _, _ in ranking] == [1, 2, 3]
    means = {model: float(mean) for _, mean, model in ranking}
    assert list(means.values()) == sorted(means.values(), reverse=True)
    assert means[SHIPPED] == means[str(copy)]  # the same network on the same seeds: the same games
    assert means[SHIPPED] > means[str(untrained)]  # a trained network beats an untrained one
    assert [line.split()[-1] for line in lines[:3]] == [str(untrained), SHIPPED, str(copy)]  # in the order given
    leads = [LEADS.match(line).groups() for line in lines[7:]]
    assert [place for place, _, _ in leads] == ["2", "3"]
    first, last = float(ranking[0][1]), float(ranking[2][1])
    assert abs(float(leads[1][1]) - (first - last)) < 0.11 and float(leads[1][2] or 0) >= 0
    assert float(leads[0][1]) == 0.0  # the shipped network and its copy tie


def test_lead_over_another_network_in_standard_errors():
    """The gap between two means and its standard error, as the shipped network's choice used them."""
    difference, se, ratio = bot_6_compare.lead({"mean": 1545.3, "se": 61.9}, {"mean": 1489.5, "se": 52.0})
    assert round(difference, 1) == 55.8 and round(se, 1) == 80.8 and round(ratio, 2) == 0.69
    tie = bot_6_compare.lead_line(2, {"mean": 9.0, "se": 0.0}, {"mean": 5.0, "se": 0.0})
    assert bot_6_compare.lead({"mean": 9.0, "se": 0.0}, {"mean": 5.0, "se": 0.0})[2] is None  # no inf
    assert tie == "  1. leads 2. by 4.0: every game of each scored alike, so there is no standard error to weigh it by"


def test_compare_checks_every_file_first(run_here, tmp_path):
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(b"not a model")
    result = run_here("bot_6_compare.py", SHIPPED, broken, "--episodes", 2, "--threads", 1)
    assert result.returncode == 1 and result.stdout == ""  # no game played before the error
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and "broken.safetensors" in result.stderr
    assert "Traceback" not in result.stderr
    folder = tmp_path / "evaluated"
    folder.mkdir()
    for path, message in ((tmp_path / "missing.safetensors", "not found: train one"), (folder, "is a folder"),
                          (folder / "step-*.safetensors", "not found (no file matched the pattern)")):
        for progress in ([], ["--games-file", tmp_path / "games.safetensors"]):
            result = run_here("bot_6_compare.py", SHIPPED, path, "--episodes", 2, "--threads", 1, *progress)
            assert result.returncode == 1 and result.stdout == "" and "Traceback" not in result.stderr
            assert result.stderr.strip() == f"error: model file {path} {message}" or \
                result.stderr.strip().startswith(f"error: model file {path} {message}")
    one_game = run_here("bot_6_compare.py", SHIPPED, "--episodes", 1)
    assert one_game.returncode == 2 and "at least 2 games" in one_game.stderr.strip().splitlines()[-1]


def test_first_format_models_still_load(tmp_path):
    """Files written before categorical heads existed (format v1, quantile heads) load as before."""
    network = atari_model.QNetwork(6, 5)
    path = str(tmp_path / "v1.safetensors")
    tensors = {k: v.contiguous() for k, v in network.state_dict().items()}
    save_file(tensors, path,
              metadata={"format": "spaceinvaders-qrdqn-v1", "network": '{"n_actions": 6, "n_quantiles": 5}'})
    assert atari_model.load_model(path).config() == {"n_actions": 6, "n_quantiles": 5}


def test_implicit_quantile_network_saves_loads_and_plays(run_here, tmp_path):
    """IQN: quantiles at any fractions given, Q the mean over K evenly spaced ones; bot_6 plays it from its file."""
    torch.manual_seed(0)
    network = atari_model.ImplicitQuantileNetwork(6, embedding_dim=16, n_act_taus=4, screen="average")
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    taus = torch.tensor([[0.125, 0.375, 0.625, 0.875]]).expand(3, -1)
    quantiles = network(frames, taus)
    assert quantiles.shape == (3, 6, 4)
    assert torch.allclose(network.q_values(frames), quantiles.mean(dim=2))  # K = 4 midpoints: these fractions
    assert not torch.allclose(network(frames, taus[:, :1])[..., 0], network(frames, taus[:, 3:])[..., 0])
    drawn = network.fractions(5, 7)
    assert drawn.shape == (5, 7) and ((0 <= drawn) & (drawn < 1)).all()
    path = str(tmp_path / "iqn.safetensors")
    atari_model.save_model(network, path, {"env": "SpaceInvaders-v0"})
    loaded = atari_model.load_model(path)
    assert isinstance(loaded, atari_model.ImplicitQuantileNetwork) and loaded.screen == "average"
    assert loaded.config() == {"n_actions": 6, "head": "iqn", "embedding_dim": 16, "n_act_taus": 4}
    assert atari_model.read_card(path)["network"] == loaded.config()
    assert torch.equal(loaded.q_values(frames), network.q_values(frames))
    play_lines(run_here("bot_6_dqn.py", "--model", path, "--episodes", 1, "--max-steps", 50), 1)
    fixed = atari_model.QNetwork(6, 4)  # QR-DQN: its fractions are fixed, (2i + 1) / 2N
    assert torch.equal(fixed.fractions(2), torch.tensor([[0.125, 0.375, 0.625, 0.875]] * 2))


@pytest.mark.parametrize("head", ["qr", "iqn"])
def test_impala_torso_for_either_head(head, tmp_path):
    """IMPALA's residual torso gives 32 x 11 x 11 features to either head; its file names it and loads back."""
    torch.manual_seed(0)
    config = {"n_actions": 6, "n_quantiles": 4} if head == "qr" else {"n_actions": 6, "head": "iqn", "embedding_dim": 16, "n_act_taus": 4}
    network = atari_model.network_from_config(dict(config, torso="impala"), screen="average")
    features = network.torso[:-2] if head == "qr" else network.torso  # the QR torso ends in its 512-unit layer
    frames = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    assert features(atari_model.as_input(frames)).shape == (2, 3872)
    convolutions = [m for m in network.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convolutions) == 15 and all(c.kernel_size == (3, 3) for c in convolutions)
    block = next(m for m in network.modules() if isinstance(m, atari_model.ResidualBlock))
    x = torch.randn(1, block.conv1.in_channels, 5, 5)
    torch.nn.init.zeros_(block.conv2.weight), torch.nn.init.zeros_(block.conv2.bias)
    assert torch.equal(block(x), x)  # the skip connection: a block whose last convolution is zero passes x on
    assert network.config() == dict(config, torso="impala")
    path = str(tmp_path / "impala.safetensors")
    atari_model.save_model(network, path, {"env": "SpaceInvaders-v0"})
    loaded = atari_model.load_model(path)
    assert loaded.config() == dict(config, torso="impala")
    assert torch.equal(loaded.q_values(frames), network.q_values(frames))
    nature = atari_model.network_from_config(config)  # files that name no torso hold the Nature one
    assert "torso" not in nature.config() and len([m for m in nature.modules() if isinstance(m, torch.nn.Conv2d)]) == 3
    with pytest.raises(ValueError, match="unknown torso"):
        atari_model.network_from_config(dict(config, torso="resnet50"))


def test_pooled_impala_torso_max_pools_the_last_maps_to_6x6(tmp_path):
    """impala-pooled: the same weights as IMPALA's torso, its 32 maps of 11x11 max-pooled to 6x6
    (windows of 2 or 3 cells) before the head: 1152 features; its file names it and loads back."""
    torch.manual_seed(0)
    config = {"n_actions": 6, "head": "iqn", "embedding_dim": 16, "n_act_taus": 4}
    full = atari_model.network_from_config(dict(config, torso="impala"))
    pooled = atari_model.network_from_config(dict(config, torso="impala-pooled"))
    with torch.no_grad():  # same parameter names, shapes differ only where the head meets 1152 features
        for name, weight in full.torso.state_dict().items():
            pooled.torso.state_dict()[name].copy_(weight)
    frames = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    maps = full.torso(atari_model.as_input(frames)).reshape(2, 32, 11, 11)
    features = pooled.torso(atari_model.as_input(frames))
    assert features.shape == (2, 1152)
    assert torch.equal(features, torch.nn.functional.adaptive_max_pool2d(maps, 6).flatten(1))
    assert pooled.hidden.in_features == 1152 and full.hidden.in_features == 3872
    path = str(tmp_path / "pooled.safetensors")
    atari_model.save_model(pooled, path, {"env": "SpaceInvaders-v0"})
    loaded = atari_model.load_model(path)
    assert loaded.config() == dict(config, torso="impala-pooled")
    assert torch.equal(loaded.q_values(frames), pooled.q_values(frames))


def test_the_progress_of_the_games_counts_every_frame(tmp_path, capsys):
    """on_frames reports each step's emulator frames, which add up to what play() returns; the bar
    shows the games finished, their mean and the frames so far, and the report lines stay on stdout."""
    import io

    import bot_6_dqn

    network = atari_model.load_model(SHIPPED)
    counted = []
    scores, frames = bot_6_dqn.play(network, 3, seed=0, max_steps=60, on_frames=counted.append)
    assert sum(counted) == frames and len(counted) == 60 and min(counted) > 0
    shown = io.StringIO()
    with bot_6_dqn.GamesBar(3, file=shown, delay=0) as bar:
        again, _ = bot_6_dqn.play(network, 3, seed=0, max_steps=60, on_game_end=bar.game_ended,
                                  on_frames=bar.update)
    assert again == scores
    assert capsys.readouterr().out.splitlines() == ["Reward: %d" % score for score in scores]
    text = shown.getvalue()
    assert "3/3 games" in text and f"mean={np.mean(scores):.1f}" in text and bar.frames == frames


def test_record_refuses_what_it_could_not_write_before_playing(run_here, tmp_path):
    for path, message in ((tmp_path, "is a folder"), (tmp_path / "missing" / "game.gif", "does not exist"),
                          (tmp_path / "game.webm", "needs a path ending in")):
        if path == tmp_path:
            path = tmp_path / "folder.gif"
            path.mkdir()
        refused = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 5, "--record", path)
        assert refused.returncode == 2 and message in refused.stderr.strip().splitlines()[-1]
        assert refused.stdout == ""  # refused before any game
    assert not (tmp_path / "missing").exists()


def test_compare_refuses_a_model_given_twice(run_here):
    refused = run_here("bot_6_compare.py", SHIPPED, os.path.join(ROOT, "models", ".", "SpaceInvaders-v0.safetensors"))
    assert refused.returncode == 2 and "is given twice" in refused.stderr.strip().splitlines()[-1]


def test_show_values_draws_the_predictions_beside_the_screen(run_here, tmp_path):
    """--show-values: each video frame is the screen, enlarged, and a panel of the quantiles of
    every action; the games are those of a plain --record."""
    import cv2

    import value_panel

    video = tmp_path / "values.mp4"
    shown = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 20, "--record", video, "--show-values")
    plain = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 20)
    assert play_lines(shown, 1)[0] == play_lines(plain, 1)[0]
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 21
    assert (capture.get(cv2.CAP_PROP_FRAME_WIDTH), capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (
        160 * value_panel.SCALE + value_panel.PANEL_WIDTH, 210 * value_panel.SCALE)
    refused = run_here("bot_6_dqn.py", "--show-values")
    assert refused.returncode == 2 and "give --record PATH too" in refused.stderr.strip().splitlines()[-1]


def test_the_panel_marks_the_action_taken_and_each_mean():
    import value_panel

    quantiles = np.stack([np.linspace(-1, 1, 8) + a for a in range(6)])  # action a's mean is a
    names = ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
    screen = np.zeros((210, 160, 3), np.uint8)
    frame = value_panel.draw(screen, quantiles, 4, names, value_panel.value_range([(quantiles, 4)]))
    panel = frame[:, 160 * value_panel.SCALE:]
    assert panel.shape == (210 * value_panel.SCALE, value_panel.PANEL_WIDTH, 3)
    chosen = np.all(panel == value_panel.CHOSEN, axis=2)
    rows = np.flatnonzero(chosen.any(axis=1))
    top, row = value_panel.TOP, (panel.shape[0] - value_panel.TOP - value_panel.BOTTOM) // 6
    assert rows.min() >= top + 4 * row and rows.max() <= top + 5 * row  # only action 4's row is framed
    means = [np.flatnonzero(np.all(panel[top + a * row + row // 2] == value_panel.MEAN, axis=1)).mean()
             for a in range(6)]
    assert means == sorted(means)  # higher means further right


def cpu_flags():
    """The CPU's feature flags, from /proc/cpuinfo (Linux); None elsewhere."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(line.split(":", 1)[1].split()) for line in f if line.startswith("flags")), None)
    except OSError:
        return None


def test_precision_is_bf16_where_fast_and_games_run_side_by_side(run_here, tmp_path, monkeypatch):
    """--precision auto: bf16 where the CPU is fast at it (what torch's oneDNN finds, faked here
    both ways) and two or more games share a forward pass; float32 for one game alone, and
    everywhere with --precision fp32; --precision bf16 refused where bf16 would be emulated. The
    finding itself agrees with the CPU's flags where they settle it."""
    model = tmp_path / "m.safetensors"
    atari_model.save_model(atari_model.QNetwork(6, 5), str(model), {"env": "SpaceInvaders-v0"})

    def arithmetic(*args):
        result = run_here("bot_6_dqn.py", "--model", model, "--device", "cpu", "--max-steps", 10, *args)
        assert result.returncode == 0, result.stderr
        return SPEED.match(result.stdout.splitlines()[-1]).group(2)

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True)
    assert arithmetic("--episodes", 2) == "bf16 autocast"
    assert arithmetic("--episodes", 1) == "float32"
    assert arithmetic("--episodes", 2, "--precision", "fp32") == "float32"
    assert arithmetic("--episodes", 1, "--precision", "bf16") == "bf16 autocast"
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    assert arithmetic("--episodes", 2) == "float32"
    refused = run_here("bot_6_dqn.py", "--model", model, "--device", "cpu", "--episodes", 2, "--precision", "bf16")
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert "no fast bf16 arithmetic" in refused.stderr.strip().splitlines()[-1]
    monkeypatch.undo()
    fast, flags = atari_model.use_bf16("auto", torch.device("cpu")), cpu_flags()
    if flags is not None and {"amx_bf16", "avx512_bf16"} & flags:
        assert fast
    if flags is not None and platform.machine() == "x86_64" and not any(
            flag.startswith(("avx512", "amx", "avx_ne_convert")) for flag in flags):
        assert not fast  # AVX2 only: bf16 would be emulated, slower than float32


def test_bf16_play_chooses_the_float32_actions_on_real_screens():
    """The shipped network on 64 screens of a game, its values computed as play computes them
    (bot_6_dqn.predict_quantiles: the quantiles in bf16 autocast, their mean in float32): they stay
    within a few hundredths of float32's (measured: 0.010 at most, in clipped rewards) and it picks
    the same action on nearly every screen (measured: 64 of 64; where the two best actions lie
    closer than bf16's rounding, either may win)."""
    network = atari_model.load_model(SHIPPED)
    env = atari_model.make_env("SpaceInvaders-v0", network.screen)
    obs, _ = env.reset(seed=3)
    stack, states = atari_model.FrameStack(1), []
    stack.reset(0, atari_model.preprocess(obs))
    for action in np.random.default_rng(3).integers(6, size=64):
        obs, _, terminated, truncated, _ = env.step(int(action))
        stack.append(0, atari_model.preprocess(obs))
        states.append(stack.frames[0].copy())
    env.close()
    states = torch.from_numpy(np.stack(states))
    exact = bot_6_dqn.predict_quantiles(network, states).mean(dim=2)
    rounded = bot_6_dqn.predict_quantiles(network, states, bf16=True).mean(dim=2)
    assert (rounded - exact).abs().max() < 0.05
    assert (rounded.argmax(1) == exact.argmax(1)).float().mean() > 0.9


@pytest.mark.parametrize("extension", [".gif", ".avi", ".mp4"])
def test_a_video_the_disk_cannot_hold_is_refused_and_the_older_one_kept(tmp_path, extension):
    """A full disk, as a limit on the size of the files the process writes (RLIMIT_FSIZE): OpenCV's
    writers fail without a word, so the video is read back before it takes the name."""
    import resource
    import signal
    import subprocess
    import sys

    video = tmp_path / f"game{extension}"
    video.write_bytes(b"an older video")

    def full_disk():  # files stop growing at 4 KB; the write then fails instead of killing the process
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.RLIM_INFINITY))

    refused = subprocess.run([sys.executable, "bot_6_dqn.py", "--episodes", "1", "--max-steps", "40", "--threads",
                              "1", "--record", str(video)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                             preexec_fn=full_disk, errors="replace")
    assert refused.returncode == 1 and "Traceback" not in refused.stderr, refused.stderr
    last = refused.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: --record {video} could not be written") and "written to" not in refused.stderr
    assert video.read_bytes() == b"an older video"
    assert [p.name for p in tmp_path.iterdir()] == [video.name]  # no temporary file left behind


@pytest.mark.parametrize("after", [1.5, 6.0])
def test_ctrl_c_ends_play_in_one_line(tmp_path, after):
    """Ctrl-C while torch loads, or during the games without a games file: one line, exit 130."""
    import signal
    import subprocess
    import sys
    import time

    process = subprocess.Popen([sys.executable, "bot_6_dqn.py", "--episodes", "2", "--threads", "1"], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(after)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130 and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1] in (
        "error: interrupted while loading, before anything began",
        "error: interrupted: the games so far are not kept (--games-file PATH keeps them, to go on from)")


def test_save_score_refuses_capped_games_and_another_game(run_here, tmp_path):
    capped = run_here("bot_6_dqn.py", "--max-steps", 100, "--save-score")
    assert capped.returncode == 2 and "whole games: leave out --max-steps" in capped.stderr.strip().splitlines()[-1]
    other = run_here("bot_6_dqn.py", "--env", "Pong-v0", "--save-score", "--episodes", 1)
    assert other.returncode == 1 and other.stdout == ""
    assert other.stderr.strip().splitlines()[-1] == ("error: --save-score records the model's score on "
                                                     "SpaceInvaders-v0, its own game: leave out --env Pong-v0")


def test_a_model_plays_the_game_its_card_names(run_here, tmp_path):
    """A network trained on Breakout plays Breakout without --env; --env another game says so."""
    torch.manual_seed(0)
    breakout = str(tmp_path / "Breakout-v0.safetensors")
    atari_model.save_model(atari_model.QNetwork(4, 5), breakout, {"env": "Breakout-v0"})
    video = tmp_path / "breakout.mp4"
    played = run_here("bot_6_dqn.py", "--model", breakout, "--episodes", 1, "--max-steps", 30, "--record", video)
    play_lines(played, 1)
    assert "note:" not in played.stderr
    # the game on the screen: the video's first frame is Breakout's first screen, not Space Invaders'
    import cv2

    first = cv2.cvtColor(video_frames(video)[0], cv2.COLOR_BGR2RGB).astype(np.float64)
    apart = {}
    for game in ("Breakout-v0", "SpaceInvaders-v0"):
        env = atari_model.make_env(game, "last")
        apart[game] = np.abs(first - env.reset(seed=1)[0]).mean()
        env.close()
    assert apart["Breakout-v0"] < 5 and apart["SpaceInvaders-v0"] > 20, apart  # video compression aside
    other = run_here("bot_6_dqn.py", "--model", breakout, "--env", "SpaceInvaders-v0", "--episodes", 1)
    assert other.returncode == 1
    assert f"note: {breakout} was trained on Breakout-v0; it plays SpaceInvaders-v0, as --env asks" in other.stderr
    assert other.stderr.strip().splitlines()[-1] == ("error: the model has 4 actions but SpaceInvaders-v0 has 6: "
                                                     "pick its own --env")
    mixed = run_here("bot_6_compare.py", breakout, SHIPPED, "--episodes", 2)
    assert mixed.returncode == 1 and mixed.stderr.strip().splitlines()[-1] == (
        "error: the models were trained on different games (Breakout-v0, SpaceInvaders-v0): pick the one to play "
        "with --env")


def test_fewer_acting_fractions_for_iqn_only(run_here, tmp_path):
    """--n-act-taus K: an IQN network's Q(s, a) from K fractions; a QR-DQN network has none to change."""
    network = bot_6_dqn.show_screen(atari_model.load_model(SHIPPED), "model", 8)
    assert network.n_act_taus == 8 and network.quantiles(torch.zeros(2, 4, 84, 84, dtype=torch.uint8)).shape[2] == 8
    played = run_here("bot_6_dqn.py", "--episodes", 1, "--max-steps", 40, "--n-act-taus", 8)
    assert played.returncode == 0, played.stderr
    qr = tmp_path / "qr.safetensors"
    atari_model.save_model(atari_model.QNetwork(6, 5), str(qr), {"env": "SpaceInvaders-v0"})
    refused = run_here("bot_6_dqn.py", "--model", qr, "--episodes", 1, "--n-act-taus", 8)
    assert refused.returncode == 1 and "--n-act-taus is for IQN networks" in refused.stderr.strip().splitlines()[-1]
