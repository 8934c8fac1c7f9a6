"""bot_6_train: interrupt and resume, determinism, refills, options, recipes and schedules, checkpoints, heads."""

import argparse
import csv
import glob
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import atari_model
import bot_6_train
import bot_common
import conftest
from conftest import ROOT
from test_bot_6 import SHIPPED, play_lines
from training import checkpoint, distill, logs, model_files, options

DEFAULT = {option.name: option.default for option in bot_6_train.HYPERPARAMETERS}  # the declared defaults


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_checkpoint(out):
    return checkpoint.read(os.path.join(str(out), checkpoint.NAME))


def test_train_interrupt_resume_and_play(run_here, tmp_path):
    out, short = tmp_path / "run", conftest.tiny(steps=2400, learning_starts=400, eval_every=1200)
    command = [sys.executable, os.path.join(ROOT, "bot_6_train.py"), "--out", str(out), *short]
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
    arithmetic = "bf16 autocast" if atari_model.use_bf16("auto", atari_model.pick_device("auto")) else "float32"
    said = [line for line in stderr.splitlines() if line.startswith("training on ")]
    assert len(said) == 1 and "CPU cores" in said[0] and said[0].endswith(f", {arithmetic} (--precision auto)")
    machine = said[0][len("training on "):-len(" (--precision auto)")]
    assert "interrupted at step" in stderr.strip().splitlines()[-1] and "--resume" in stderr
    state = read_checkpoint(out)
    stopped = state["progress"]["step"]
    assert 400 <= stopped < 2400 and state["progress"]["updates"] > 0

    again = run_here("bot_6_train.py", "--out", out, *short)  # a second start without --resume is refused
    assert again.returncode == 1 and "--resume" in again.stderr.strip().splitlines()[-1]

    # the resumed run goes on at a lower learning rate and a higher replay ratio, and says so
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 2400, "--learning-rate", 5e-5,
                  "--train-every", 8)
    assert resumed.returncode == 0, resumed.stderr
    assert f"learning rate 0.0001 -> 5e-05 from step {stopped}" in resumed.stderr
    assert f"steps per update 16 -> 8 from step {stopped}" in resumed.stderr
    state = read_checkpoint(out)
    assert state["progress"]["step"] == 2400 and state["progress"]["starts"] == 2
    assert state["progress"]["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
    assert state["options"]["learning_rate"] == 5e-5
    assert state["progress"]["train_every_schedule"] == [[0, 16], [stopped, 8]] and state["options"]["train_every"] == 8
    rows = read_rows(out / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(400, 2401, 400))  # one continuous log across the resume
    assert [float(r["learning_rate"]) for r in rows] == [1e-4 if int(r["step"]) <= stopped else 5e-5 for r in rows]
    assert [int(r["train_every"]) for r in rows] == [16 if int(r["step"]) <= stopped else 8 for r in rows]
    assert (out / "learning_curve.png").stat().st_size > 0

    model = out / "SpaceInvaders-v0.safetensors"
    card = atari_model.read_card(str(model))
    assert card["env"] == "SpaceInvaders-v0" and card["trained_steps"] > 0
    assert card["trained_on"] == [[0, machine]] == state["progress"]["machines"]  # the resume found the same machine
    assert round(card["training_eval"]["best_mean"], 1) == card["evaluation"]["mean"]  # it is the best
    if card["trained_steps"] > stopped:
        assert card["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
        assert card["train_every_schedule"] == [[0, 16], [stopped, 8]]
    else:  # the first start's network, evaluated in the refill, never learned with the new values
        assert card["learning_rate_schedule"] == [[0, 1e-4]] and card["train_every_schedule"] == [[0, 16]]
        assert card["training_options"]["learning_rate"] == 1e-4 and card["training_options"]["train_every"] == 16
    evaluated = sorted(os.listdir(out / "evaluated"))  # every evaluation's network is kept
    assert evaluated == ["step-000001200.json", "step-000001200.safetensors",
                         "step-000002400.json", "step-000002400.safetensors"]
    assert atari_model.read_card(str(out / "evaluated" / evaluated[1]))["evaluation"]["games"] == 1
    copies = [name for name in evaluated[1::2] if (out / "evaluated" / name).read_bytes() == model.read_bytes()]
    assert len(copies) == 1 and atari_model.read_card(str(out / "evaluated" / copies[0])) == card  # the best is one
    for name in evaluated[1::2]:  # a card gives how far its network had learned, never past its evaluation
        assert 0 < atari_model.read_card(str(out / "evaluated" / name))["trained_steps"] <= int(name[5:14])
    played = run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 100)
    play_lines(played, 1)

    # the last network, not the best; its card tells how it was trained, whatever the command line says
    exported = run_here("bot_6_train.py", "--out", out, "--export", "--learning-rate", 1)
    assert exported.returncode == 0, exported.stderr
    last = out / "last.safetensors"
    card = atari_model.read_card(str(last))
    assert card["trained_steps"] == 2400 and card["learning_rate_schedule"] == [[0, 1e-4], [stopped, 5e-5]]
    assert card["training_options"]["learning_rate"] == 5e-5
    # no update came after the evaluation at step 2400: the checkpoint's network is the one it scored
    assert card["evaluation"] == atari_model.read_card(str(out / "evaluated" / evaluated[3]))["evaluation"]
    scored = atari_model.load_model(str(out / "evaluated" / evaluated[3])).state_dict()
    assert all(torch.equal(value, scored[key]) for key, value in atari_model.load_model(str(last)).state_dict().items())
    play_lines(run_here("bot_6_dqn.py", "--model", last, "--episodes", 1, "--max-steps", 50), 1)

    averaged = run_here("bot_6_train.py", "--out", out, "--average", 2)  # the mean of both evaluated networks
    assert averaged.returncode == 0, averaged.stderr
    average = out / "average.safetensors"
    card = atari_model.read_card(str(average))
    assert card["averaged"]["networks"] == evaluated[1::2] and card["trained_steps"] == 2400
    assert "evaluation" not in card
    first, second = (atari_model.load_model(str(out / "evaluated" / name)).state_dict() for name in evaluated[1::2])
    mean = atari_model.load_model(str(average)).state_dict()
    assert all(torch.allclose(mean[k], (first[k] + second[k]) / 2) for k in mean)
    play_lines(run_here("bot_6_dqn.py", "--model", average, "--episodes", 1, "--max-steps", 50), 1)
    too_many = run_here("bot_6_train.py", "--out", out, "--average", 3)
    assert too_many.returncode == 1 and "holds 2 evaluated networks" in too_many.stderr.strip().splitlines()[-1]


def test_training_is_deterministic(run_here, tmp_path):
    """The same seed gives the same games, losses and weights (timing columns aside), and another
    seed other games. Run with the IQN head: besides the games, the exploration and the replay's
    samples that every head shares, its sampled fractions must come from the seeded generator too."""
    short = ["--threads", 1, "--steps", 800, "--buffer-size", 2000, "--learning-starts", 400, "--num-envs", 4,
             "--batch-size", 8, "--eval-every", 800, "--eval-games", 1, "--eval-max-steps", 50, "--log-every", 400,
             "--epsilon-steps", 800, "--seed", 3, "--head", "iqn"]
    runs = []
    for name in ("a", "b"):
        result = run_here("bot_6_train.py", "--out", tmp_path / name, *short)
        assert result.returncode == 0, result.stderr
        rows = read_rows(tmp_path / name / "train_log.csv")
        runs.append(([{k: v for k, v in r.items() if k not in ("hours", "steps_per_s")} for r in rows],
                     read_checkpoint(tmp_path / name)))
    (rows_a, state_a), (rows_b, state_b) = runs
    assert rows_a == rows_b and any(r["loss"] for r in rows_a)
    assert state_a["progress"]["updates"] > 0
    assert all(torch.equal(state_a["online"][k], state_b["online"][k]) for k in state_a["online"])
    # seed 4, up to the first row: other games (sticky actions and 2-4 frames a step are random: the
    # emulator frames of 400 steps differ), another network
    other = run_here("bot_6_train.py", "--out", tmp_path / "c", *short, "--seed", 4, "--steps", 400)
    assert other.returncode == 0, other.stderr
    [row] = read_rows(tmp_path / "c" / "train_log.csv")
    assert row["step"] == rows_a[0]["step"] == "400" and row["frames"] != rows_a[0]["frames"]
    state_c = read_checkpoint(tmp_path / "c")
    assert not torch.equal(state_c["online"]["head.weight"], state_a["online"]["head.weight"])


def test_resume_refills_the_buffer_before_learning(run_here, tmp_path):
    """--refill: a resumed run stores that many steps before its first update, evaluates the
    network it began with once (its card: the training of that network, not the refill's), and
    is refused without --resume or beyond the buffer."""
    out = tmp_path / "run"
    tiny = conftest.tiny(eval_every=800, steps=1200)  # ends between evaluations: its last network not evaluated
    first = run_here("bot_6_train.py", "--out", out, *tiny)
    assert first.returncode == 0, first.stderr
    updates = read_checkpoint(out)["progress"]["updates"]
    shipped = (out / "SpaceInvaders-v0.safetensors").read_bytes()
    assert run_here("bot_6_train.py", "--out", out, "--export").returncode == 0  # learned on after step 800's score
    assert "evaluation" not in atari_model.read_card(str(out / "last.safetensors"))
    # a new --model-name keeps the first start's best apart from the resumed run's
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 3200, "--refill", 1200,
                  "--model-name", "later", "--eval-every", 400)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stdout.startswith(f"best model: {out / 'later.safetensors'}")
    assert (out / "SpaceInvaders-v0.safetensors").read_bytes() == shipped
    rows = {int(r["step"]): r for r in read_rows(out / "train_log.csv")}
    # learning goes on from the step that stores the 1200th transition, step 2400
    assert [s for s in rows if s > 1200 and not rows[s]["loss"]] == [1600, 2000]
    assert rows[1200]["loss"] and rows[2400]["loss"] and rows[3200]["loss"]
    state = read_checkpoint(out)
    assert state["progress"]["updates"] > updates and state["progress"]["step"] == 3200
    # the first start's last network once in the refill (at 1600, not again at 2000), then each learned one
    assert [int(r["step"]) for r in read_rows(out / "eval_log.csv")] == [800, 1600, 2400, 2800, 3200]
    for evaluated, trained in ((1600, 1200), (2400, 2400)):
        card = atari_model.read_card(str(out / "evaluated" / f"step-{evaluated:09d}.safetensors"))
        assert card["trained_steps"] == trained and card["trained_frames"] == int(rows[trained]["frames"])
        assert abs(card["training_hours"] - float(rows[trained]["hours"])) < 0.002  # the row's hours: a moment later
    # later.safetensors was not there: it keeps the best of this start's evaluations, and the resume said so
    assert f"note: {out / 'later.safetensors'} is not here" in resumed.stderr
    kept = atari_model.read_card(str(out / "later.safetensors"))
    started = [r for r in read_rows(out / "eval_log.csv") if int(r["step"]) > 800]
    assert kept["evaluation"]["mean"] == max(float(r["score_mean"]) for r in started)
    assert f'its evaluation: {json.dumps(kept["evaluation"])}' in resumed.stdout
    assert kept["trained_steps"] in (1200, 2400, 2800, 3200)
    assert state["options"]["model_name"] == "later"
    # the name stays; --refill 400 is less than --learning-starts, so nothing is learned up to 3600
    again = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 3600, "--refill", 400,
                "--learning-rate", 2e-5)
    assert again.returncode == 0, again.stderr
    assert again.stdout.startswith(f"best model: {out / 'later.safetensors'}")
    state = read_checkpoint(out)
    assert state["progress"]["trained"]["step"] == 3200 and state["progress"]["step"] == 3600
    assert state["progress"]["learning_rate_schedule"] == [[0, 1e-4], [3200, 2e-5]]
    assert len(read_rows(out / "eval_log.csv")) == 5  # the 3200 network is not evaluated again at 3600
    # the network never learned at the new rate, and its card says so
    assert run_here("bot_6_train.py", "--out", out, "--export").returncode == 0
    card = atari_model.read_card(str(out / "last.safetensors"))
    assert card["trained_steps"] == 3200 and card["trained_frames"] == int(rows[3200]["frames"])
    assert card["learning_rate_schedule"] == [[0, 1e-4]] and card["training_options"]["learning_rate"] == 1e-4
    assert card["evaluation"]["mean"] == float(read_rows(out / "eval_log.csv")[-1]["score_mean"])  # 3200's score
    for args, message in ((["--resume", "--refill", 4001, "--steps", 4000], "holds 4000 transitions"),
                          (["--refill", 10], "--refill is for --resume")):
        refused = run_here("bot_6_train.py", "--out", out, *args)
        assert refused.returncode == 1 and "Traceback" not in refused.stderr
        assert message in refused.stderr.strip().splitlines()[-1]


