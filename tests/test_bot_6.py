"""bot_6 and bot_6_train: preprocessing, play with the shipped model, bad model files, training."""

import csv
import os
import pickle
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import atari_model
from conftest import ROOT

SHIPPED = os.path.join(ROOT, "models", "SpaceInvaders-v0.safetensors")
REWARD = re.compile(r"^Reward: (\d+)$")
SPEED = re.compile(r"^Played (\d+) frames in \d+\.\d s: \d+ frames/s$")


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
    result = run("bot_6_dqn.py", "--episodes", 2, "--max-steps", 300)
    play_lines(result, 2)


def test_shipped_model_card_is_true():
    card = atari_model.read_card(SHIPPED)
    assert card["env"] == "SpaceInvaders-v0"
    assert card["network"] == atari_model.load_model(SHIPPED).config()
    screen = atari_model.load_model(SHIPPED).screen
    assert card["preprocessing"] == dict(atari_model.PREPROCESSING, screen=atari_model.SCREENS[screen])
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


def test_model_files_keep_their_screen(run, tmp_path):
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
    refused = run("bot_6_dqn.py", "--model", path, "--screen", "last", "--save-score")
    assert refused.returncode == 2 and "--save-score" in refused.stderr.strip().splitlines()[-1]
    # by default a network sees the screen it was trained on
    shown = {screen: run("bot_6_dqn.py", "--model", path, "--screen", screen, "--episodes", 1, "--max-steps", 300,
                         "--epsilon", 0).stdout for screen in ("average", "model")}
    assert shown["model"].splitlines()[:-1] == shown["average"].splitlines()[:-1]  # the timing line aside
    not_atari = run("bot_6_dqn.py", "--env", "FrozenLake-v1", "--model", path, "--episodes", 1)
    assert not_atari.returncode == 1 and "not an Atari game" in not_atari.stderr.strip().splitlines()[-1]


def test_same_seed_same_play(run):
    first = run("bot_6_dqn.py", "--episodes", 2, "--max-steps", 200, "--seed", 1).stdout.splitlines()[:-1]
    again = run("bot_6_dqn.py", "--episodes", 2, "--max-steps", 200, "--seed", 1).stdout.splitlines()[:-1]
    assert first == again


def test_record_video(run, tmp_path):
    import cv2

    video = tmp_path / "game.mp4"
    result = run("bot_6_dqn.py", "--episodes", 1, "--max-steps", 60, "--record", video)
    play_lines(result, 1)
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
def test_bad_model_files(run, tmp_path, name, message):
    marker = bad_models(tmp_path)
    path = tmp_path / f"{name}.safetensors"
    result = run("bot_6_dqn.py", "--episodes", 1, "--model", path)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and str(path) in last and message in last
    assert "bot_6_train.py" in last  # says what to do
    assert not marker.exists()


def test_bad_options(run):
    for args in (["--episodes", "0"], ["--record", "x.png"], ["--env", "Nope-v0"], ["--seed", "-1"]):
        result = run("bot_6_dqn.py", *args)
        assert result.returncode != 0 and "Traceback" not in result.stderr
        assert "error" in result.stderr.strip().splitlines()[-1]
    for args, message in ((["--steps", "0"], "--steps"), (["--export", "--average", "2"], "not allowed with")):
        result = run("bot_6_train.py", *args)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert message in result.stderr.strip().splitlines()[-1]


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


TINY = ["--threads", 1, "--steps", 3200, "--buffer-size", 4000, "--learning-starts", 800, "--num-envs", 4,
        "--eval-every", 1600, "--eval-games", 1, "--eval-max-steps", 300, "--log-every", 400, "--epsilon-steps", 2000]


