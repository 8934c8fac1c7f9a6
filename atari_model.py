"""The SpaceInvaders Q-network and its frame preprocessing, shared by play and training.

Everything that decides what the network sees lives here, so that `bot_6_dqn.py` (play) and
`bot_6_train.py` (training) can never disagree:

* the screen of each step is the average of the emulator's last two frames or, for networks
  trained before that choice existed, its last frame (`SCREENS`, `make_env`): SpaceInvaders
  draws its lasers on alternate frames only, and after steps of 2 or 4 frames the last frame
  keeps missing the same ones;
* each RGB screen of 210x160 pixels becomes one 84x84 grey uint8 image (`preprocess`);
* the network sees the last 4 such images stacked (`FrameStack`); at the start of a game the
  stack is filled with copies of the first image;
* the network maps that stack to quantiles of the return of each action: at N fixed
  fractions (`QNetwork`, QR-DQN) or at any fraction it is given (`ImplicitQuantileNetwork`,
  IQN); Q(s, a) is the mean of the quantiles, and the agent acts by argmax of Q. Its
  convolutional torso is the Nature DQN's three layers or IMPALA's residual network (`TORSOS`).

Weights are stored as safetensors, with the network's shape and the preprocessing in the
file's metadata and in a small JSON file beside it. Nothing is ever unpickled.
"""

import ctypes
import ctypes.util
import json
import math
import os
import shutil

import cv2
import numpy as np
import torch
from torch import nn

import bot_common

FRAME_SIZE = 84  # frames are downsampled to 84x84, as the tutorial's model expected
STACK = 4  # the last 4 frames are stacked, the tutorial's second input constraint
FORMAT = "spaceinvaders-dqn-v3"  # identifies files written by this module
# v2: no screen in the metadata (the last frame); v1: quantile heads only; same tensors
READABLE_FORMATS = (FORMAT, "spaceinvaders-dqn-v2", "spaceinvaders-qrdqn-v1")
# what the network sees of each step (the game itself is the same either way)
SCREENS = {
    "average": "the average of the last two emulator frames (ALE's color_averaging)",
    "last": "the last emulator frame",
}
SCREEN = "average"  # for new networks; files without a screen in their metadata saw "last"
PREPROCESSING = {  # the rest of the preprocessing, the same for every network
    "frame_size": FRAME_SIZE,
    "stack": STACK,
    "colour": "grey (cv2.COLOR_RGB2GRAY)",
    "resize": "cv2.INTER_AREA",
    "stack_start": "first frame repeated",
}


class ModelError(bot_common.UserError):
    """A model file that cannot be used; the message names the file and what to do."""


def make_env(env_id, screen, **kwargs):
    """An Atari environment whose observations are the given screen (a key of SCREENS).

    ALE's colour averaging only changes the picture: rewards, lives and the game's course are
    those of the plain environment. The emulator applies it when the game is loaded, which
    reset(seed=...) does, so seed the environment before its first step."""
    env = bot_common.make_env(env_id, **kwargs)
    ale = getattr(env.unwrapped, "ale", None)
    if ale is None:
        env.close()
        raise bot_common.UserError(f"{env_id} is not an Atari game of ale-py: bot_6 plays Atari games only")
    ale.setBool("color_averaging", screen == "average")
    return env


def preprocess(rgb_frame):
    """One 210x160x3 RGB frame -> one 84x84 grey uint8 image."""
    grey = cv2.cvtColor(rgb_frame, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)


class FrameStack:
    """The last `STACK` preprocessed frames of each of `n` games, as one uint8 array [n, 4, 84, 84]."""

    def __init__(self, n):
        self.frames = np.zeros((n, STACK, FRAME_SIZE, FRAME_SIZE), dtype=np.uint8)

    def reset(self, i, frame):
        """Game i starts: every slot holds its first frame."""
        self.frames[i] = frame

    def push(self, frames, rows=None):
        """Append frames[k] to game k's stack: every game, or those where the mask `rows` is True."""
        if rows is None:
            self.frames[:, :-1] = self.frames[:, 1:]
            self.frames[:, -1] = frames
        else:
            self.frames[rows, :-1] = self.frames[rows, 1:]
            self.frames[rows, -1] = frames[rows]

    def append(self, i, frame):
        """Append one frame to game i's stack."""
        self.frames[i, :-1] = self.frames[i, 1:]
        self.frames[i, -1] = frame

    @property
    def newest(self):
        return self.frames[:, -1]