def test_a_kept_replay_buffer_lets_a_resume_learn_at_once(run_here, tmp_path):
    """--keep-replay on: a stop writes the buffer beside the checkpoint; a resume reads it back
    and learns from its first step; a buffer older than the checkpoint is not used."""
    out, tiny = tmp_path / "run", conftest.tiny(steps=1200)
    first = run_here("bot_6_train.py", "--out", out, *tiny, "--keep-replay", "on")
    assert first.returncode == 0, first.stderr
    assert f"replay buffer: 1200 transitions written to {out / 'replay'}" in first.stderr
    manifest = json.loads((out / "replay" / "manifest.json").read_text())
    assert manifest["step"] == 1200 and manifest["size"] == 300 and manifest["pos"] == 300
    assert np.load(out / "replay" / "frames.npy", mmap_mode="r").shape == (4, 300, 84, 84)
    # the option is kept: this resume reads the buffer back and learns at once, though it asks for a refill
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 2400, "--refill", 1200)
    assert resumed.returncode == 0, resumed.stderr
    assert "1200 transitions read back" in resumed.stderr and "refilling" not in resumed.stderr
    rows = {int(r["step"]): r for r in read_rows(out / "train_log.csv")}
    assert all(rows[s]["loss"] for s in (1600, 2000, 2400))
    assert json.loads((out / "replay" / "manifest.json").read_text())["step"] == 2400
    assert read_checkpoint(out)["options"]["keep_replay"] == "on"
    # as if killed after a later checkpoint: the kept buffer is of an older step, so the run refills
    manifest = json.loads((out / "replay" / "manifest.json").read_text())
    (out / "replay" / "manifest.json").write_text(json.dumps(dict(manifest, step=2000)))
    again = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 3200, "--refill", 800)
    assert again.returncode == 0, again.stderr
    assert "is of step 2000, the checkpoint of step 2400" in again.stderr
    rows = {int(r["step"]): r for r in read_rows(out / "train_log.csv")}
    assert not rows[2800]["loss"] and rows[3200]["loss"]  # from the step that stores the 800th transition