def test_train_interrupt_resume_and_play(run, tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, os.path.join(ROOT, "bot_6_train.py"), "--out", str(out), *map(str, TINY)]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:  # wait until learning has begun
        log = out / "train_log.csv"
        if log.exists() and any(r["loss"] for r in read_rows(log)):
            break
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "interrupted at step" in stderr.strip().splitlines()[-1] and "--resume" in stderr
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    stopped = state["progress"]["step"]
    assert 800 <= stopped < 3200 and state["progress"]["updates"] > 0

    again = run("bot_6_train.py", "--out", out, *TINY)  # a second start without --resume is refused
    assert again.returncode == 1 and "--resume" in again.stderr.strip().splitlines()[-1]

    # the resumed run goes on at a lower learning rate and a higher replay ratio, and says so
    resumed = run("bot_6_train.py", "--out", out, "--resume", "--steps", 3200, "--learning-rate", 5e-5,
                  "--train-every", 8)
    assert resumed.returncode == 0, resumed.stderr
    assert f"learning rate 0.0001 -> 5e-05 from step {stopped}" in resumed.stderr
    assert f"steps per update 16 -> 8 from step {stopped}" in resumed.stderr
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["progress"]["step"] == 3200 and state["progress"]["starts"] == 2
    assert state["progress"]["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
    assert state["options"]["learning_rate"] == 5e-5 and state["optimizer"]["param_groups"][0]["lr"] == 5e-5
    assert state["progress"]["train_every_schedule"] == [[0, 16], [stopped, 8]] and state["options"]["train_every"] == 8
    rows = read_rows(out / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(400, 3201, 400))  # one continuous log across the resume
    assert [float(r["learning_rate"]) for r in rows] == [1e-4 if int(r["step"]) <= stopped else 5e-5 for r in rows]
    assert [int(r["train_every"]) for r in rows] == [16 if int(r["step"]) <= stopped else 8 for r in rows]
    assert (out / "learning_curve.png").stat().st_size > 0

    model = out / "SpaceInvaders-v0.safetensors"
    card = atari_model.read_card(str(model))
    assert card["env"] == "SpaceInvaders-v0" and card["trained_steps"] > 0
    assert round(card["training_eval"]["best_mean"], 1) == card["evaluation"]["mean"]  # it is the best
    if card["trained_steps"] > stopped:
        assert card["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
        assert card["train_every_schedule"] == [[0, 16], [stopped, 8]]
    else:  # the first start's network, evaluated in the refill, never learned with the new values
        assert card["learning_rate_schedule"] == [[0, 1e-4]] and card["train_every_schedule"] == [[0, 16]]
        assert card["training_options"]["learning_rate"] == 1e-4 and card["training_options"]["train_every"] == 16
    evaluated = sorted(os.listdir(out / "evaluated"))  # every evaluation's network is kept
    assert evaluated == ["step-000001600.json", "step-000001600.safetensors",
                         "step-000003200.json", "step-000003200.safetensors"]
    assert atari_model.read_card(str(out / "evaluated" / evaluated[1]))["evaluation"]["games"] == 1
    copies = [name for name in evaluated[1::2] if (out / "evaluated" / name).read_bytes() == model.read_bytes()]
    assert len(copies) == 1 and atari_model.read_card(str(out / "evaluated" / copies[0])) == card  # the best is one
    for name in evaluated[1::2]:  # a card gives how far its network had learned, never past its evaluation
        assert 0 < atari_model.read_card(str(out / "evaluated" / name))["trained_steps"] <= int(name[5:14])
    played = run("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 100)
    play_lines(played, 1)

    # the last network, not the best; its card tells how it was trained, whatever the command line says
    exported = run("bot_6_train.py", "--out", out, "--export", "--learning-rate", 1)
    assert exported.returncode == 0, exported.stderr
    last = out / "last.safetensors"
    card = atari_model.read_card(str(last))
    assert card["trained_steps"] == 3200 and card["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
    assert card["training_options"]["learning_rate"] == 5e-5
    play_lines(run("bot_6_dqn.py", "--model", last, "--episodes", 1, "--max-steps", 50), 1)

    averaged = run("bot_6_train.py", "--out", out, "--average", 2)  # the mean of both evaluated networks
    assert averaged.returncode == 0, averaged.stderr
    average = out / "average.safetensors"
    card = atari_model.read_card(str(average))
    assert card["averaged"]["networks"] == evaluated[1::2] and card["trained_steps"] == 3200
    assert "evaluation" not in card
    first, second = (atari_model.load_model(str(out / "evaluated" / name)).state_dict() for name in evaluated[1::2])
    mean = atari_model.load_model(str(average)).state_dict()
    assert all(torch.allclose(mean[k], (first[k] + second[k]) / 2) for k in mean)
    play_lines(run("bot_6_dqn.py", "--model", average, "--episodes", 1, "--max-steps", 50), 1)
    too_many = run("bot_6_train.py", "--out", out, "--average", 3)
    assert too_many.returncode == 1 and "holds 2 evaluated networks" in too_many.stderr.strip().splitlines()[-1]


def test_training_is_deterministic(run, tmp_path):
    """The same seed gives the same games, losses and weights (timing columns aside)."""
    short = ["--threads", 1, "--steps", 1200, "--buffer-size", 2000, "--learning-starts", 400, "--num-envs", 4,
             "--eval-every", 1200, "--eval-games", 1, "--eval-max-steps", 50, "--log-every", 400,
             "--epsilon-steps", 800, "--seed", 3]
    runs = []
    for name in ("a", "b"):
        result = run("bot_6_train.py", "--out", tmp_path / name, *short)
        assert result.returncode == 0, result.stderr
        rows = read_rows(tmp_path / name / "train_log.csv")
        runs.append(([{k: v for k, v in r.items() if k not in ("hours", "steps_per_s")} for r in rows],
                     torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)))
    (rows_a, state_a), (rows_b, state_b) = runs
    assert rows_a == rows_b and any(r["loss"] for r in rows_a)
    assert state_a["progress"]["updates"] > 0
    assert all(torch.equal(state_a["online"][k], state_b["online"][k]) for k in state_a["online"])


def test_resume_refills_the_buffer_before_learning(run, tmp_path):
    """--refill: a resumed run stores that many steps before its first update, evaluates the
    network it began with once (its card: the training of that network, not the refill's), and
    is refused without --resume or beyond the buffer."""
    out, tiny = tmp_path / "run", [str(v) for v in TINY]
    tiny[tiny.index("--eval-every") + 1] = "800"
    tiny[tiny.index("--steps") + 1] = "1200"  # ends between evaluations: its last network not evaluated
    first = run("bot_6_train.py", "--out", out, *tiny)
    assert first.returncode == 0, first.stderr
    updates = torch.load(out / "checkpoint.pt", weights_only=True)["progress"]["updates"]
    shipped = (out / "SpaceInvaders-v0.safetensors").read_bytes()
    # a new --model-name keeps the first start's best apart from the resumed run's
    resumed = run("bot_6_train.py", "--out", out, "--resume", "--steps", 3200, "--refill", 1200,
                  "--model-name", "later", "--eval-every", 400)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stdout.startswith(f"best model: {out / 'later.safetensors'}")
    assert (out / "SpaceInvaders-v0.safetensors").read_bytes() == shipped
    rows = {int(r["step"]): r for r in read_rows(out / "train_log.csv")}
    # learning goes on from the step that stores the 1200th transition, step 2400
    assert [s for s in rows if s > 1200 and not rows[s]["loss"]] == [1600, 2000]
    assert rows[1200]["loss"] and rows[2400]["loss"] and rows[3200]["loss"]
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["progress"]["updates"] > updates and state["progress"]["step"] == 3200
    # the first start's last network once in the refill (at 1600, not again at 2000), then each learned one
    assert [int(r["step"]) for r in read_rows(out / "eval_log.csv")] == [800, 1600, 2400, 2800, 3200]
    for evaluated, trained in ((1600, 1200), (2400, 2400)):
        card = atari_model.read_card(str(out / "evaluated" / f"step-{evaluated:09d}.safetensors"))
        assert card["trained_steps"] == trained and card["trained_frames"] == int(rows[trained]["frames"])
        assert abs(card["training_hours"] - float(rows[trained]["hours"])) < 0.002  # the row's hours: a moment later
    assert atari_model.read_card(str(out / "later.safetensors"))["trained_steps"] in (1200, 2400, 2800, 3200)
    assert state["options"]["model_name"] == "later"
    # the name stays; --refill 400 is less than --learning-starts, so nothing is learned up to 3600
    again = run("bot_6_train.py", "--out", out, "--resume", "--steps", 3600, "--refill", 400,
                "--learning-rate", 2e-5)
    assert again.returncode == 0, again.stderr
    assert again.stdout.startswith(f"best model: {out / 'later.safetensors'}")
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["progress"]["trained"]["step"] == 3200 and state["progress"]["step"] == 3600
    assert state["progress"]["learning_rate_schedule"] == [[0, 1e-4], [3200, 2e-5]]
    assert len(read_rows(out / "eval_log.csv")) == 5  # the 3200 network is not evaluated again at 3600
    # the network never learned at the new rate, and its card says so
    assert run("bot_6_train.py", "--out", out, "--export").returncode == 0
    card = atari_model.read_card(str(out / "last.safetensors"))
    assert card["trained_steps"] == 3200 and card["trained_frames"] == int(rows[3200]["frames"])
    assert card["learning_rate_schedule"] == [[0, 1e-4]] and card["training_options"]["learning_rate"] == 1e-4
    for args, message in ((["--resume", "--refill", 4001, "--steps", 4000], "holds 4000 transitions"),
                          (["--refill", 10], "--refill is for --resume")):
        refused = run("bot_6_train.py", "--out", out, *args)
        assert refused.returncode == 1 and "Traceback" not in refused.stderr
        assert message in refused.stderr.strip().splitlines()[-1]


def test_resume_keeps_the_run_options():
    """On --resume the checkpoint's options win, except the adjustable ones given anew."""
    import bot_6_train

    saved = vars(bot_6_train.parse_args(["--eval-games", "8", "--learning-rate", "0.001", "--gamma", "0.9"])).copy()
    state = {"options": {k: saved[k] for k in bot_6_train.RUN_OPTIONS}}
    args = bot_6_train.parse_args(["--eval-games", "32", "--learning-rate", "0.5", "--train-every", "4",
                                   "--batch-size", "7", "--model-name", "best-since"])
    assert args.explicit == {"eval_games", "learning_rate", "train_every", "model_name"}
    bot_6_train.restore_options(args, state)
    assert (args.eval_games, args.learning_rate, args.train_every) == (32, 0.5, 4)
    assert args.model_name == "best-since"  # the shipped model's file stays as it is
    assert args.batch_size == bot_6_train.BATCH_SIZE  # a run option: the checkpoint's, whatever is given
    args = bot_6_train.parse_args([])  # not given: the checkpoint's value, not the default
    bot_6_train.restore_options(args, state)
    assert (args.eval_games, args.learning_rate, args.gamma) == (8, 0.001, 0.9)
    assert args.eval_every == bot_6_train.EVAL_EVERY
    assert args.model_name == bot_6_train.MODEL_NAME


def test_old_log_rows_get_the_scheduled_values(tmp_path):
    """A train_log.csv written before the scheduled options' columns gets them filled in from the schedules."""
    import bot_6_train

    old_fields = [f for f in bot_6_train.TRAIN_FIELDS if f not in bot_6_train.SCHEDULED_OPTIONS]
    with open(tmp_path / "train_log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=old_fields)
        writer.writeheader()
        writer.writerows({**dict.fromkeys(old_fields, ""), "step": step} for step in (100, 200, 300, 400))
    schedules = {"learning_rate": [[0, 1e-4], [200, 2e-5]], "train_every": [[0, 16], [100, 8]],
                 "screen": [[0, "last"]], "replay": [[0, "uniform"], [300, "prioritized"]],
                 "double_q": [[0, "off"], [100, "on"]]}
    bot_6_train.Run(str(tmp_path)).start_logs(300, schedules)
    rows = read_rows(tmp_path / "train_log.csv")
    assert [(r["step"], float(r["learning_rate"]), int(r["train_every"]), r["screen"], r["replay"], r["double_q"])
            for r in rows] == [("100", 1e-4, 16, "last", "uniform", "off"), ("200", 1e-4, 8, "last", "uniform", "on"),
                               ("300", 2e-5, 8, "last", "uniform", "on")]
    assert bot_6_train.scheduled_value([[0, 1e-4], [200, 2e-5], [500, 1e-5]], 501) == 1e-5


def test_resume_without_checkpoint(run, tmp_path):
    result = run("bot_6_train.py", "--out", tmp_path, "--resume")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "no checkpoint" in result.stderr.strip().splitlines()[-1]
    (tmp_path / "checkpoint.pt").write_bytes(b"\x80\x04garbage")
    result = run("bot_6_train.py", "--out", tmp_path, "--resume")
    assert result.returncode == 1 and "not a readable checkpoint" in result.stderr.strip().splitlines()[-1]


def test_save_score_writes_the_card(run, tmp_path):
    import shutil

    model = tmp_path / "m.safetensors"
    shutil.copy(SHIPPED, model)
    shutil.copy(atari_model.card_path(SHIPPED), atari_model.card_path(str(model)))
    result = run("bot_6_dqn.py", "--model", model, "--episodes", 2, "--max-steps", 50, "--save-score")
    scores, _ = play_lines(result, 2)
    score = atari_model.read_card(str(model))["score"]
    assert score["games"] == 2 and score["mean"] == pytest.approx(np.mean(scores))
    assert score["env"] == "SpaceInvaders-v0" and score["epsilon"] == 0.01


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_gpu(run):
    for script in ("bot_6_dqn.py", "bot_6_train.py"):
        result = run(script, "--device", "cuda", *(["--out", "/nonexistent/x"] if "train" in script else []))
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines()[-1] == \
            "error: --device cuda was asked for, but torch sees no CUDA GPU"


RANKED = re.compile(r"^ *(\d+)\. +(\d+\.\d) ± +\d+\.\d  \(std \d+\.\d, min \d+, max \d+\)  (\S+)$")


def test_compare_ranks_the_candidates(run, tmp_path):
    """bot_6_compare plays every model on the same games and ranks them by mean score."""
    copy, untrained = tmp_path / "copy.safetensors", tmp_path / "untrained.safetensors"
    atari_model.copy_model(SHIPPED, str(copy))
    torch.manual_seed(0)
    atari_model.save_model(atari_model.QNetwork(6, 50), str(untrained), {"env": "SpaceInvaders-v0"})
    result = run("bot_6_compare.py", untrained, SHIPPED, copy, "--episodes", 2, "--max-steps", 400,
                 "--epsilon", 0, "--threads", 1)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 7 and lines[3].startswith("Ranking, 2 games each on seed 1000")
    ranking = [RANKED.match(line).groups() for line in lines[4:]]
    assert [int(place) for place, _, _ in ranking] == [1, 2, 3]
    means = {model: float(mean) for _, mean, model in ranking}
    assert list(means.values()) == sorted(means.values(), reverse=True)
    assert means[SHIPPED] == means[str(copy)]  # the same network on the same seeds: the same games
    assert means[SHIPPED] > means[str(untrained)]  # a trained network beats an untrained one
    assert [line.split()[-1] for line in lines[:3]] == [str(untrained), SHIPPED, str(copy)]  # in the order given


def test_compare_checks_every_file_first(run, tmp_path):
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(b"not a model")
    result = run("bot_6_compare.py", SHIPPED, broken, "--episodes", 1, "--threads", 1)
    assert result.returncode == 1 and result.stdout == ""  # no game played before the error
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and "broken.safetensors" in result.stderr
    assert "Traceback" not in result.stderr


def test_categorical_projection():
    """C51's projection keeps all the mass, and the mean of returns within the atoms' span."""
    import bot_6_train

    support = torch.linspace(-10, 10, 51)
    rng = torch.Generator().manual_seed(0)
    values = torch.rand(5, 51, generator=rng) * 18 - 9  # within [-9, 9]: between atoms, mostly
    values[0, :3] = torch.tensor([-10.0, 0.0, 10.0])  # on atoms exactly
    probabilities = torch.rand(5, 51, generator=rng).softmax(dim=1)
    projected = bot_6_train.categorical_projection(values, probabilities, 10.0)
    assert (projected >= 0).all() and torch.allclose(projected.sum(dim=1), torch.ones(5))
    assert torch.allclose(projected @ support, (probabilities * values).sum(dim=1), atol=1e-5)
    # atoms -1, 0, 1: 0.4 is split 0.6/0.4 between 0 and 1; 25 and -30 go to the end atoms
    three = bot_6_train.categorical_projection(torch.tensor([[0.4, 25.0, -30.0]]), torch.tensor([[0.5, 0.3, 0.2]]), 1.0)
    assert torch.allclose(three, torch.tensor([[0.2, 0.3, 0.2 + 0.3]]))


def test_head_targets_follow_the_greedy_next_action():
    """Both heads bootstrap from the next action with the highest expected return, discounted."""
    import bot_6_train

    returns, discounts = torch.tensor([[1.0], [2.0]]), torch.tensor([[0.5], [0.0]])  # the second ends
    quantiles = torch.tensor([[[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],  # action 1 has the higher mean
                              [[9.0, 9.0, 9.0], [0.0, 0.0, 0.0]]])
    network = atari_model.QNetwork(2, n_quantiles=3)
    greedy = network.expected_returns(quantiles).argmax(dim=1)
    assert greedy.tolist() == [1, 0]
    target = bot_6_train.quantile_target(network, bot_6_train.of_action(quantiles, greedy), returns, discounts)
    assert torch.equal(target, torch.tensor([[2.5, 3.0, 3.5], [2.0, 2.0, 2.0]]))
    # the rule values whichever action it is given: Double DQN's choice is made elsewhere
    target = bot_6_train.quantile_target(network, bot_6_train.of_action(quantiles, torch.tensor([0, 0])), returns,
                                         discounts)
    assert torch.equal(target, torch.tensor([[1.0, 1.5, 2.0], [2.0, 2.0, 2.0]]))

    network = atari_model.QNetwork(2, n_atoms=3, v_max=1.0)  # atoms -1, 0, +1
    logits = torch.tensor([[[-50.0, -50.0, 50.0], [50.0, -50.0, -50.0]],  # action 0 returns +1, action 1 -1
                           [[50.0, -50.0, -50.0], [-50.0, 50.0, -50.0]]])  # action 1 returns 0
    greedy = network.expected_returns(logits).argmax(dim=1)
    assert greedy.tolist() == [0, 1]
    returns, discounts = torch.tensor([[0.5], [0.4]]), torch.tensor([[0.5], [0.0]])
    target = bot_6_train.categorical_target(network, bot_6_train.of_action(logits, greedy), returns, discounts)
    # 0.5 + 0.5 * (+1) = 1 falls on the top atom; the ended game's 0.4 is split 0.6 / 0.4 between 0 and +1
    assert torch.allclose(target, torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.6, 0.4]]))
    predicted = torch.randn(2, 3)
    assert torch.allclose(bot_6_train.categorical_loss(predicted, target),  # one loss per transition
                          torch.nn.functional.cross_entropy(predicted, target, reduction="none"))


def test_double_q_lets_the_online_network_pick_the_next_action():
    """--double-q on: a* = argmax Q_online(s'), valued by the target network; off: argmax Q_target(s')."""
    import bot_6_train

    torch.manual_seed(0)
    args = bot_6_train.parse_args(["--n-quantiles", "5"])
    args.bf16 = False
    learner = bot_6_train.Learner(6, args, torch.device("cpu"))
    torch.manual_seed(1)
    learner.target.load_state_dict(atari_model.QNetwork(6, n_quantiles=5).state_dict())  # a target unlike the online
    next_states = torch.randint(0, 256, (64, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        next_out = learner.target(next_states)
        by_online = learner.online.q_values(next_states).argmax(dim=1)
        by_target = next_out.mean(dim=2).argmax(dim=1)
        assert not torch.equal(by_online, by_target)  # otherwise the test could not tell them apart
        assert torch.equal(learner.next_actions(next_states, next_out), by_target)
        args.double_q = "on"
        assert torch.equal(learner.next_actions(next_states, next_out), by_online)


def test_quantile_huber_loss_of_each_transition():
    """Worked by hand: quantile fractions 1/4 and 3/4, Huber threshold 1; a perfect fit costs 0."""
    import bot_6_train

    predicted = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    target = torch.tensor([[0.5, 3.0], [2.0, 2.0]])
    # transition 0: quantile 0 (1/4) -> mean(1/4 * 0.125, 1/4 * 2.5); quantile 1 (3/4) -> mean(1/4 * 0.125, 3/4 * 1.5)
    expected = torch.tensor([(0.03125 + 0.625) / 2 + (0.03125 + 1.125) / 2, 0.0])
    assert torch.allclose(bot_6_train.quantile_huber_loss(predicted, target), expected)


def test_categorical_network_saves_and_loads(tmp_path):
    torch.manual_seed(0)
    network = atari_model.QNetwork(6, n_atoms=11, v_max=5.0)
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    q = network.q_values(frames)
    assert q.shape == (3, 6) and (q.abs() <= 5.0).all()  # expected returns lie within the atoms
    path = str(tmp_path / "c51.safetensors")
    atari_model.save_model(network, path, {"env": "SpaceInvaders-v0"})
    loaded = atari_model.load_model(path)
    assert loaded.config() == {"n_actions": 6, "n_atoms": 11, "v_max": 5.0} == atari_model.read_card(path)["network"]
    assert torch.equal(loaded.q_values(frames), q)
    with pytest.raises(ValueError):
        atari_model.QNetwork(6, n_quantiles=5, n_atoms=11)


def test_first_format_models_still_load(tmp_path):
    """Files written before categorical heads existed (format v1, quantile heads) load as before."""
    network = atari_model.QNetwork(6, 5)
    path = str(tmp_path / "v1.safetensors")
    tensors = {k: v.contiguous() for k, v in network.state_dict().items()}
    save_file(tensors, path,
              metadata={"format": "spaceinvaders-qrdqn-v1", "network": '{"n_actions": 6, "n_quantiles": 5}'})
    assert atari_model.load_model(path).config() == {"n_actions": 6, "n_quantiles": 5}


def test_train_c51_resume_and_play(run, tmp_path):
    """--head c51 trains a categorical network; the head is a run option, kept on --resume."""
    import bot_6_train

    out = tmp_path / "c51"
    short = [*map(str, TINY)]
    short[short.index("--steps") + 1] = "1600"
    first = run("bot_6_train.py", "--out", out, *short, "--head", "c51", "--n-atoms", 21, "--v-max", 5,
                "--screen", "last")
    assert first.returncode == 0, first.stderr
    # the head stays; the screen, the replay and the next action's choice may change, and the network goes on learning
    resumed = run("bot_6_train.py", "--out", out, "--resume", "--steps", 2400, "--head", "qr", "--screen", "average",
                  "--replay", "prioritized", "--double-q", "on")
    assert resumed.returncode == 0, resumed.stderr
    assert "screen last -> average from step 1600" in resumed.stderr
    assert "replay uniform -> prioritized from step 1600" in resumed.stderr
    assert "double Q off -> on from step 1600" in resumed.stderr
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["options"]["head"] == "c51" and state["progress"]["step"] == 2400 and state["progress"]["updates"] > 0
    assert state["progress"]["screen_schedule"] == [[0, "last"], [1600, "average"]]
    assert state["progress"]["replay_schedule"] == [[0, "uniform"], [1600, "prioritized"]]
    assert state["progress"]["double_q_schedule"] == [[0, "off"], [1600, "on"]]
    assert [(r["screen"], r["replay"], r["double_q"]) for r in read_rows(out / "train_log.csv")] == (
        [("last", "uniform", "off")] * 4 + [("average", "prioritized", "on")] * 2)
    assert state["online"]["head.weight"].shape == (6 * 21, 512)
    losses = [float(r["loss"]) for r in read_rows(out / "train_log.csv") if r["loss"]]
    assert losses and all(0 < loss < np.log(21) + 1 for loss in losses)  # a cross-entropy over 21 atoms
    model = out / "SpaceInvaders-v0.safetensors"
    card = atari_model.read_card(str(model))
    assert card["algorithm"].startswith("C51") and card["network"] == {"n_actions": 6, "n_atoms": 21, "v_max": 5.0}
    play_lines(run("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 100), 1)
    exported = run("bot_6_train.py", "--out", out, "--export")
    assert exported.returncode == 0, exported.stderr
    last = atari_model.load_model(str(out / "last.safetensors"))
    assert last.config()["n_atoms"] == 21 and last.screen == "average"
    assert atari_model.load_model(str(model)).screen == "last"  # evaluated at step 1600, before the change
    old = {"format": "bot_6_train-checkpoint-v1", "options": {"learning_rate": 1e-4, "train_every": 16},
           "progress": {}}  # a checkpoint from before the choice of head
    torch.save(old, tmp_path / "old.pt")
    old = bot_6_train.load_checkpoint(str(tmp_path / "old.pt"))
    assert old["options"]["head"] == "qr" and old["options"]["screen"] == "last"
    assert old["options"]["replay"] == "uniform" and old["options"]["double_q"] == "off"
    assert old["progress"]["screen_schedule"] == [[0, "last"]] and old["progress"]["replay_schedule"] == [[0, "uniform"]]