class QNetwork(nn.Module):
    """A convolutional torso with a quantile head (QR-DQN): uint8 [B, 4, 84, 84] -> [B, A, N].

    For each action it predicts N quantiles of the return, at the fixed fractions
    tau_i = (2i + 1) / 2N; Q(s, a) is their mean. `screen` (a key of SCREENS) is what it is
    trained to see: not part of its shape, so not in config(), but kept in its file's metadata.
    """

    head_kind = "qr"

    def __init__(self, n_actions, n_quantiles, screen="last", torso="nature"):
        super().__init__()
        self.n_actions, self.n_quantiles, self.screen = n_actions, int(n_quantiles), known_screen(screen)
        self.torso_kind = torso
        convolutions, features = torso_convolutions(torso)
        self.torso = nn.Sequential(*convolutions, nn.Linear(features, HIDDEN), nn.ReLU(inplace=True))
        self.head = nn.Linear(HIDDEN, n_actions * self.n_quantiles)
        # channels_last runs the convolutions about twice as fast on CPUs
        self.to(memory_format=torch.channels_last)

    def fractions(self, batch_size, n=None):
        """The quantile fractions the outputs stand for, [B, N]: fixed for QR-DQN (n is ignored)."""
        return midpoint_fractions(self.n_quantiles, self.head.weight.device).expand(batch_size, -1)

    def forward(self, frames, taus=None):
        """The N quantiles of each action's return, [B, A, N] (taus: the fixed fractions, unused)."""
        return self.head(self.torso(as_input(frames))).view(-1, self.n_actions, self.n_quantiles)

    def quantiles(self, frames):
        """The quantiles that Q(s, a) averages, [B, A, N], at the fractions of fractions()."""
        return self.forward(frames)

    def q_values(self, frames):
        """Q(s, a), [B, A]: the mean of the quantiles."""
        return self.quantiles(frames).mean(dim=2)

    def config(self):
        """What rebuilds the network: network_from_config(config())."""
        return with_torso({"n_actions": self.n_actions, "n_quantiles": self.n_quantiles}, self.torso_kind)


class ImplicitQuantileNetwork(nn.Module):
    """IQN (Dabney et al. 2018): the quantile of the return at any fraction tau in (0, 1).

    Z_tau(s, a) = f(psi(s) * phi(tau))_a: psi(s) the torso's convolutional features (3136 of
    the Nature torso's), phi(tau) = ReLU(W cos(pi i tau) + b) for i = 0..63, the same width,
    multiplied into them feature by feature; then the 512-unit layer and one output per action.
    Training draws the fractions at random; acting takes Q(s, a) as the mean over
    `n_act_taus` evenly spaced fractions (the midpoint rule for the mean over tau ~ U(0, 1)).
    """

    head_kind = "iqn"

    def __init__(self, n_actions, embedding_dim=64, n_act_taus=32, screen="last", torso="nature"):
        super().__init__()
        self.n_actions, self.screen = n_actions, known_screen(screen)
        self.embedding_dim, self.n_act_taus = int(embedding_dim), int(n_act_taus)
        self.torso_kind = torso
        convolutions, features = torso_convolutions(torso)
        self.torso = nn.Sequential(*convolutions)
        self.tau_embedding = nn.Linear(self.embedding_dim, features)
        self.hidden = nn.Linear(features, HIDDEN)
        self.head = nn.Linear(HIDDEN, n_actions)
        self.register_buffer("frequencies", torch.arange(self.embedding_dim) * math.pi, persistent=False)
        self.to(memory_format=torch.channels_last)

    def fractions(self, batch_size, n):
        """n fractions drawn uniformly from (0, 1) for each of batch_size states, [B, n]."""
        return torch.rand(batch_size, n, device=self.head.weight.device)

    def forward(self, frames, taus):
        """The quantiles of each action's return at fractions taus [B, N], [B, A, N]."""
        features = self.torso(as_input(frames))  # [B, F], F = 3136 for the Nature torso
        embedded = torch.relu(self.tau_embedding(torch.cos(taus[..., None] * self.frequencies)))  # [B, N, F]
        hidden = torch.relu(self.hidden(features[:, None, :] * embedded))  # [B, N, 512]
        return self.head(hidden).transpose(1, 2)  # [B, A, N]

    def quantiles(self, frames):
        """The quantiles at n_act_taus evenly spaced fractions, [B, A, K]: those acting averages."""
        taus = midpoint_fractions(self.n_act_taus, self.head.weight.device).expand(len(frames), -1)
        return self.forward(frames, taus)

    def q_values(self, frames):
        """Q(s, a), [B, A]: the mean of the quantiles at n_act_taus evenly spaced fractions."""
        return self.quantiles(frames).mean(dim=2)

    def config(self):
        return with_torso({"n_actions": self.n_actions, "head": "iqn", "embedding_dim": self.embedding_dim,
                           "n_act_taus": self.n_act_taus}, self.torso_kind)