def test_resume_keeps_the_run_options():
    """On --resume the checkpoint's options win, except the adjustable and scheduled ones given anew."""
    saved = bot_6_train.parse_args(["--eval-games", "8", "--learning-rate", "0.001", "--gamma", "0.9"])
    state = {"options": options.run_options(saved),
             "progress": {"step": 500, **{k + "_schedule": saved.schedules[k] for k in options.SCHEDULED}}}
    args = bot_6_train.parse_args(["--eval-games", "32", "--learning-rate", "0.5", "--train-every", "4",
                                   "--batch-size", str(DEFAULT["batch_size"]), "--model-name", "best-since"])
    assert {"eval_games", "learning_rate", "train_every", "model_name", "batch_size"} <= args.explicit
    options.from_checkpoint(args, state)
    assert (args.eval_games, args.learning_rate, args.train_every) == (32, 0.5, 4)
    assert args.schedules["learning_rate"] == [[0, 0.001], [500, 0.5]]
    assert args.model_name == "best-since"  # the shipped model's file stays as it is
    assert args.batch_size == DEFAULT["batch_size"]  # a run option given with its own value
    with pytest.raises(bot_common.UserError, match="--batch-size 7 cannot change the run"):
        options.from_checkpoint(bot_6_train.parse_args(["--batch-size", "7"]), state)
    args = bot_6_train.parse_args([])  # not given: the checkpoint's value, not the default
    options.from_checkpoint(args, state)
    assert (args.eval_games, args.learning_rate, args.gamma) == (8, 0.001, 0.9)
    assert args.eval_every == DEFAULT["eval_every"]
    assert args.model_name == "SpaceInvaders-v0"  # named after the run's game
    assert bot_6_train.parse_args(["--env", "Breakout-v0"]).model_name == "Breakout-v0"


def test_impala_torso_trains_resumes_and_plays(run_here, tmp_path):
    """--torso impala: the run learns with IMPALA's convolutions, its checkpoint keeps the choice
    (a resume that names none goes on with it) and bot_6 plays its model from the file alone."""
    out = tmp_path / "run"
    tiny = ["--threads", 1, "--steps", 800, "--buffer-size", 2000, "--learning-starts", 400, "--num-envs", 4,
            "--batch-size", 8, "--eval-every", 800, "--eval-games", 1, "--eval-max-steps", 50, "--log-every", 400,
            "--epsilon-steps", 400, "--head", "iqn", "--torso", "impala", "--moment-updates", 10]
    result = run_here("bot_6_train.py", "--out", out, *tiny)
    assert result.returncode == 0, result.stderr
    state = read_checkpoint(out)
    assert state["options"]["torso"] == "impala" and state["progress"]["updates"] > 0
    assert state["online"]["torso.0.weight"].shape == (16, 4, 3, 3)
    assert state["online"]["tau_embedding.weight"].shape == (3872, 64)
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 1200, "--threads", 1)
    assert resumed.returncode == 0, resumed.stderr
    resumed_state = read_checkpoint(out)
    assert resumed_state["progress"]["step"] == 1200 and resumed_state["options"]["torso"] == "impala"
    every_layer_learned(state, resumed_state)  # after the resume: IMPALA's 15 convolutions too
    model = out / "SpaceInvaders-v0.safetensors"
    assert atari_model.read_card(str(model))["network"]["torso"] == "impala"
    play_lines(run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 50), 1)


def test_games_that_end_between_a_log_row_and_a_stop_reach_the_next_row(run_here, tmp_path):
    """A stop between two log rows loses no game's score: the checkpoint keeps the scores of
    the games that ended since the last row, and the resumed run's first row reports them."""
    out = tmp_path / "run"
    # random play throughout, no learning, no evaluation (what is tested needs none of them), and no
    # row before the stop: every game so far is pending
    tiny = conftest.tiny(steps=3996, log_every=4000, learning_starts=4000, epsilon_steps=100000, eval_every=100000)
    first = run_here("bot_6_train.py", "--out", out, *tiny)
    assert first.returncode == 0, first.stderr
    assert read_rows(out / "train_log.csv") == []
    progress = read_checkpoint(out)["progress"]
    pending = progress["window_scores"]
    # 999 steps of each of 4 games: random play ends a game of Space Invaders in 390-1090 steps
    assert progress["games"] >= 1 and len(pending) == progress["games"]
    # one step of 4 new games to the row of step 4000: no game ends in it, so the row is the stopped run's games
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 4000)
    assert resumed.returncode == 0, resumed.stderr
    [row] = read_rows(out / "train_log.csv")
    assert int(row["step"]) == 4000 and int(row["games"]) == progress["games"]
    assert float(row["score_mean"]) == round(float(np.mean(pending)), 1)
    assert float(row["score_min"]) == min(pending) and float(row["score_max"]) == max(pending)
    assert read_checkpoint(out)["progress"]["window_scores"] == []  # its last row reported everything


def test_a_resume_on_another_machine_adds_a_point():
    args = argparse.Namespace(bf16=False)
    progress = {"step": 0}
    here = model_files.note_machine(progress, args)
    assert here.endswith(", float32") and progress["machines"] == [[0, here]]
    progress["step"] = 5000
    assert model_files.note_machine(progress, args) == here and progress["machines"] == [[0, here]]
    progress["machines"] = [[0, "2 CPU cores (another CPU), no GPU, bf16 autocast"]]  # as a checkpoint from elsewhere
    model_files.note_machine(progress, args)
    assert progress["machines"] == [[0, "2 CPU cores (another CPU), no GPU, bf16 autocast"], [5000, here]]


def test_a_resume_without_the_best_file_keeps_the_best_of_what_follows(tmp_path, capsys):
    """On a new disk the best network is gone, and the run's best evaluation (500) is of it: the
    file then keeps the best of the evaluations that follow, not the first of them alone."""
    args = argparse.Namespace(out=str(tmp_path), model_name="SpaceInvaders-v0")
    best = model_files.best_model(args.out, args.model_name)
    progress = {"evals": 3, "best_eval": 500.0}
    model_files.note_missing_best(args, progress)
    assert capsys.readouterr().err.startswith(f"note: {best} is not here")
    kept = []
    for mean in (100.0, 300.0, 200.0, 600.0, 550.0):
        if model_files.keeps_as_best(mean, progress, best):
            kept.append(mean)
            open(best, "w").close()  # evaluate() copies the network there
    assert kept == [100.0, 300.0, 600.0] and progress["best_eval"] == 600.0
    # with the file there, a resume keeps the rule of the whole run: only a new best replaces it
    progress = {"evals": 3, "best_eval": 500.0}
    model_files.note_missing_best(args, progress)
    assert capsys.readouterr().err == ""
    assert [model_files.keeps_as_best(mean, progress, best) for mean in (300.0, 700.0, 600.0)] == [False, True, False]


