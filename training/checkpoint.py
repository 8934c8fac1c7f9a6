"""Saving a training run and resuming it: one safetensors file, small enough to commit.

The file holds the online network (float32), Adam's two moments in bfloat16 (they only scale
the steps, and bf16 keeps 3 significant digits: half the size) and torch's generator state as
tensors; the options, the progress counters and the other generators' states as JSON in its
metadata. The target network is not stored: a resumed run starts it as a copy of the online
network, as every TARGET_UPDATE updates do anyway. Nothing in it is unpickled.

Checkpoints of earlier versions (`checkpoint.pt`, written by torch.save) are read with torch's
weights-only loader, which builds tensors and plain containers and nothing else; the next
checkpoint is written in the new format.
"""

import json
import os
import random
import warnings

import torch

import bot_common
from training import options

FORMAT = "bot_6_train-checkpoint-v2"
NAME = "checkpoint.safetensors"
LEGACY_NAME = "checkpoint.pt"
MOMENTS = ("exp_avg", "exp_avg_sq")
TRAINED_KEYS = ("step", "frames", "hours")  # progress["trained"]: how far the online network has learned


def path_in(out):
    """The checkpoint of the run in `out`: the new file, or one of an earlier version."""
    new, legacy = os.path.join(out, NAME), os.path.join(out, LEGACY_NAME)
    return legacy if os.path.exists(legacy) and not os.path.exists(new) else new


def exists(out):
    return any(os.path.exists(os.path.join(out, name)) for name in (NAME, LEGACY_NAME))


def save(out, args, progress, learner, rng):
    """Write the run's state to OUT/checkpoint.safetensors atomically (an earlier-format file is then removed)."""
    from safetensors.torch import save_file

    tensors = {f"online.{k}": v.detach().cpu().contiguous() for k, v in learner.online.state_dict().items()}
    parameters = [name for name, _ in learner.online.named_parameters()]  # Adam's state is indexed so
    for index, state in learner.optimizer.state_dict()["state"].items():
        for moment in MOMENTS:
            tensors[f"adam.{moment}.{parameters[index]}"] = state[moment].detach().cpu().to(torch.bfloat16).contiguous()
        tensors[f"adam.step.{parameters[index]}"] = state["step"].detach().cpu().reshape(1).float()
    tensors["rng.torch"] = torch.get_rng_state()
    # the schedules are kept with the progress, as in the checkpoints before recipes
    progress = dict(progress, **{key + "_schedule": args.schedules[key] for key in options.SCHEDULED})
    metadata = {"format": FORMAT, "options": json.dumps(options.run_options(args)), "progress": json.dumps(progress),
                "rng_numpy": json.dumps(rng.bit_generator.state), "rng_python": json.dumps(random.getstate())}
    path = os.path.join(out, NAME)
    bot_common.atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))
    legacy = os.path.join(out, LEGACY_NAME)
    if os.path.exists(legacy):
        os.remove(legacy)


def load(out):
    """The state of the run in `out`: {options, progress, online, target (None: copy the online),
    adam: {parameter name: {step, exp_avg, exp_avg_sq}}, rng_numpy, rng_python, rng_torch}.
    Raises UserError for a missing or unreadable file."""
    path = path_in(out)
    if not os.path.isfile(path):
        raise bot_common.UserError(f"--resume: no checkpoint at {path}; start a run without --resume first")
    try:
        state = read_legacy(path) if path.endswith(".pt") else read(path)
    except Exception as error:  # safetensors and torch raise many kinds for a damaged file
        why = str(error).splitlines()[0][:80] if str(error) else type(error).__name__
        raise bot_common.UserError(f"--resume: {path} is not a readable checkpoint ({why}); "
                                   "start a new run in another --out") from None
    for key, value in options.OLD_CHECKPOINT_OPTIONS.items():
        state["options"].setdefault(key, value)
    # checkpoints older than an option's schedule ran at one value of it throughout
    for key in options.SCHEDULED:
        state["progress"].setdefault(key + "_schedule", [[0, state["options"][key]]])
    return state