HIDDEN = 512  # units of the fully connected layer after the torso
# the convolutional torsos a network can have; the first is the one of files that name none
TORSOS = {
    "nature": "the Nature DQN's three convolutions (3136 features)",
    "impala": "IMPALA's residual network: three stacks of a convolution, a max pool and two residual "
              "blocks, 16, 32 and 32 channels (3872 features)",
    "impala-half": "IMPALA's residual network at half the channels: 8, 16 and 16 (1936 features; about "
                   "2.5 times cheaper to train in float32)",
    "impala-pooled": "IMPALA's residual network, its 11x11 maps max-pooled to 6x6, as in Beyond The Rainbow "
                     "(1152 features: the layers after it 3.4 times smaller)",
}
# the same torsos, named short (curves' titles)
TORSO_NAMES = {"nature": "Nature DQN", "impala": "IMPALA", "impala-half": "half-width IMPALA",
               "impala-pooled": "pooled IMPALA"}
# the IMPALA torsos: each stack's channels, and the side the last maps are max-pooled to (None: they keep 11)
IMPALA_SHAPES = {"impala": ((16, 32, 32), None), "impala-half": ((8, 16, 16), None),
                 "impala-pooled": ((16, 32, 32), 6)}


def known_screen(screen):
    if screen not in SCREENS:
        raise ValueError(f"unknown screen {screen!r}")
    return screen


def midpoint_fractions(n, device):
    """The fractions (2i + 1) / 2n, i = 0..n-1: the middles of n equal parts of (0, 1)."""
    return (torch.arange(n, device=device) + 0.5) / n


def nature_convolutions():
    """The Nature DQN's three convolutions, flattened: [B, 4, 84, 84] -> [B, 3136]."""
    return [nn.Conv2d(STACK, 32, kernel_size=8, stride=4), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(inplace=True),
            nn.Flatten()]


class ResidualBlock(nn.Module):
    """x + conv(ReLU(conv(ReLU(x)))), two 3x3 convolutions that keep the size and the channels."""

    def __init__(self, channels):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, kernel_size=3, padding=1)

    def forward(self, x):
        return x + self.conv2(torch.relu(self.conv1(torch.relu(x))))


def impala_convolutions(stacks, pooled_side=None):
    """IMPALA's torso (Espeholt et al. 2018), as in Dopamine's IQN: per stack, a 3x3 convolution,
    a 3x3 max pool of stride 2 (84 -> 42 -> 21 -> 11) and two residual blocks; [B, 4, 84, 84] ->
    [B, stacks[-1] * 11 * 11]. With pooled_side, each of the last maps is max-pooled to that side
    first (adaptively: windows of 2 or 3 cells), for [B, stacks[-1] * pooled_side ** 2]."""
    layers, channels_in = [], STACK
    for channels in stacks:
        layers += [nn.Conv2d(channels_in, channels, kernel_size=3, padding=1),
                   nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
                   ResidualBlock(channels), ResidualBlock(channels)]
        channels_in = channels
    pooled = [nn.AdaptiveMaxPool2d(pooled_side)] if pooled_side else []
    return layers + [nn.ReLU(), *pooled, nn.Flatten()]


