"""bot_6_train's checkpoint: the network without Adam's moments, which a resume re-estimates; a
checksum of every tensor; the previous checkpoint kept; never a network with non-finite weights."""

import hashlib
import json
import os

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import atari_model
import bot_6_train
import conftest
import bot_common
from test_bot_6_train import OneBatch
from training import checkpoint, options


def read_file(path):
    with safe_open(str(path), framework="pt") as f:
        return f.metadata(), {key: f.get_tensor(key) for key in f.keys()}


def stored_bytes(path):
    """Each tensor's bytes in a safetensors file, read as the format lays them out: the length of
    the header (8 bytes, little-endian), the header (JSON: each tensor's dtype, shape and offsets
    in the data), then the data."""
    data = path.read_bytes()
    length = int.from_bytes(data[:8], "little")
    header, body = json.loads(data[8:8 + length]), data[8 + length:]
    return {key: body[start:end] for key, (start, end) in
            ((key, entry["data_offsets"]) for key, entry in header.items() if key != "__metadata__")}


def test_the_checkpoint_is_the_network_and_checksums(tiny_run):
    """About the size of the float32 network alone (under 10 MB for the IQN run's): no target
    network, no moments; in the metadata, the SHA-256 of each tensor's bytes in the file."""
    path = tiny_run / checkpoint.NAME
    metadata, tensors = read_file(path)
    network = atari_model.QNetwork(6, bot_6_train.parse_args(conftest.tiny()).n_quantiles)  # the run's network
    assert metadata["format"] == checkpoint.FORMAT
    assert not any(key.startswith("adam.") for key in tensors)
    assert {key for key in tensors if key.startswith("online.")} == {f"online.{k}" for k in network.state_dict()}
    assert 4 * atari_model.parameter_count(network) < path.stat().st_size < 4 * atari_model.parameter_count(network) + 50_000
    sums, stored = json.loads(metadata["sha256"]), stored_bytes(path)
    assert set(sums) == set(stored) == set(tensors)
    assert all(sums[key] == hashlib.sha256(data).hexdigest() for key, data in stored.items())
    assert all(len(data) == tensors[key].numel() * tensors[key].element_size() for key, data in stored.items())
    assert checkpoint.load(str(tiny_run))["adam"] == {}


def test_moments_are_re_estimated_at_learning_rate_zero():
    """Re-estimating leaves the weights as they are; on one batch, whose gradient g is then the
    same each time, Adam's bias-corrected moments come out as exactly g and g^2."""
    torch.manual_seed(0)
    args = bot_6_train.parse_args([*conftest.CHEAP_NETWORK, "--n-quantiles", "3", "--batch-size", "4",
                                   "--moment-updates", "20", "--max-grad-norm", "1e9"])
    args.bf16 = False
    learner = bot_6_train.Learner(6, args, torch.device("cpu"))
    replay = OneBatch(returns=[1.0, -1.0, 0.5, 0.0], discounts=[0.0, 0.0, 0.5, 0.25])
    weights = {k: v.clone() for k, v in learner.online.state_dict().items()}
    learner.updates = 5
    checkpoint.estimate_moments(learner, replay)
    assert learner.updates == 5  # no update counted, no target copy
    assert all(torch.equal(v, weights[k]) for k, v in learner.online.state_dict().items())
    assert [group["lr"] for group in learner.optimizer.param_groups] == [args.learning_rate]
    gradients = {name: p.grad.clone() for name, p in learner.online.named_parameters()}
    for name, p in learner.online.named_parameters():
        state = learner.optimizer.state[p]
        assert float(state["step"]) == 20
        m = state["exp_avg"] / (1 - 0.9**20)
        v = state["exp_avg_sq"] / (1 - 0.999**20)
        torch.testing.assert_close(m, gradients[name], rtol=1e-4, atol=1e-9)
        torch.testing.assert_close(v, gradients[name] ** 2, rtol=1e-4, atol=1e-12)
    learner.learn(replay)  # then learning goes on, at the learner's rate
    assert learner.updates == 6 and any(not torch.equal(weights[k], v) for k, v in learner.online.state_dict().items())


def test_a_resume_re_estimates_the_moments_and_learns_on(run_here, tiny_copy):
    resumed = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2800, "--moment-updates", 10)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr.count("Adam's moments re-estimated from 10 batches at learning rate 0") == 1
    before, after = (checkpoint.read(str(path)) for path in
                     (tiny_copy / checkpoint.PREVIOUS_NAME, tiny_copy / checkpoint.NAME))
    assert before["progress"]["step"] == 1600 and after["progress"]["step"] == 2800
    assert after["progress"]["updates"] > before["progress"]["updates"]
    assert any(not torch.equal(before["online"][k], after["online"][k]) for k in after["online"])