def read(path):
    from safetensors import safe_open

    with safe_open(path, framework="pt", device="cpu") as f:
        metadata = f.metadata() or {}
        if metadata.get("format") != FORMAT:
            raise ValueError("not a checkpoint of bot_6_train.py")
        tensors = {key: f.get_tensor(key) for key in f.keys()}
    adam = {}
    for key, tensor in tensors.items():
        if key.startswith("adam."):
            _, field, name = key.split(".", 2)
            adam.setdefault(name, {})[field] = tensor.float().reshape(()) if field == "step" else tensor.float()
    python_state = json.loads(metadata["rng_python"])
    return {"options": json.loads(metadata["options"]), "progress": json.loads(metadata["progress"]),
            "online": {k[len("online."):]: v for k, v in tensors.items() if k.startswith("online.")},
            "target": None, "adam": adam, "rng_torch": tensors["rng.torch"],
            "rng_numpy": json.loads(metadata["rng_numpy"]),
            "rng_python": (python_state[0], tuple(python_state[1]), python_state[2])}


def read_legacy(path):
    """A checkpoint.pt of an earlier version: its tensors, target network and float32 moments as they are."""
    with warnings.catch_warnings():  # a file that is no checkpoint gets one error line, not torch's warning too
        warnings.simplefilter("ignore", UserWarning)
        state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != "bot_6_train-checkpoint-v1":
        raise ValueError("not a checkpoint of bot_6_train.py")
    parameters = [name for name, value in state["online"].items() if value.is_floating_point()]
    adam = {parameters[index]: dict(moments) for index, moments in state["optimizer"]["state"].items()}
    return {"options": state["options"], "progress": state["progress"], "online": state["online"],
            "target": state["target"], "adam": adam, "rng_torch": state["rng_torch"],
            "rng_numpy": state["rng_numpy"], "rng_python": state["rng_python"]}


def restore_learner(learner, state):
    """Load the networks and Adam's moments of `state` into `learner` (its learning rate stays the learner's)."""
    learner.online.load_state_dict(state["online"])
    learner.target.load_state_dict(state["target"] if state["target"] is not None else state["online"])
    parameters = [name for name, _ in learner.online.named_parameters()]
    optimizer_state = learner.optimizer.state_dict()
    optimizer_state["state"] = {index: state["adam"][name] for index, name in enumerate(parameters)
                                if name in state["adam"]}
    learner.optimizer.load_state_dict(optimizer_state)
    learner.updates = state["progress"]["updates"]


def begin(args):
    """On --resume, the checkpoint's state, its options restored into args; None for a new run.
    Refuses --refill without --resume or beyond the buffer, and a new run where a checkpoint is."""
    if "refill" in args.explicit and not args.resume:  # a recipe's refill is for the run's resumes
        raise bot_common.UserError("--refill is for --resume: a new run stores --learning-starts steps "
                                   "before learning")
    state = None
    if args.resume:
        state = load(args.out)
        options.restore(args, state)
    elif exists(args.out):
        raise bot_common.UserError(f"{path_in(args.out)} exists: continue that run with --resume, "
                                   "or pick another --out")
    if (args.refill or 0) > args.buffer_size:
        raise bot_common.UserError(f"--refill {args.refill}: the run's replay buffer holds {args.buffer_size} "
                                   "transitions; ask for that many or fewer")
    return state


def restore(state, learner, rng, args):
    """The run's progress counters: a new run's, or the checkpoint's with its networks, optimizer
    and random generators restored. Refuses a run that has no steps or hours left to train."""
    progress = {"step": 0, "updates": 0, "frames": 0, "hours": 0.0, "games": 0, "starts": 0, "best_eval": -1.0,
                "evals": 0, "evaluated_updates": -1}  # evaluated_updates: learner.updates at the last evaluation
    if state is not None:  # its schedules are args.schedules now (options.restore)
        progress.update({k: v for k, v in state["progress"].items() if not k.endswith("_schedule")})
        restore_learner(learner, state)
        rng.bit_generator.state = state["rng_numpy"]
        random.setstate(state["rng_python"])
        torch.set_rng_state(state["rng_torch"])
    progress["trained"] = trained_so_far(progress)  # the progress at the last update; a new run's: step 0
    if progress["step"] >= args.steps:
        raise bot_common.UserError(f"the run in {args.out} is already at step {progress['step']}: "
                                   f"ask for more with --steps (now {args.steps})")
    if args.hours is not None and progress["hours"] >= args.hours:
        raise bot_common.UserError(f"the run in {args.out} has trained {progress['hours']:.3f} hours: "
                                   f"ask for more with --hours (now {args.hours:g})")
    return progress


def trained_so_far(progress):
    """How far the online network has learned: the progress at its last update (a checkpoint
    older than that entry gives its own step, frames and hours, true of one written while learning)."""
    return progress.get("trained") or {key: progress[key] for key in TRAINED_KEYS}
