"""The benchmarks time the networks they name, whatever the trainer's defaults are."""

import os
import sys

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