def torso_convolutions(torso):
    """The layers of a torso named in TORSOS, and how many features they give an 84x84 stack."""
    if torso == "nature":
        return nature_convolutions(), 64 * 7 * 7
    if torso in IMPALA_SHAPES:
        stacks, side = IMPALA_SHAPES[torso]
        return impala_convolutions(stacks, side), stacks[-1] * (side or 11) ** 2
    raise ValueError(f"unknown torso {torso!r}")


def with_torso(config, torso):
    """A network's config, naming its torso unless it is the Nature one (older files name none)."""
    return config if torso == "nature" else dict(config, torso=torso)


def as_input(frames):
    """uint8 frame stacks -> floats in [0, 1]; the layout change is cheaper on the uint8 frames."""
    return frames.contiguous(memory_format=torch.channels_last).float().div_(255.0)


HEADS = {"qr": "QR-DQN", "iqn": "IQN"}  # the heads a network can have, and their algorithms' names


def network_from_config(config, screen="last"):
    """The network that a config() describes (files without "head" hold quantile networks)."""
    config = dict(config)
    head = config.pop("head", "qr")
    if head == "iqn":
        return ImplicitQuantileNetwork(**config, screen=screen)
    if head == "qr" and "n_quantiles" in config:
        return QNetwork(**config, screen=screen)
    raise ValueError(f"no network of head {head!r} with {sorted(config)}")


def parameter_count(module):
    return sum(p.numel() for p in module.parameters())


def card_path(model_path):
    """The JSON file that describes a model: same name, .json instead of .safetensors."""
    return os.path.splitext(model_path)[0] + ".json"


def save_model(network, path, card):
    """Write the weights (safetensors) and their card (JSON) atomically."""
    from safetensors.torch import save_file

    preprocessing = dict(PREPROCESSING, screen=SCREENS[network.screen])
    card = dict(card, format=FORMAT, network=network.config(), preprocessing=preprocessing)
    tensors = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    broken = next((k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)
    if broken:
        raise ModelError(f"{path} not written: the network's {broken} has non-finite weights")
    metadata = {"format": FORMAT, "network": json.dumps(network.config()), "screen": network.screen}
    try:
        bot_common.atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))
        write_card(path, card)
    except Exception as error:  # a full or read-only disk: OSError, or safetensors' own error
        raise ModelError(f"{path} could not be written ({bot_common.why(error)}); free space there, "
                         "or write elsewhere") from None


def copy_model(source, destination):
    """Copy a saved model and its card byte for byte, each atomically (nothing is serialised again)."""
    try:
        for src, dst in ((source, destination), (card_path(source), card_path(destination))):
            bot_common.atomic_write(dst, lambda tmp, src=src: shutil.copyfile(src, tmp))
    except OSError as error:
        raise ModelError(f"{destination} could not be written ({bot_common.why(error)}); free space there, "
                         "or write elsewhere") from None


def write_card(model_path, card):
    bot_common.atomic_write_text(card_path(model_path), json.dumps(card, indent=2, sort_keys=True) + "\n")


def read_card(model_path):
    """The model's JSON card, or {} when there is none or it is unreadable (read_card_strictly says why)."""
    try:
        return read_card_strictly(model_path)
    except ModelError:
        return {}


def read_card_strictly(model_path):
    """The model's JSON card, {} when there is none; ModelError where one is there but is no card:
    not readable, not JSON (its parser's reason and where), or JSON of something else than an object."""
    path = card_path(model_path)
    if not os.path.lexists(path):
        return {}
    try:
        with open(path, encoding="utf-8") as f:
            card = json.load(f)
    except UnicodeDecodeError as error:
        raise ModelError(f"the card {path} is not text (byte {error.start} is not UTF-8)") from None
    except json.JSONDecodeError as error:
        raise ModelError(f"the card {path} is not valid JSON ({error.msg}: line {error.lineno}, "
                         f"column {error.colno})") from None
    except (OSError, ValueError) as error:
        raise ModelError(f"the card {path} cannot be read ({bot_common.why(error)})") from None
    if not isinstance(card, dict):
        raise ModelError(f"the card {path} holds JSON of a {type(card).__name__}, not the object of a card")
    return card