def test_old_log_rows_get_the_scheduled_values(tmp_path):
    """A train_log.csv written before the scheduled options' columns gets them filled in from the schedules."""
    old_fields = [f for f in logs.TRAIN_FIELDS if f not in options.SCHEDULED]
    with open(tmp_path / "train_log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=old_fields)
        writer.writeheader()
        writer.writerows({**dict.fromkeys(old_fields, ""), "step": step} for step in (100, 200, 300, 400))
    schedules = {"learning_rate": [[0, 1e-4], [200, 2e-5]], "train_every": [[0, 16], [100, 8]],
                 "screen": [[0, "last"]], "replay": [[0, "uniform"], [300, "prioritized"]],
                 "double_q": [[0, "off"], [100, "on"]]}
    logs.start_logs(str(tmp_path), 300, schedules)
    rows = read_rows(tmp_path / "train_log.csv")
    assert [(r["step"], float(r["learning_rate"]), int(r["train_every"]), r["screen"], r["replay"], r["double_q"])
            for r in rows] == [("100", 1e-4, 16, "last", "uniform", "off"), ("200", 1e-4, 8, "last", "uniform", "on"),
                               ("300", 2e-5, 8, "last", "uniform", "on")]
    assert options.scheduled_value([[0, 1e-4], [200, 2e-5], [500, 1e-5]], 501) == 1e-5


def test_resume_without_checkpoint(run_here, tmp_path):
    result = run_here("bot_6_train.py", "--out", tmp_path, "--resume")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert "no checkpoint" in result.stderr.strip().splitlines()[-1]
    for name, junk in ((checkpoint.LEGACY_NAME, b"\x80\x04garbage"), (checkpoint.NAME, b"not safetensors")):
        (tmp_path / name).write_bytes(junk)
        result = run_here("bot_6_train.py", "--out", tmp_path, "--resume")
        assert result.returncode == 1 and "Traceback" not in result.stderr
        assert "not a readable checkpoint" in result.stderr.strip().splitlines()[-1] and name in result.stderr


def test_quantile_huber_loss_of_each_transition():
    """Worked by hand: quantile fractions 1/4 and 3/4, Huber threshold 1; a perfect fit costs 0."""
    predicted = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    target = torch.tensor([[0.5, 3.0], [2.0, 2.0]])
    taus = torch.tensor([[0.25, 0.75], [0.25, 0.75]])
    # transition 0: quantile 0 (1/4) -> mean(1/4 * 0.125, 1/4 * 2.5); quantile 1 (3/4) -> mean(1/4 * 0.125, 3/4 * 1.5)
    expected = torch.tensor([(0.03125 + 0.625) / 2 + (0.03125 + 1.125) / 2, 0.0])
    assert torch.allclose(bot_6_train.quantile_huber_loss(predicted, target, taus), expected)


class OneBatch:
    """A replay buffer that hands out the same batch every time."""

    def __init__(self, returns, discounts, seed=0):
        rng = np.random.default_rng(seed)
        frames = lambda: rng.integers(0, 256, (4, 4, 84, 84), dtype=np.uint8)
        self.batch = bot_6_train.Batch(frames(), np.array([0, 1, 2, 3]), np.array(returns, np.float32),
                                       np.array(discounts, np.float32), frames(), None, None)

    def sample(self, batch_size):
        return self.batch

    def mean_loss(self, batch, losses):
        return losses.mean()


def learner_of(args, n_actions=6):
    """The learner a run of these options trains, as bot_6_train.start builds it: the plain one,
    or a variant's (Munchausen's target, a distillation's student)."""
    args.bf16 = False
    return bot_6_train.variant(args)[0](n_actions, args, torch.device("cpu"))


def the_loss_falls_on_a_fixed_batch(flags, updates=20):
    """The learner of a run of these options, on one batch again and again (at 10 times the default
    rate, to see it in few updates): its loss falls to under half of where it began (the means of
    the first and of the last 5 updates: IQN's fractions vary)."""
    torch.manual_seed(0)
    learner = learner_of(bot_6_train.parse_args([str(flag) for flag in flags] +
                                                ["--batch-size", "4", "--learning-rate", "1e-3"]))
    replay = OneBatch(returns=[1.0, -1.0, 0.5, 0.0], discounts=[0.0, 0.0, 0.5, 0.25])
    losses = [learner.learn(replay) for _ in range(updates)]
    assert all(np.isfinite(losses)) and np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses


def every_layer_learned(before, after):
    """Between two checkpoints every weight tensor of the network changed: the gradient reached
    each layer, the first convolution included (Adam moves every weight whose gradient is not 0)."""
    unchanged = [k for k, v in after["online"].items() if v.is_floating_point() and torch.equal(v, before["online"][k])]
    assert after["progress"]["updates"] > before["progress"]["updates"] and unchanged == []


def spread_target(target):
    """Make the target network's quantile function Z_tau(s', a) = 2 (1 - cos(pi tau)) for every
    state and action: from 0 to 4, its mean 2, symmetric about it. QR-DQN's at its fixed fractions
    (the head's biases); IQN's at any fraction: every feature of the torso 1, the one embedding
    feature that is not 0 1 - cos(pi tau), passed through one hidden unit to each action at weight 2."""
    with torch.no_grad():
        if target.head_kind == "qr":
            target.head.weight.zero_()
            fractions = atari_model.midpoint_fractions(target.n_quantiles, "cpu")
            target.head.bias.copy_((2 * (1 - torch.cos(math.pi * fractions))).repeat(target.n_actions))
            return
        for layer in (target.torso[4], target.tau_embedding, target.hidden, target.head):
            layer.weight.zero_()
            layer.bias.zero_()
        target.torso[4].bias.fill_(1.0)  # the last convolution: every feature 1 after its ReLU
        target.tau_embedding.weight[0, 1], target.tau_embedding.bias[0] = -1.0, 1.0  # 1 - cos(pi tau)
        target.hidden.weight[0, 0] = 1.0
        target.head.weight[:, 0] = 2.0


@pytest.mark.parametrize("head", ["qr", "iqn"])
def test_learning_fits_the_n_step_target(head):
    """Each quantile of (s, a) moves to the target's at its fraction, G + g^n Z_target(s', a*):
    with a target network whose quantiles go from 0 to 4 (mean 2), a transition that ends (g^n = 0)
    learns G at every fraction, one that goes on a mean of G + 2 g^n, its quantiles rising with
    their fractions as the target's do, about g^n times as far apart."""
    torch.manual_seed(0)
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--head", head, "--n-quantiles", "3",
                                   "--learning-rate", "3e-3", "--target-update", "1000000", "--batch-size", "4"])
    learner = learner_of(args)
    spread_target(learner.target)
    fractions = torch.tensor([[1 / 6, 1 / 2, 5 / 6]]).expand(4, -1)  # QR-DQN's three, for either head
    replay = OneBatch(returns=[1.0, -1.0, 0.5, 0.0], discounts=[0.0, 0.0, 0.5, 0.25])
    with torch.no_grad():
        wanted = 2 * (1 - torch.cos(math.pi * fractions[0]))  # 0.27, 2, 3.73
        torch.testing.assert_close(learner.target(torch.from_numpy(replay.batch.next_states), fractions),
                                   wanted.expand(4, 6, 3))
    for _ in range(100):
        learner.learn(replay)
    with torch.no_grad():
        states = torch.from_numpy(replay.batch.states)
        q = learner.online.q_values(states)[torch.arange(4), torch.arange(4)]
        quantiles = learner.online(states, fractions)[torch.arange(4), torch.arange(4)]  # [4, 3], each its action's
    np.testing.assert_allclose(q.numpy(), [1.0, -1.0, 1.5, 0.5], atol=0.1)
    np.testing.assert_allclose(quantiles[:, 1].numpy(), [1.0, -1.0, 1.5, 0.5], atol=0.2)  # the median
    spread = quantiles[:, 2] - quantiles[:, 0]
    assert (spread[:2].abs() < 0.25).all(), quantiles  # the game ended: one value
    for b, discount in ((2, 0.5), (3, 0.25)):
        assert quantiles[b, 0] < quantiles[b, 1] < quantiles[b, 2], quantiles  # in the target's order
        assert 0.2 * discount * (wanted[2] - wanted[0]) < spread[b] <= discount * (wanted[2] - wanted[0]), quantiles


def test_double_q_lets_the_online_network_pick_the_next_action():
    """--double-q on: a* = argmax Q_online(s'), valued by the target network; off: argmax Q_target(s')."""
    torch.manual_seed(0)
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--n-quantiles", "5"])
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
        # with G = 0 and g^n = 1 the target samples are those of a*, Z(s', a*)
        batch = bot_6_train.Batch(None, np.zeros(64, np.int64), np.zeros(64, np.float32), np.ones(64, np.float32),
                                  next_states.numpy(), None, None)
        to = lambda a: torch.from_numpy(a)
        assert torch.equal(learner.target_samples(batch, to), bot_6_train.of_action(next_out, by_target))
        args.double_q = "on"
        assert torch.equal(learner.target_samples(batch, to), bot_6_train.of_action(next_out, by_online))


