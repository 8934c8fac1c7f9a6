"""Saving a training run and resuming it: one safetensors file, small enough to commit.

The file holds the online network (float32) and torch's generator state as tensors, with a
SHA-256 checksum of each; the options, the progress counters and the other generators' states as
JSON in its metadata. Two things are left out because a resume rebuilds them:

* the target network: a resumed run starts it as a copy of the online network, as every
  --target-update updates do anyway;
* Adam's two moments (as large as the network): a resume re-estimates them from --moment-updates
  replayed batches at learning rate 0 before its first real update (`estimate_moments`). With
  beta2 = 0.999 the moments forget in about 1000 updates, so those batches give them back
  (docs/experiments/04-resume.md measures the resume against one from the moments kept).

Each save keeps the checkpoint it replaces as checkpoint.previous.safetensors (the disk's, not
git's), so that a damaged file is never the only copy; a network with non-finite weights is never
saved. Nothing in it is unpickled. Checkpoints of earlier versions are read too: those of v2 (with
Adam's moments in bf16, as the IQN run's was) resume with their moments; a `checkpoint.pt` of v1,
written by torch.save, is read with torch's weights-only loader, which builds tensors and plain
containers and nothing else. The next checkpoint is written in the new format.
"""

import hashlib
import json
import os
import random
import shutil
import sys
import warnings

import torch

import bot_common
from training import options

FORMAT = "bot_6_train-checkpoint-v3"
WITH_MOMENTS = "bot_6_train-checkpoint-v2"  # the format before: Adam's moments in bf16, no checksums
NAME = "checkpoint.safetensors"
PREVIOUS_NAME = "checkpoint.previous.safetensors"  # the one a save replaced
LEGACY_NAME = "checkpoint.pt"
MOMENTS = ("exp_avg", "exp_avg_sq")
TRAINED_KEYS = ("step", "frames", "hours")  # progress["trained"]: how far the online network has learned
# Run options newer than the first checkpoints, and the value those checkpoints ran with
OLD_CHECKPOINT_OPTIONS = {"head": "qr", "torso": "nature", "screen": "last", "replay": "uniform", "double_q": "off",
                          "munchausen": "off", "munchausen_alpha": 0.9, "munchausen_tau": 0.03, "teacher": None}


def path_in(out):
    """The checkpoint of the run in `out`: the new file, or one of an earlier version."""
    new, legacy = os.path.join(out, NAME), os.path.join(out, LEGACY_NAME)
    return legacy if os.path.exists(legacy) and not os.path.exists(new) else new


def exists(out):
    return any(os.path.exists(os.path.join(out, name)) for name in (NAME, LEGACY_NAME))


def save(out, args, progress, learner, rng):
    """Write the run's state to OUT/checkpoint.safetensors atomically, the file it replaces kept
    as OUT/checkpoint.previous.safetensors (an earlier-format file is then removed). Refuses a
    network with non-finite weights: the checkpoints on the disk stay as they were."""
    from safetensors.torch import save_file

    tensors = {f"online.{k}": v.detach().cpu().contiguous() for k, v in learner.online.state_dict().items()}
    broken = [k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if broken:
        raise bot_common.UserError(
            f"at step {progress['step']} the network has non-finite weights ({broken[0][len('online.'):]}): "
            f"not saved; {path_in(out)} is the last good checkpoint (try a lower --learning-rate)")
    tensors["rng.torch"] = torch.get_rng_state()
    # the schedules are kept with the progress, as in the checkpoints before recipes
    progress = dict(progress, **{key + "_schedule": args.schedules[key] for key in options.SCHEDULED})
    metadata = {"format": FORMAT, "options": json.dumps(options.run_options(args)), "progress": json.dumps(progress),
                "rng_numpy": json.dumps(rng.bit_generator.state), "rng_python": json.dumps(random.getstate()),
                "sha256": json.dumps({key: checksum(tensor) for key, tensor in tensors.items()})}
    path = os.path.join(out, NAME)
    try:
        bot_common.atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata),
                                before_replace=lambda: keep_previous(out))
    except Exception as error:  # a full or read-only disk: OSError, or safetensors' own error
        raise bot_common.UserError(f"the checkpoint of step {progress['step']} could not be written to {path} "
                                   f"({bot_common.why(error)}); free space there and resume: the checkpoint "
                                   "before it is kept") from None
    legacy = os.path.join(out, LEGACY_NAME)
    if os.path.exists(legacy):
        os.remove(legacy)


