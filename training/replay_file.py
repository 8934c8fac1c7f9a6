"""Keeping the replay buffer across a stop (--keep-replay on): written beside the checkpoint when
a run stops, read back by --resume in place of a refill.

A resume that refills starts learning from a buffer of its newest 20,000 transitions, replaying
each of them dozens of times; the QR-DQN run of docs/experiments/01-qr-dqn-long-run.md lost ground for about 500,000
steps after each such start. A kept buffer lets learning go on where it stopped. A full one is
about 7 GB (one 84x84 frame and a few bytes per transition), so it is meant for the machine's
own disk, not for git: OUT/replay/ holds one .npy file per field of bot_6_train.ReplayBuffer,
numbers only (read with allow_pickle=False), and manifest.json, written last, which says which
checkpoint the buffer belongs to and holds a SHA-256 checksum of each field: a field that does
not match (damaged on the disk) is not used, and the resume refills. A run killed before a stop leaves a buffer older than its
newest checkpoint; a resume then finds their steps differ and refills as usual.
"""

import hashlib
import json
import os
import shutil
import sys

import numpy as np

import bot_common

FOLDER = "replay"
FORMAT = "bot_6_train-replay-v2"
WITHOUT_CHECKSUMS = "bot_6_train-replay-v1"  # the format before: read back as it is
FIELDS = ("frames", "actions", "rewards", "terminal", "first")  # the arrays of ReplayBuffer, [games, slots, ...]
BYTES_PER_TRANSITION = 84 * 84 + 1 + 4 + 1 + 1  # a frame, the action, the reward and two flags
HEADROOM = 1.5 * 2**30  # memory the rest of a training process takes: torch, the games, the networks
COUNTERS = ("step", "updates", "games", "capacity", "pos", "size")  # the manifest's whole numbers