def test_munchausen_target_is_the_soft_value_plus_the_scaled_log_policy():
    """--munchausen on: y = G + alpha tau max(log pi(a|s), -1) + g^n sum_a' pi(a'|s') (Z(s', a') - tau log pi(a'|s')),
    pi = softmax(Q_target / tau). A target network whose quantiles of the 4 actions are 2, 1.9, 0
    and -1 on every state: pi and its logarithms are worked out here from those numbers, and the
    learner's Q values of the batch move to the y they give."""
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--n-quantiles", "3", "--munchausen", "on",
                                   "--munchausen-alpha", "0.9", "--munchausen-tau", "0.5", "--learning-rate", "3e-3",
                                   "--target-update", "1000000", "--batch-size", "4"])
    torch.manual_seed(0)
    learner = learner_of(args, n_actions=4)
    values = [2.0, 1.9, 0.0, -1.0]
    with torch.no_grad():
        learner.target.head.weight.zero_()
        learner.target.head.bias.copy_(torch.tensor(values).repeat_interleave(3))  # every quantile of an action alike
    # by hand: log pi(a) = Q(a) / tau - log sum_b exp(Q(b) / tau), tau = 0.5
    normaliser = math.log(sum(math.exp(v / 0.5) for v in values))
    log_pi = [v / 0.5 - normaliser for v in values]  # -0.61, -0.81, -4.61, -6.61
    bonus = [0.9 * 0.5 * max(lp, -1.0) for lp in log_pi]  # -0.274, -0.364, -0.45, -0.45: the last two clipped
    soft = sum(math.exp(lp) * (v - 0.5 * lp) for v, lp in zip(values, log_pi))  # E_pi Q + tau H(pi): 2.305
    returns, discounts = [1.0, -1.0, 0.5, 0.0], [0.0, 0.0, 0.5, 0.25]
    wanted = [g + bonus[a] + d * soft for a, (g, d) in enumerate(zip(returns, discounts))]  # action a in row a
    assert [round(w, 3) for w in wanted] == [0.726, -1.364, 1.202, 0.126]
    replay = OneBatch(returns=returns, discounts=discounts)
    for _ in range(100):
        learner.learn(replay)
    with torch.no_grad():
        q = learner.online.q_values(torch.from_numpy(replay.batch.states))[torch.arange(4), torch.arange(4)]
    np.testing.assert_allclose(q.numpy(), wanted, atol=0.03)


def test_train_iqn_resume_with_new_options_and_play(run_here, tmp_path):
    """--head iqn trains an implicit quantile network; the head is a run option, kept on --resume,
    while the screen, the replay and the choice of the next action may change."""
    out = tmp_path / "iqn"
    short = conftest.tiny(steps=1600)
    iqn = ["--head", "iqn", "--n-taus", 4, "--n-target-taus", 6, "--n-act-taus", 8, "--embedding-dim", 16,
           "--screen", "last", "--munchausen", "on"]
    first = run_here("bot_6_train.py", "--out", out, *short, *iqn)
    assert first.returncode == 0, first.stderr
    losses = [float(r["loss"]) for r in read_rows(out / "train_log.csv") if r["loss"]]
    assert losses and all(np.isfinite(losses))
    the_loss_falls_on_a_fixed_batch([*short, *iqn])  # Munchausen's target trains
    before = read_checkpoint(out)
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 2400, "--screen", "average",
                  "--replay", "prioritized", "--double-q", "on")
    assert resumed.returncode == 0, resumed.stderr
    assert "screen last -> average from step 1600" in resumed.stderr
    assert "replay uniform -> prioritized from step 1600" in resumed.stderr
    assert "double Q off -> on from step 1600" in resumed.stderr
    state = read_checkpoint(out)
    assert state["options"]["head"] == "iqn" and state["progress"]["step"] == 2400
    every_layer_learned(before, state)  # it learned on after the resume
    assert state["options"]["munchausen"] == "on"  # a run option, kept on --resume
    assert state["progress"]["screen_schedule"] == [[0, "last"], [1600, "average"]]
    assert state["progress"]["replay_schedule"] == [[0, "uniform"], [1600, "prioritized"]]
    assert state["progress"]["double_q_schedule"] == [[0, "off"], [1600, "on"]]
    assert [(r["screen"], r["replay"], r["double_q"]) for r in read_rows(out / "train_log.csv")] == (
        [("last", "uniform", "off")] * 4 + [("average", "prioritized", "on")] * 2)
    assert state["online"]["tau_embedding.weight"].shape == (3136, 16)
    assert state["online"]["head.weight"].shape == (6, 512)
    model = out / "SpaceInvaders-v0.safetensors"
    card = atari_model.read_card(str(model))
    assert card["algorithm"].startswith("IQN") and card["training_options"]["n_taus"] == 4
    assert card["network"] == {"n_actions": 6, "head": "iqn", "embedding_dim": 16, "n_act_taus": 8}
    play_lines(run_here("bot_6_dqn.py", "--model", model, "--episodes", 1, "--max-steps", 100), 1)
    assert run_here("bot_6_train.py", "--out", out, "--export").returncode == 0
    last = atari_model.load_model(str(out / "last.safetensors"))
    assert isinstance(last, atari_model.ImplicitQuantileNetwork) and last.screen == "average"
    assert atari_model.load_model(str(model)).screen == "last"  # evaluated at step 1600, before the change


RECIPE_TINY = {"head": "qr", "torso": "nature", "steps": 2400, "buffer_size": 4000, "learning_starts": 400,
               "num_envs": 4, "batch_size": 8, "moment_updates": 10,
               "eval_every": 1200, "eval_games": 1, "eval_max_steps": 100, "log_every": 400, "epsilon_steps": 1600,
               "screen": "last"}


def test_recipe_fixes_a_whole_run_and_its_schedules(run_here, tmp_path):
    """A recipe's schedules change the options during the run, at their steps, with no hand on it."""
    recipe = tmp_path / "recipe.json"
    schedules = {"learning_rate": [[0, 1e-4], [800, 5e-5]], "train_every": [[0, 16], [1200, 8]],
                 "replay": [[0, "uniform"], [1200, "prioritized"]], "screen": [[0, "last"], [1600, "average"]],
                 "double_q": [[0, "off"], [1600, "on"]]}
    recipe.write_text(json.dumps({"about": "a test", "options": {**RECIPE_TINY, **schedules, "refill": 1200}}))
    out = tmp_path / "run"
    result = run_here("bot_6_train.py", "--recipe", recipe, "--out", out, "--threads", 1)
    assert result.returncode == 0, result.stderr
    for message in ("learning rate 0.0001 -> 5e-05 from step 800 (scheduled)",
                    "steps per update 16 -> 8 from step 1200 (scheduled)",
                    "replay uniform -> prioritized from step 1200 (scheduled)",
                    "screen last -> average from step 1600 (scheduled)",
                    "double Q off -> on from step 1600 (scheduled)"):
        assert message in result.stderr
    rows = read_rows(out / "train_log.csv")
    seen = [(int(r["step"]), float(r["learning_rate"]), int(r["train_every"]), r["replay"], r["screen"]) for r in rows]
    assert seen == [
        (400, 1e-4, 16, "uniform", "last"), (800, 1e-4, 16, "uniform", "last"), (1200, 5e-5, 16, "uniform", "last"),
        (1600, 5e-5, 8, "prioritized", "last"), (2000, 5e-5, 8, "prioritized", "average"),
        (2400, 5e-5, 8, "prioritized", "average")]
    assert all(r["loss"] for r in rows[1:])
    state = read_checkpoint(out)
    assert state["options"]["steps"] == 2400 and state["options"]["learning_rate"] == 5e-5
    assert all(state["progress"][key + "_schedule"] == value for key, value in schedules.items())
    card = atari_model.read_card(str(out / "evaluated" / "step-000002400.safetensors"))
    assert all(card[key + "_schedule"] == value for key, value in schedules.items())
    assert atari_model.load_model(str(out / "evaluated" / "step-000002400.safetensors")).screen == "average"
    assert atari_model.load_model(str(out / "evaluated" / "step-000001200.safetensors")).screen == "last"
    # the command line wins over the recipe; a resumed run keeps its recipe, and refuses another
    again = run_here("bot_6_train.py", "--out", out, "--resume", "--recipe", recipe)
    assert again.returncode == 1 and "--recipe starts a new run" in again.stderr.strip().splitlines()[-1]
    # the recipe's refill: not for the new run (it learned from step 400 on), for each resume
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 3600, "--threads", 1)
    assert resumed.returncode == 0, resumed.stderr
    rows = {int(r["step"]): r for r in read_rows(out / "train_log.csv")}
    assert [s for s in rows if s > 2400 and not rows[s]["loss"]] == [2800, 3200] and rows[3600]["loss"]