def check_model_file(path):
    """Raise ModelError unless `path` is a file (a folder, a missing file, a pattern the shell did not
    expand); return the hint that load_model's messages end with."""
    hint = "train one with bot_6_train.py, or use the shipped models/SpaceInvaders-v0.safetensors"
    if os.path.isdir(path):
        raise ModelError(f"model file {path} is a folder: give a .safetensors file in it")
    if os.path.exists(path) and not os.path.isfile(path):
        raise ModelError(f"model file {path} is not a regular file (a device or a pipe, not a saved model): {hint}")
    if not os.path.isfile(path):
        unexpanded = " (no file matched the pattern)" if any(c in path for c in "*?[") else ""
        raise ModelError(f"model file {path} not found{unexpanded}: {hint}")
    return hint


def load_model(path, device="cpu"):
    """Load a network saved by `save_model`. Raises ModelError with a one-line explanation."""
    from safetensors import SafetensorError, safe_open

    hint = check_model_file(path)
    try:
        with safe_open(path, framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {key: f.get_tensor(key) for key in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise ModelError(
            f"{path} is not a readable safetensors model ({str(error).splitlines()[0][:80]}); "
            f"it may be truncated or of another format: {hint}"
        ) from None
    if metadata.get("format") not in READABLE_FORMATS:
        raise ModelError(f"{path} is a safetensors file but not a {FORMAT} model: {hint}")
    try:
        # files older than the choice of screen saw the last frame
        network = network_from_config(json.loads(metadata["network"]), screen=metadata.get("screen", "last"))
    except (KeyError, ValueError, TypeError):
        raise ModelError(f"{path} has no valid network description in its metadata: {hint}") from None
    expected = network.state_dict()
    if set(tensors) != set(expected) or any(tensors[k].shape != expected[k].shape for k in expected):
        raise ModelError(f"{path} holds tensors whose names or shapes do not match the network: {hint}")
    network.load_state_dict(tensors)
    network.eval()
    return network.to(device)


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (glibc's malloc.h)
KEEP_FREED = 2**31 - 1  # bytes: free heap kept, and the smallest allocation mapped apart (mallopt takes an int)


def keep_freed_memory():
    """Keep the memory a forward or backward pass frees for the next one; return whether it was set
    (False where the C library is not glibc, as on macOS, Windows or musl: nothing changes there).

    Each update or batch of play allocates its activations afresh (tens of MB on IMPALA's torso) and
    frees them at its end. By default glibc's malloc gives the largest a mapping of their own,
    unmapped when freed, and gives free memory at its heap's top back to the kernel: the next
    pass's first touch of each 4 KB page is then a page fault and the page is zeroed again. With
    both thresholds raised, freed memory stays in the heap for the next pass; what is kept never
    exceeds what was in use at once before, and arrays over 2 GB (the replay buffer) still get
    mappings of their own.
    """
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return mallopt(M_TRIM_THRESHOLD, KEEP_FREED) == 1 and mallopt(M_MMAP_THRESHOLD, KEEP_FREED) == 1


def pick_device(name):
    """'auto' -> cuda when available, else cpu; 'cuda' without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise bot_common.UserError("--device cuda was asked for, but torch sees no CUDA GPU")
    return torch.device(name)


def use_bf16(precision, device):
    """bf16 compute (weights stay float32) where the hardware has it: AMX or AVX512-BF16 CPUs, GPUs.
    precision: "auto", "bf16" or "fp32" (the --precision of training and play).

    On a 2-core Xeon with AMX it makes a gradient update about 1.5 times faster; on a CPU without
    bf16 instructions (AVX2 only, as some AMD EPYCs) it would be emulated, slower than float32, so
    'auto' keeps float32 there.
    """
    if precision == "fp32":
        return False
    if device.type == "cuda":
        supported = torch.cuda.is_bf16_supported()
    else:
        supported = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    if precision == "bf16" and not supported:
        raise bot_common.UserError("--precision bf16: this machine has no fast bf16 arithmetic; use auto or fp32")
    return supported


def arithmetic(bf16):
    """How a network computes, in the words of reports, logs and cards."""
    return "bf16 autocast" if bf16 else "float32"