def write_with_moments(out, state):
    """The run's state as the format before wrote it (v2): Adam's moments in bf16, no checksums,
    as the checkpoint of the IQN run in progress was."""
    metadata, tensors = read_file(os.path.join(out, checkpoint.NAME))
    for name, tensor in state["online"].items():
        if tensor.is_floating_point():
            tensors[f"adam.exp_avg.{name}"] = torch.full_like(tensor, 1e-3, dtype=torch.bfloat16)
            tensors[f"adam.exp_avg_sq.{name}"] = torch.full_like(tensor, 1e-6, dtype=torch.bfloat16)
            tensors[f"adam.step.{name}"] = torch.tensor([float(state["progress"]["updates"])])
    metadata = {key: value for key, value in metadata.items() if key != "sha256"}
    save_file(tensors, os.path.join(out, checkpoint.NAME), metadata=dict(metadata, format=checkpoint.WITH_MOMENTS))


def test_a_checkpoint_with_moments_resumes_with_them(run_here, tiny_copy):
    state = checkpoint.load(str(tiny_copy))
    write_with_moments(str(tiny_copy), state)
    loaded = checkpoint.load(str(tiny_copy))
    assert set(loaded["adam"]) == {k for k, v in state["online"].items() if v.is_floating_point()}
    assert float(loaded["adam"]["head.weight"]["exp_avg_sq"][0, 0]) == pytest.approx(1e-6, rel=0.01)
    args = bot_6_train.parse_args([])
    options.from_checkpoint(args, loaded, renew=False)
    args.bf16 = False
    learner = bot_6_train.Learner(6, args, torch.device("cpu"))
    checkpoint.restore_learner(learner, loaded)
    assert "learn" not in vars(learner)  # the moments are in the file: nothing to re-estimate first
    moments = learner.optimizer.state[learner.online.head.weight]
    assert float(moments["step"]) == state["progress"]["updates"]
    resumed = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2800)
    assert resumed.returncode == 0, resumed.stderr
    assert "re-estimated" not in resumed.stderr
    metadata, _ = read_file(tiny_copy / checkpoint.NAME)
    assert metadata["format"] == checkpoint.FORMAT  # written anew in the small format
    assert read_file(tiny_copy / checkpoint.PREVIOUS_NAME)[0]["format"] == checkpoint.WITH_MOMENTS


def test_a_damaged_checkpoint_is_refused_and_the_previous_one_named(run_here, tiny_copy):
    assert run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2000).returncode == 0
    path = tiny_copy / checkpoint.NAME
    data = bytearray(path.read_bytes())
    data[-20000:-20000 + 4096] = b"\xff" * 4096  # inside the tensors: the file still parses
    path.write_bytes(bytes(data))
    refused = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2400)
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    last = refused.stderr.strip().splitlines()[-1]
    assert "does not match its checksum" in last and str(path) in last
    assert f"the one before it, of step 1600, is {tiny_copy / checkpoint.PREVIOUS_NAME}" in last
    (tiny_copy / checkpoint.PREVIOUS_NAME).replace(path)  # as the message says
    resumed = run_here("bot_6_train.py", "--out", tiny_copy, "--resume", "--steps", 2400)
    assert resumed.returncode == 0, resumed.stderr
    assert checkpoint.read(str(path))["progress"]["step"] == 2400


def test_non_finite_weights_are_never_saved(tiny_copy, tmp_path):
    state = checkpoint.load(str(tiny_copy))
    args = bot_6_train.parse_args([])
    options.from_checkpoint(args, state, renew=False)
    args.bf16 = False
    learner = bot_6_train.Learner(6, args, torch.device("cpu"))
    checkpoint.restore_learner(learner, state)
    with torch.no_grad():
        learner.online.head.weight[0, :4] = float("nan")
    written = (tiny_copy / checkpoint.NAME).read_bytes()
    with pytest.raises(bot_common.UserError, match="at step 1600 the network has non-finite weights"):
        checkpoint.save(str(tiny_copy), args, state["progress"], learner, np.random.default_rng(0))
    assert (tiny_copy / checkpoint.NAME).read_bytes() == written
    assert not (tiny_copy / checkpoint.PREVIOUS_NAME).exists()
    with pytest.raises(atari_model.ModelError, match="head.weight has non-finite weights"):
        atari_model.save_model(learner.online, str(tmp_path / "m.safetensors"), {})
    assert not (tmp_path / "m.safetensors").exists()