def test_a_schedule_point_in_hours_becomes_a_step_once_the_run_has_trained_that_long(run_here, tmp_path,
                                                                                     monkeypatch):
    """A point ["1.5h", v] waits for the training hours and for the points before it, then is kept
    as the step it fell at; one not reached stays in hours, and a value given anew drops it."""
    from training.supervisor import Supervisor

    monkeypatch.setattr(Supervisor, "hours", lambda self: self.progress["step"] / 1000)  # an hour a 1000 steps
    recipe = tmp_path / "recipe.json"
    schedule = [[0, 1e-4], [800, 5e-5], ["0.5h", 3e-5], ["1.5h", 2e-5], ["1000h", 1e-5]]
    recipe.write_text(json.dumps({"about": "a test", "options": {**RECIPE_TINY, "learning_rate": schedule}}))
    out = tmp_path / "run"
    result = run_here("bot_6_train.py", "--recipe", recipe, "--out", out, "--threads", 1)
    assert result.returncode == 0, result.stderr
    # 0.5 hours had passed at step 500: the point waits for the one at step 800 to apply first
    for message in ("learning rate 5e-05 -> 3e-05 from step 804 (scheduled at 0.5 training hours)",
                    "learning rate 3e-05 -> 2e-05 from step 1500 (scheduled at 1.5 training hours)"):
        assert message in result.stderr
    assert [float(r["learning_rate"]) for r in read_rows(out / "train_log.csv")] == [1e-4, 1e-4, 3e-5, 2e-5, 2e-5, 2e-5]
    reached = [[0, 1e-4], [800, 5e-5], [804, 3e-5], [1500, 2e-5]]
    assert read_checkpoint(out)["progress"]["learning_rate_schedule"] == reached + [["1000h", 1e-5]]
    assert json.loads(recipe.read_text())["options"]["learning_rate"] == schedule  # the recipe stays as written
    card = atari_model.read_card(str(out / "evaluated" / "step-000002400.safetensors"))
    assert card["learning_rate_schedule"] == reached and card["training_options"]["learning_rate"] == 2e-5
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 2800, "--threads", 1)
    assert resumed.returncode == 0, resumed.stderr
    assert read_checkpoint(out)["progress"]["learning_rate_schedule"] == reached + [["1000h", 1e-5]]
    anew = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 3200, "--learning-rate", 3e-5,
                    "--threads", 1)
    assert anew.returncode == 0, anew.stderr
    assert read_checkpoint(out)["progress"]["learning_rate_schedule"] == reached + [[2800, 3e-5]]


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(ROOT, "recipes", "*.json"))),
                         ids=os.path.basename)
def test_every_committed_recipe_reads(path):
    """Each recipe in recipes/ is one that the trainer takes as it is, and says what it is for."""
    with open(path) as f:
        recipe = json.load(f)
    assert len(recipe["about"]) > 100
    args = bot_6_train.parse_args(["--recipe", path])
    for key, value in recipe["options"].items():
        if key in options.SCHEDULED and isinstance(value, list):
            assert args.schedules[key] == value and getattr(args, key) == value[0][1]
        elif key == "model_name" and value is None:  # the best network is named after its game
            assert args.model_name == args.env
        else:
            assert getattr(args, key) == value


@pytest.mark.parametrize("content,message", [
    (None, "cannot be read"), ("{", "is not valid JSON"), ('{"about": "x"}', 'has no "options" object'),
    ('{"options": {"out": "x"}}', "'out' is not an option a recipe can set"),
    ('{"options": {"gamma": 2}}', "gamma: must be between 0 and 1"),
    ('{"options": {"head": "c51"}}', "head: 'c51' is not one of"),
    ('{"options": {"learning_rate": [[100, 1e-4]]}}', "the first at step 0"),
    ('{"options": {"train_every": [[0, 16], [500, 8], [400, 4]]}}', "steps rising"),
    ('{"options": {"n_step": [[0, 3]]}}', "n_step takes one value, not a list"),
    ('{"options": {"n_step": 2.5}}', "n_step: expected a whole number"),
    ('{"options": {"learning_rate": [0, 0.0001]}}', "whole-number steps, the first at step 0"),
    ('{"options": {"learning_rate": [[0, 1e-4], ["a", 5e-5]]}}', "whole-number steps"),
    ('{"options": {"learning_rate": [[0, 1e-4], [null, 5e-5]]}}', "whole-number steps"),
    ('{"options": {"learning_rate": [[0, 1e-4], [true, 5e-5]]}}', "whole-number steps"),
    ('{"options": {"learning_rate": [[0, 1e-4], [1000.5, 5e-5]]}}', "whole-number steps"),
    ('{"options": {"learning_rate": [[0, 1e-4], ["6h", 5e-5], [100, 2e-5]]}}', "then any points in training hours"),
    ('{"options": {"learning_rate": [[0, 1e-4], ["6h", 5e-5], ["5h", 2e-5]]}}', "training hours, rising"),
    ('{"options": {"learning_rate": [[0, 1e-4], ["-1h", 5e-5]]}}', "training hours"),
    ('{"options": {"learning_rate": [[0, 1e-4], ["6", 5e-5]]}}', "training hours"),
    ('{"options": {"learning_rate": [["0h", 1e-4]]}}', "the first at step 0"),
    ('{"options": {"env": [[0, "SpaceInvaders-v0"]]}}', "env takes one value, not a list"),
    ('{"options": {"model_name": 5}}', "model_name: expected a name in quotes, not 5")])
def test_bad_recipes_are_one_line_errors(run_here, tmp_path, content, message):
    recipe = tmp_path / "recipe.json"
    if content is not None:
        recipe.write_text(content)
    result = run_here("bot_6_train.py", "--recipe", recipe, "--out", tmp_path / "run")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: --recipe {recipe}") and message in last
    assert not (tmp_path / "run").exists()