def checksum(tensor):
    """SHA-256 of a tensor's bytes, whatever its dtype."""
    return hashlib.sha256(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()).hexdigest()


def keep_previous(out):
    """Keep the checkpoint about to be replaced as OUT/checkpoint.previous.safetensors: a hard
    link (no copy of the bytes) where the file system has them; the checkpoint stays in place."""
    current, previous = os.path.join(out, NAME), os.path.join(out, PREVIOUS_NAME)
    if not os.path.exists(current):
        return

    def link(tmp):
        os.remove(tmp)
        try:
            os.link(current, tmp)
        except OSError:
            shutil.copyfile(current, tmp)

    bot_common.atomic_write(previous, link)


def load(out, asked_by="--resume"):
    """The state of the run in `out`: {options, progress, online, target (None: copy the online),
    adam: {parameter name: {step, exp_avg, exp_avg_sq}} ({} where the file keeps no moments),
    rng_numpy, rng_python, rng_torch}. asked_by: the option that needs it, as messages name it.
    Raises UserError for a missing or unreadable file."""
    path = path_in(out)
    if not os.path.isfile(path):
        then = "start a run without --resume first" if asked_by == "--resume" else "train there first"
        raise bot_common.UserError(f"{asked_by}: no checkpoint at {path}; {then}")
    try:
        state = read_legacy(path) if path.endswith(".pt") else read(path)
    except Exception as error:  # safetensors and torch raise many kinds for a damaged file
        why = str(error).splitlines()[0][:80] if str(error) else type(error).__name__
        raise bot_common.UserError(f"{asked_by}: {path} is not a readable checkpoint ({why}); "
                                   f"{fallback(out)}") from None
    for key, value in OLD_CHECKPOINT_OPTIONS.items():
        state["options"].setdefault(key, value)
    # checkpoints older than an option's schedule ran at one value of it throughout
    for key in options.SCHEDULED:
        state["progress"].setdefault(key + "_schedule", [[0, state["options"][key]]])
    return state


def fallback(out):
    """What to do about a checkpoint that cannot be read: the previous one, where it can."""
    previous = os.path.join(out, PREVIOUS_NAME)
    try:
        step = read(previous)["progress"]["step"]
    except Exception:  # missing or damaged too
        return "start a new run in another --out"
    return f"the one before it, of step {step}, is {previous}: copy it over {os.path.join(out, NAME)} to resume from there"


def read(path):
    """A checkpoint.safetensors: checked against its checksums (v3) before anything is used."""
    from safetensors import safe_open

    with safe_open(path, framework="pt", device="cpu") as f:
        metadata = f.metadata() or {}
        if metadata.get("format") not in (FORMAT, WITH_MOMENTS):
            raise ValueError("not a checkpoint of bot_6_train.py")
        tensors = {key: f.get_tensor(key) for key in f.keys()}
    if metadata["format"] == FORMAT:
        sums = json.loads(metadata["sha256"])
        if not isinstance(sums, dict) or set(sums) != set(tensors):
            raise ValueError("its list of checksums does not name its tensors")
        damaged = next((key for key, tensor in tensors.items() if checksum(tensor) != sums[key]), None)
        if damaged:
            raise ValueError(f"tensor {damaged} does not match its checksum: the file is damaged")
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
    """Load the networks and Adam's moments of `state` into `learner` (its learning rate stays the
    learner's); where the file keeps no moments, the learner re-estimates them before it learns."""
    learner.online.load_state_dict(state["online"])
    learner.target.load_state_dict(state["target"] if state["target"] is not None else state["online"])
    parameters = [name for name, _ in learner.online.named_parameters()]
    optimizer_state = learner.optimizer.state_dict()
    optimizer_state["state"] = {index: state["adam"][name] for index, name in enumerate(parameters)
                                if name in state["adam"]}
    learner.optimizer.load_state_dict(optimizer_state)
    learner.updates = state["progress"]["updates"]
    if learner.updates > 0 and not state["adam"]:
        learner.learn = moments_first(learner)


