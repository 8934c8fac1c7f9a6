"""The benchmarks time the networks they name, whatever the trainer's defaults are."""

import os
import re
import sys

import pytest

import bot_6_train
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import throughput  # noqa: E402
import update_cost  # noqa: E402


def test_each_update_cost_row_builds_the_head_and_torso_its_label_names():
    for label, flags in update_cost.NETWORKS + update_cost.STUDENTS:
        args = bot_6_train.parse_args(flags)
        assert args.head == label.split()[0].rstrip(","), label
        torso = "impala-half" if "impala-half" in label else "impala" if "impala" in label else "nature"
        assert args.torso == torso, label
        if "N = N' = " in label:
            assert args.n_taus == args.n_target_taus == int(label.split()[-1]), label


def test_the_trainer_s_speed_is_timed_on_cleanrl_s_torso():
    args = bot_6_train.parse_args(throughput.TRAINER + throughput.NETWORK)
    assert (args.head, args.torso, args.train_every, args.batch_size) == ("qr", "nature", 4, 32)


# each benchmark, run small: it runs, and prints the figures it promises
import play_speed  # noqa: E402


def test_update_cost_times_every_network_it_names(capsys):
    update_cost.main(["--batch-size", "2", "--repeats", "1", "--threads", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" update ")[0].strip() for line in lines] == [label for label, _ in update_cost.NETWORKS]
    assert all(float(line.split(" ms")[0].split()[-1]) > 0 for line in lines)


def test_update_cost_compares_option_sets_per_agent_step(capsys):
    """--compare: each set of the trainer's options builds its own learner; an agent step costs an
    update per --train-every steps and an acting pass per step of --num-envs games."""
    sets = ["--batch-size 2", "--batch-size 2 --train-every 32 --torso impala-pooled"]
    update_cost.main(["--compare", *sets, "--repeats", "1", "--rounds", "2", "--threads", "1"])
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" update ")[0].strip() for line in lines] == sets
    for line, train_every in zip(lines, (16, 32)):
        least, median, act, step, speed = map(float, re.findall(r"\d+\.\d+", line.split(" update ")[1]))
        assert 0 < least <= median and act > 0
        assert step == pytest.approx(least / train_every + act / 8, abs=0.01)
    assert speed > 0 and lines[0].endswith("1.00x the first's speed")


def test_play_speed_times_the_emulation_and_the_play(capsys):
    play_speed.main(["--games", "2", "--steps", "30", "--threads", "1"])
    alone, played, ratio = capsys.readouterr().out.splitlines()
    assert alone.startswith("emulation alone, 2 games") and played.startswith("bot_6_dqn.play, 2 games, 1 threads")
    assert float(ratio.split()[-1]) > 0


def test_throughput_times_the_trainer_and_the_random_loop():
    quick = ["--steps", "1600", "--learning-starts", "400", "--log-every", "400", "--batch-size", "4", "--num-envs", "4",
             "--buffer-size", "4000", "--eval-games", "1", "--eval-max-steps", "50", "--threads", "1"]
    assert throughput.trainer_speed(os.path.join(ROOT, "bot_6_train.py"), quick, past=800) > 0
    with_resets, steps_alone = throughput.random_loop("last", games=1)
    assert 0 < with_resets < steps_alone