def test_an_earlier_format_still_resumes(run_here, tiny_run, tmp_path):
    """A checkpoint.pt of the first format resumes as it was written (its target network and
    float32 moments included) and is then replaced by a checkpoint.safetensors."""
    out = tiny_run
    state = read_checkpoint(out)
    # the same run, written as an earlier version wrote it
    args = bot_6_train.parse_args([])
    options.from_checkpoint(args, state, renew=False)
    args.bf16 = False
    learner = bot_6_train.Learner(6, args, torch.device("cpu"))
    checkpoint.restore_learner(learner, state)
    vars(learner).pop("learn", None)  # no re-estimating of Adam's moments: this test keeps its own
    learner.learn(OneBatch(returns=[1.0, -1.0, 0.5, 0.0], discounts=[0.0, 0.0, 0.5, 0.25]))  # moments to keep
    with torch.no_grad():
        for p in learner.target.parameters():
            p.add_(0.01)  # a target network apart from the online one, as a checkpoint.pt could hold
    legacy = {"format": "bot_6_train-checkpoint-v1", "options": state["options"], "progress": state["progress"],
              "online": learner.online.state_dict(), "target": learner.target.state_dict(),
              "optimizer": learner.optimizer.state_dict(), "rng_numpy": state["rng_numpy"],
              "rng_python": state["rng_python"], "rng_torch": state["rng_torch"]}
    older = tmp_path / "older"
    older.mkdir()
    for name in ("train_log.csv", "eval_log.csv"):
        (older / name).write_bytes((out / name).read_bytes())
    torch.save(legacy, older / checkpoint.LEGACY_NAME)
    loaded = checkpoint.load(str(older))
    assert all(torch.equal(loaded["target"][k], legacy["target"][k]) for k in legacy["target"])
    assert torch.equal(loaded["adam"]["head.weight"]["exp_avg_sq"], legacy["optimizer"]["state"][8]["exp_avg_sq"])
    resumed = run_here("bot_6_train.py", "--out", older, "--resume", "--steps", 2800)
    assert resumed.returncode == 0, resumed.stderr
    assert not (older / checkpoint.LEGACY_NAME).exists() and read_checkpoint(older)["progress"]["step"] == 2800
    assert read_checkpoint(older)["progress"]["updates"] > state["progress"]["updates"]


def test_hours_stop_a_run_that_resumes_for_more(run_here, tmp_path):
    out = tmp_path / "run"
    short = conftest.tiny(steps=100000)
    result = run_here("bot_6_train.py", "--out", out, *short, "--hours", 0.001)  # 3.6 seconds
    assert result.returncode == 0, result.stderr
    assert "the run has trained its 0.001 hours (--hours)" in result.stderr
    state = read_checkpoint(out)
    assert 0.001 <= state["progress"]["hours"] < 0.002 and 0 < state["progress"]["step"] < 100000
    refused = run_here("bot_6_train.py", "--out", out, "--resume")
    assert refused.returncode == 1 and "ask for more with --hours" in refused.stderr.strip().splitlines()[-1]


def test_no_limit_of_hours_is_said_with_none_or_a_recipe_s_null(tmp_path):
    assert bot_6_train.parse_args([]).hours == 8.0  # the default: one night
    assert bot_6_train.parse_args(["--hours", "none"]).hours is None
    assert bot_6_train.parse_args(["--hours", "2.5"]).hours == 2.5
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"about": "no limit", "options": {"hours": None}}))
    assert bot_6_train.parse_args(["--recipe", str(recipe)]).hours is None
    refused = conftest.run_script_in_process("bot_6_train.py", "--hours", "0")
    assert refused.returncode == 2 and "--hours: must be a positive number, got 0" in refused.stderr


STOPWATCH = """
import sys, time
sys.path.insert(0, {root!r})
from training import logs
logs.TICK_SECONDS, logs.PAUSE_SECONDS = 0.05, 0.5
watch = logs.Stopwatch({{"hours": 1.0}})
print("ready", flush=True)
sys.stdin.readline()
print(watch.hours(), flush=True)
"""


def test_the_training_clock_leaves_out_pauses():
    """A process paused with SIGSTOP (so that something else can use the cores) does not count the pause."""
    process = subprocess.Popen([sys.executable, "-c", STOPWATCH.format(root=ROOT)], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    started = time.monotonic()
    time.sleep(0.3)
    process.send_signal(signal.SIGSTOP)
    time.sleep(2.0)
    process.send_signal(signal.SIGCONT)
    time.sleep(0.3)
    out, _ = process.communicate("\n", timeout=10)
    elapsed = time.monotonic() - started
    counted = (float(out) - 1.0) * 3600
    assert elapsed > 2.5 and counted < elapsed - 1.5  # about 2 s of the pause left out
    assert counted > 0.3


def test_the_trainer_stays_a_lesson_of_at_most_450_lines():
    """bot_6_train.py reads top to bottom; what a learner need not read lives in training/."""
    with open(os.path.join(ROOT, "bot_6_train.py")) as f:
        assert len(f.read().splitlines()) <= 450


def test_the_trainer_s_defaults_are_the_one_night_recipe():
    """`python bot_6_train.py` runs recipes/one-night.json: every option a run keeps, and every
    schedule, is the same from the defaults as from the recipe; the night stops by itself."""
    night = bot_6_train.parse_args(["--recipe", os.path.join(ROOT, "recipes", "one-night.json")])
    defaults = bot_6_train.parse_args([])
    assert options.run_options(defaults) == options.run_options(night)
    assert defaults.schedules == night.schedules
    assert defaults.hours == 8.0 and len(defaults.schedules["learning_rate"]) > 1
    # the night is the shipped network's run, cut short: the same options but its end and its rate's cut
    shipped = bot_6_train.parse_args(["--recipe", os.path.join(ROOT, "recipes", "spaceinvaders-iqn-impala.json")])
    differ = {key for key, value in options.run_options(shipped).items() if value != getattr(defaults, key)}
    assert differ == {"steps", "hours", "keep_replay"}
    assert defaults.schedules["learning_rate"][0] == shipped.schedules["learning_rate"][0]
    assert defaults.schedules["learning_rate"][1][0] < shipped.schedules["learning_rate"][1][0]


def test_the_one_night_network_in_the_tree_is_that_recipe_s_within_its_hours():
    """models/one-night's network, which README's "Train your own" scores, was trained by the
    one-night recipe within its 8 hours, and its card holds the 100 games it was scored on."""
    path = os.path.join(ROOT, "models", "one-night", "SpaceInvaders-v0.safetensors")
    card = atari_model.read_card(path)
    night = bot_6_train.parse_args(["--recipe", os.path.join(ROOT, "recipes", "one-night.json")])
    trained = card["training_options"]
    differ = {key for key, value in options.run_options(night).items() if trained[key] != value}
    # the rate is a schedule (the card keeps its last value); keeping the buffer on the disk is not learning
    assert differ <= {"learning_rate", "keep_replay"}
    # the card names the rates it trained with: the recipe's schedule up to its step
    reached = [entry for entry in night.schedules["learning_rate"] if entry[0] <= card["trained_steps"]]
    assert card["learning_rate_schedule"] == reached
    assert 0 < card["training_hours"] <= night.hours and card["trained_steps"] <= night.steps
    assert card["network"] == atari_model.load_model(path).config()
    assert card["score"]["games"] == 100 and card["score"]["epsilon"] == 0.01


@pytest.mark.parametrize("teacher_head", ["qr", "iqn"])
def test_a_student_learns_the_teacher_s_quantiles_not_the_rewards(tmp_path, teacher_head):
    """--teacher MODEL: on replayed states the student's quantiles of every action move to the
    teacher's; the rewards in the batch play no part."""
    torch.manual_seed(0)
    teacher_path = str(tmp_path / "teacher.safetensors")
    teacher = (atari_model.QNetwork(6, 5, screen="average") if teacher_head == "qr" else
               atari_model.ImplicitQuantileNetwork(6, 16, 8, screen="average"))
    with torch.no_grad():  # a teacher whose values differ from action to action
        teacher.head.bias.copy_(torch.linspace(-2, 2, teacher.head.bias.numel()))
    atari_model.save_model(teacher, teacher_path, {"env": "SpaceInvaders-v0"})
    args = bot_6_train.parse_args(["--head", "iqn", "--n-act-taus", "8", "--embedding-dim", "16", "--learning-rate",
                                   "1e-3", "--batch-size", "4", "--teacher", teacher_path])
    args.bf16 = False
    student = distill.Student(6, args, torch.device("cpu"))
    replay = OneBatch(returns=[100.0, -100.0, 50.0, 0.0], discounts=[0.0, 0.0, 0.0, 0.0])
    states = torch.from_numpy(replay.batch.states)
    with torch.no_grad():
        wanted = student.teacher.q_values(states)
        before = (student.online.q_values(states) - wanted).abs().max().item()
    for _ in range(300):
        student.learn(replay)
    with torch.no_grad():
        after = (student.online.q_values(states) - wanted).abs().max().item()
    assert before > 0.5 and after < 0.15 * before  # the teacher's values of all 6 actions, not the returns


def test_a_student_learns_the_teacher_s_choices_where_its_values_lie_close(tmp_path):
    """The teacher's six values of a state lie within a few hundredths of a common level, as the
    shipped network's do: the student's greedy action becomes the teacher's on each state (without
    the KL term it did not within as many updates; docs/experiments/09-distilled-students.md measured
    both losses on the shipped network's own states)."""
    # the teacher's quantiles of the 4 states: 3 + 0.02 x the action's rank, its best action another
    # on each state, spread over -0.5..0.5 across its 5 fractions
    ranks = torch.tensor([[5, 0, 1, 2, 3, 4], [0, 5, 1, 2, 3, 4], [1, 0, 5, 2, 3, 4], [2, 0, 1, 5, 3, 4]])
    quantiles = 3.0 + 0.02 * ranks[:, :, None].float() + torch.linspace(-0.5, 0.5, 5)
    teacher_path = str(tmp_path / "teacher.safetensors")
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="average"), teacher_path, {"env": "SpaceInvaders-v0"})
    torch.manual_seed(0)
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--batch-size", "4", "--n-target-taus", "5",
                                   "--teacher", teacher_path])
    args.bf16 = False
    student = distill.Student(6, args, torch.device("cpu"))
    student.teacher = lambda states, fractions: quantiles  # the batch's 4 states, in order
    replay = OneBatch(returns=[0.0] * 4, discounts=[0.0] * 4)
    for _ in range(300):
        student.learn(replay)
    with torch.no_grad():
        chosen = student.online.q_values(torch.from_numpy(replay.batch.states)).argmax(1)
    assert chosen.tolist() == ranks.argmax(1).tolist()