def begin(args):
    """On --resume, the checkpoint's state, its options restored into args; None for a new run.
    Refuses --refill without --resume or beyond the buffer, and a new run where a checkpoint is."""
    if "refill" in args.explicit and not args.resume:  # a recipe's refill is for the run's resumes
        raise bot_common.UserError("--refill is for --resume: a new run stores --learning-starts steps "
                                   "before learning")
    args.out_made = check_out(args.out)  # only a folder made here is removed if its logs cannot be written
    state = None
    if args.resume:
        state = load(args.out)
        options.from_checkpoint(args, state)
    elif exists(args.out):
        raise bot_common.UserError(f"{path_in(args.out)} exists: continue that run with --resume, "
                                   "or pick another --out")
    if (args.refill or 0) > args.buffer_size:
        raise bot_common.UserError(f"--refill {args.refill}: the run's replay buffer holds {args.buffer_size} "
                                   "transitions; ask for that many or fewer")
    return state


def check_out(out):
    """--out must be a folder this process can write in, before any long work. Makes it if missing;
    True when it did (a folder made here may be removed again if the run writes nothing in it)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise bot_common.UserError(f"--out {out} is a file, not a folder: pick another --out")
    made = not os.path.exists(out)
    try:
        os.makedirs(out, exist_ok=True)
        bot_common.check_room(os.path.join(out, NAME), 1 << 16)  # real bytes: a full disk takes an empty file
    except OSError as error:
        if made and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)  # a folder made here for nothing
        raise bot_common.UserError(f"--out {out}: cannot write there ({bot_common.why(error)}); "
                                   "pick another --out") from None
    return made


def restore(state, learner, rng, args):
    """The run's progress counters: a new run's, or the checkpoint's with its networks, optimizer
    and random generators restored. Refuses a run that has no steps or hours left to train."""
    progress = {"step": 0, "updates": 0, "frames": 0, "hours": 0.0, "games": 0, "starts": 0, "best_eval": -1.0,
                "evals": 0, "evaluated_updates": -1}  # evaluated_updates: learner.updates at the last evaluation
    if state is not None:  # its schedules are args.schedules now (options.from_checkpoint)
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
    if getattr(args, "teacher", None):  # a distillation learns one teacher: the file must not change under it
        from training import distill
        distill.check_teacher(progress, args.teacher)
    return progress


def trained_so_far(progress):
    """How far the online network has learned: the progress at its last update (a checkpoint
    older than that entry gives its own step, frames and hours, true of one written while learning)."""
    return progress.get("trained") or {key: progress[key] for key in TRAINED_KEYS}


def moments_first(learner):
    """learner.learn, which first re-estimates Adam's moments (a checkpoint that keeps none)."""
    learn = learner.learn

    def first_learn(replay):
        del learner.learn  # from now on the learner's own
        estimate_moments(learner, replay)
        return learn(replay)

    return first_learn


def estimate_moments(learner, replay):
    """Adam's moments, which the checkpoint leaves out, from --moment-updates gradient steps of the
    learner at learning rate 0: the weights stay as they are while, for each parameter,

        m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2,

    and Adam's bias correction (1 - b^t) turns the sums of these t steps into averages, so that the
    first real update is scaled as it would have been without the stop. Ctrl-C cuts it short."""
    optimizer = learner.optimizer
    rates = [group["lr"] for group in optimizer.param_groups]
    for group in optimizer.param_groups:
        group["lr"] = 0.0
    done = 0
    stop_requested = getattr(learner, "stop_requested", lambda: False)  # training/supervisor.py: Ctrl-C or SIGTERM
    while done < learner.args.moment_updates and not stop_requested():  # minutes with the defaults
        learner.gradient_step(replay)
        done += 1
    for group, rate in zip(optimizer.param_groups, rates):
        group["lr"] = rate
    print(f"Adam's moments re-estimated from {done} batches at learning rate 0 (the checkpoint keeps none)",
          file=sys.stderr, flush=True)


def say_interrupted(args, step):
    """The trainer's one line at Ctrl-C or SIGTERM (exit 130): what was saved, and how to go on."""
    if args is None or step is None or not exists(args.out):  # before the loop began
        bot_common.fail("interrupted before training began: nothing was saved", code=130)
    bot_common.fail(f"interrupted at step {step}: checkpoint saved in {args.out}; "
                    f"continue with: python bot_6_train.py --out {args.out} --resume", code=130)