def check_room(out, transitions, keep):
    """Refuse, before any long work, a buffer of `transitions` that this machine's memory (or,
    with --keep-replay on, the disk of OUT) cannot hold once full: numpy's pages are only taken as
    the buffer fills, so without this a run would start and be killed hours later."""
    need = transitions * BYTES_PER_TRANSITION
    available = available_memory()
    if available is not None and need + HEADROOM > available:
        fits = max(int((available - HEADROOM) / BYTES_PER_TRANSITION) // 10_000 * 10_000, 0)
        raise bot_common.UserError(
            f"--buffer-size {transitions}: the replay buffer needs {need / 2**30:.1f} GiB of memory once full "
            f"(and the rest of training {HEADROOM / 2**30:.1f}), and {available / 2**30:.1f} GiB are available: "
            f"use --buffer-size {fits} or fewer" if fits else "free some memory")
    if keep == "on":
        folder = folder_in(out)
        kept = sum(os.path.getsize(os.path.join(folder, name)) for name in os.listdir(folder)) \
            if os.path.isdir(folder) else 0  # a stop replaces these files
        free = shutil.disk_usage(out).free + kept
        if need > free:
            raise bot_common.UserError(
                f"--keep-replay on: the kept buffer needs {need / 1e9:.1f} GB on the disk of {out} once full, "
                f"and {free / 1e9:.1f} GB are free; free space there, or use --keep-replay off")


def available_memory():
    """Bytes this process can still take: the system's available memory, or less under a cgroup
    limit (a container's) or a limit on its address space (`ulimit -v`, RLIMIT_AS); None where
    none can be read."""
    limits = []
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/statm") as f:  # the address space this process holds already
                held = int(f.read().split()[0]) * resource.getpagesize()
            limits.append(soft - held)
    except (ImportError, OSError, ValueError):
        pass
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        limits.append(int(info["MemAvailable"].split()[0]) * 1024)
    except (OSError, KeyError, ValueError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            used = int(f.read())
        if limit != "max":
            limits.append(int(limit) - used)
    except (OSError, ValueError):
        pass
    return min(limits) if limits else None


def field_checksum(array):
    """SHA-256 of a [games, slots, ...] array, a game at a time (each row is contiguous, even as a
    slice of a buffer that is not yet full), so that nothing is copied."""
    digest = hashlib.sha256()
    for row in array:
        digest.update(memoryview(np.ascontiguousarray(row)).cast("B"))
    return digest.hexdigest()


def folder_in(out):
    return os.path.join(out, FOLDER)


def manifest_path(out):
    return os.path.join(folder_in(out), "manifest.json")


def save(out, replay, progress):
    """Write the stored transitions of `replay` (or of the buffer it draws from) to OUT/replay/,
    tied to the checkpoint of progress["step"], and say so; return how many it wrote. Where the
    disk refuses (full, say), say that instead and return 0: the checkpoint is written already,
    and the next resume refills."""
    try:
        written = write(out, getattr(replay, "storage", replay), progress)  # prioritized replay wraps a ReplayBuffer
    except OSError as error:
        say(f"the replay buffer could not be written to {folder_in(out)} ({bot_common.why(error)}); "
            "the checkpoint is saved, and the next resume refills")
        return 0
    say(f"replay buffer: {written} transitions written to {folder_in(out)}")
    return written


def write(out, storage, progress):
    """The old manifest goes first, so that a stop half-way through leaves no buffer that looks whole."""
    folder = folder_in(out)
    os.makedirs(folder, exist_ok=True)
    if os.path.exists(manifest_path(out)):
        os.remove(manifest_path(out))
    sums = {}
    for field in FIELDS:
        path = os.path.join(folder, field + ".npy")
        if os.path.exists(path):  # the frames file is GB: never two of it on the disk at once
            os.remove(path)
        array = getattr(storage, field)[:, :storage.size]  # a buffer not yet full fills its slots from 0
        bot_common.atomic_write(path, lambda tmp, array=array: write_array(tmp, array))
        sums[field] = field_checksum(array)
    manifest = {"format": FORMAT, "step": progress["step"], "updates": progress["updates"],
                "games": storage.n_envs, "capacity": storage.capacity, "pos": storage.pos, "size": storage.size,
                "sha256": sums}
    bot_common.atomic_write_text(manifest_path(out), json.dumps(manifest))
    return storage.size * storage.n_envs


def write_array(tmp, array):
    with open(tmp, "wb") as f:  # np.save would add ".npy" to the temporary file's name
        np.save(f, array)


def load(out, replay, progress):
    """Fill `replay` (an empty ReplayBuffer) with the buffer kept in OUT/replay/ if it belongs to
    the checkpoint of progress["step"]; return how many transitions it read (0: none fits, refill)."""
    try:
        with open(manifest_path(out)) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        say(f"no replay buffer kept in {folder_in(out)}: refilling")
        return 0
    except (OSError, ValueError) as error:
        say(f"{manifest_path(out)} cannot be read ({error!s:.60}): refilling")
        return 0
    why = mismatch(manifest, replay, progress)
    if why:
        say(f"the replay buffer kept in {folder_in(out)} {why}: refilling")
        return 0
    size = manifest["size"]
    try:
        arrays = {field: np.load(os.path.join(folder_in(out), field + ".npy"), mmap_mode="r", allow_pickle=False)
                  for field in FIELDS}
        for field, array in arrays.items():
            target = getattr(replay, field)
            if array.shape != (replay.n_envs, size) + target.shape[2:] or array.dtype != target.dtype:
                raise ValueError(f"{field}.npy holds {array.dtype} {array.shape}")
        for field, array in arrays.items():
            getattr(replay, field)[:, :size] = array  # read through the map, a part at a time
            if manifest["format"] == FORMAT and \
                    field_checksum(getattr(replay, field)[:, :size]) != manifest["sha256"].get(field):
                raise ValueError(f"{field}.npy does not match its checksum")
    except (OSError, ValueError) as error:
        for field in FIELDS:  # only these slots may have been written: the rest is still untouched zeros
            getattr(replay, field)[:, :size] = 0
        say(f"the replay buffer kept in {folder_in(out)} is damaged ({error!s:.60}): refilling")
        return 0
    replay.pos, replay.size = manifest["pos"], size
    say(f"replay buffer: {size * replay.n_envs} transitions read back from {folder_in(out)}, no refill")
    return size * replay.n_envs


def mismatch(manifest, replay, progress):
    """Why a kept buffer cannot serve this resume, or None."""
    if not isinstance(manifest, dict) or manifest.get("format") not in (FORMAT, WITHOUT_CHECKSUMS):
        return "is not one of bot_6_train.py"
    if any(type(manifest.get(key)) is not int for key in COUNTERS) or \
            (manifest["format"] == FORMAT and not isinstance(manifest.get("sha256"), dict)):
        return "has a damaged manifest"
    if (manifest.get("step"), manifest.get("updates")) != (progress["step"], progress["updates"]):
        return (f"is of step {manifest.get('step')}, the checkpoint of step {progress['step']} "
                "(the run was not stopped cleanly after it)")
    if (manifest.get("games"), manifest.get("capacity")) != (replay.n_envs, replay.capacity):
        return (f"holds {manifest.get('games')} games of {manifest.get('capacity')} slots, this run's buffer "
                f"{replay.n_envs} of {replay.capacity}")
    if not 0 <= manifest.get("pos", -1) < replay.capacity or not 0 < manifest.get("size", 0) <= replay.capacity:
        return "has a damaged manifest"
    return None


def say(message):
    print(message, file=sys.stderr, flush=True)