def test_a_student_shows_the_teacher_each_stored_state_about_once(tmp_path):
    """The trainer's buffer keeps the teacher's quantiles for a distillation: 40 updates of 8 on
    200 states show the teacher fewer states than the 320 replayed."""
    teacher_path = str(tmp_path / "teacher.safetensors")
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="average"), teacher_path, {"env": "SpaceInvaders-v0"})
    args = bot_6_train.parse_args(["--batch-size", "8", "--num-envs", "2", "--buffer-size", "200", "--teacher",
                                   teacher_path])
    args.bf16 = False
    rng = np.random.default_rng(0)
    replay = bot_6_train.make_replay(args, rng)[0]
    for step in range(100):
        replay.add(rng.integers(0, 256, (2, 84, 84), dtype=np.uint8), np.full(2, step == 0), rng.integers(6, size=2),
                   np.zeros(2, np.float32), np.zeros(2, bool))
    student = distill.Student(6, args, torch.device("cpu"))
    network, shown = student.teacher, []
    student.teacher = lambda states, fractions: shown.append(len(states)) or network(states, fractions)
    for _ in range(40):
        assert np.isfinite(student.learn(replay))
    assert 0 < sum(shown) <= 200 < 40 * 8


def test_the_policy_divergence_is_zero_only_for_the_same_ranking():
    values = torch.tensor([[3.00, 3.01, 3.02], [1.0, 1.0, 1.0]])
    assert distill.policy_divergence(values, values).abs().max() < 1e-6
    assert distill.policy_divergence(values, values + 5.0).abs().max() < 1e-5  # the common level is free
    reversed_ranking = values.flip(dims=[1])
    assert distill.policy_divergence(values, reversed_ranking)[0] > 1.0  # 0.02 apart is a clear choice at T = 0.01


def test_a_teacher_of_another_screen_or_game_is_refused(run_here, tmp_path):
    last = str(tmp_path / "last-screen.safetensors")
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="last"), last, {"env": "SpaceInvaders-v0"})
    breakout = str(tmp_path / "breakout.safetensors")
    atari_model.save_model(atari_model.QNetwork(4, 5, screen="average"), breakout, {"env": "Breakout-v0"})
    for teacher, message in ((last, "sees the last screen: give the student --screen last"),
                             (breakout, "has 4 actions, and SpaceInvaders-v0 6: distil a network of the same game"),
                             (tmp_path / "missing.safetensors", "not found")):
        refused = run_here("bot_6_train.py", "--out", tmp_path / "run", *conftest.tiny(steps=800), "--teacher",
                           teacher)
        assert refused.returncode == 1 and "Traceback" not in refused.stderr
        assert message in refused.stderr.strip().splitlines()[-1]


def test_a_distilled_student_trains_resumes_and_plays(run_here, tmp_path):
    """One command distils the shipped network into a Nature-torso IQN student; a resume keeps the
    teacher, and the student plays as any model does."""
    out = tmp_path / "student"
    student = [*conftest.tiny(steps=1600), "--head", "iqn", "--n-act-taus", 8, "--teacher", SHIPPED]
    first = run_here("bot_6_train.py", "--out", out, *student)
    assert first.returncode == 0, first.stderr
    before = read_checkpoint(out)
    resumed = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 2400)
    assert resumed.returncode == 0, resumed.stderr
    state = read_checkpoint(out)
    assert state["options"]["teacher"] == SHIPPED and before["progress"]["updates"] > 0
    every_layer_learned(before, state)
    # the teacher's quantiles stay where they are, so the loss of fitting them falls: row after row
    # in the first start (14.0, 6.7, 3.9 when measured), and after the resume still under half the first
    losses = [float(r["loss"]) for r in read_rows(out / "train_log.csv") if r["loss"]]
    assert len(losses) == 4 and all(np.isfinite(losses))
    assert losses[0] > losses[1] > losses[2] and losses[3] < 0.5 * losses[0], losses
    assert atari_model.read_card(str(out / "SpaceInvaders-v0.safetensors"))["training_options"]["teacher"] == SHIPPED
    play_lines(run_here("bot_6_dqn.py", "--model", out / "SpaceInvaders-v0.safetensors", "--episodes", 1,
                        "--max-steps", 50), 1)


def test_a_resume_refuses_a_teacher_file_that_changed(run_here, tmp_path):
    teacher = tmp_path / "teacher.safetensors"
    torch.manual_seed(0)
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="average"), str(teacher), {"env": "SpaceInvaders-v0"})
    out = tmp_path / "student"
    assert run_here("bot_6_train.py", "--out", out, *conftest.tiny(steps=800), "--teacher", teacher).returncode == 0
    atari_model.save_model(atari_model.QNetwork(6, 5, screen="average"), str(teacher), {"env": "SpaceInvaders-v0"})
    refused = run_here("bot_6_train.py", "--out", out, "--resume", "--steps", 1600)
    assert refused.returncode == 1 and "is not the network this run began to learn" in refused.stderr.splitlines()[-1]
