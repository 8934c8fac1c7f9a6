"""The two speeds that decide how long training and playing take here, each beside its yardstick.

    python benchmarks/throughput.py             # both (about 5 minutes on 2 cores)
    python benchmarks/throughput.py --only play

1. The trainer at CleanRL's replay ratio (a batch of 32 every 4 environment steps, 8 games):
   `bot_6_train.py --steps 26000 --learning-starts 2000 --train-every 4 --batch-size 32
   --buffer-size 50000 --eval-every 1000000 --log-every 2000 --head qr --torso nature`, the median
   steps_per_s of its log rows past step 6000.
2. `bot_6_dqn.py`'s 10 default games in frames per second, beside a plain loop of random actions
   over the same games' environment, `SpaceInvaders-v0`, on the last-frame screen (the plain
   environment) and on the averaged screen that the shipped network sees (ALE's colour averaging
   costs the emulator time). Each loop plays 10 games in one environment, seeds 0-9, timed with
   its resets and without them.

Run it with nothing else busy on the cores: a second torch process halves both figures.
"""

import argparse
import csv
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import atari_model  # noqa: E402

TRAINER = ["--steps", "26000", "--learning-starts", "2000", "--train-every", "4", "--batch-size", "32",
           "--buffer-size", "50000", "--eval-every", "1000000", "--log-every", "2000"]
# the Nature torso of CleanRL's network, with the trainer's cheaper head; named, since the trainer's
# defaults are one recipe's and may change (a trainer from before --torso had the Nature torso only)
NETWORK = ["--head", "qr", "--torso", "nature"]


def trainer_speed(script, changes=(), past=6000):
    """Median steps/s of the trainer's log rows past step `past` (the first rows hold no learning);
    changes: options that replace TRAINER's (a test runs it small)."""
    folder = os.path.dirname(script)
    usage = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True, cwd=folder)
    network = NETWORK if "--torso" in usage.stdout else NETWORK[:2]
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([sys.executable, script, "--out", out, *TRAINER, *network, *changes], check=True, cwd=folder,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(os.path.join(out, "train_log.csv"), newline="") as f:
            speeds = [float(r["steps_per_s"]) for r in csv.DictReader(f) if int(r["step"]) > past]
    return statistics.median(speeds)


def random_loop(screen, games=10):
    """Frames per second of random actions over `games` full games of SpaceInvaders-v0: counting
    the seeded resets (each loads the game anew, about 0.1 s) and counting the steps alone."""
    env = atari_model.make_env("SpaceInvaders-v0", screen, disable_env_checker=True)
    rng = np.random.default_rng(0)
    frames, stepping, start = 0, 0.0, time.perf_counter()
    for game in range(games):
        env.reset(seed=game)
        started = time.perf_counter()
        while True:
            _, _, terminated, truncated, info = env.step(int(rng.integers(6)))
            if terminated or truncated:
                frames += info["episode_frame_number"]
                break
        stepping += time.perf_counter() - started
    seconds = time.perf_counter() - start
    env.close()
    return frames / seconds, frames / stepping


def play_speed():
    """bot_6_dqn.py's own frames/s line for its 10 default games."""
    output = subprocess.run([sys.executable, os.path.join(ROOT, "bot_6_dqn.py")], check=True, cwd=ROOT,
                            capture_output=True, text=True).stdout
    return float(re.search(r"(\d+) frames/s", output).group(1)), output.splitlines()[-2]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["train", "play"], default=None, help="measure one of the two")
    parser.add_argument("--baseline", metavar="DIR", default=None,
                        help="another checkout whose bot_6_train.py is measured the same way, first")
    args = parser.parse_args(argv)
    if args.only != "play":
        if args.baseline:
            print(f"trainer of {args.baseline}: {trainer_speed(os.path.join(args.baseline, 'bot_6_train.py')):.1f} "
                  "steps/s (median, rows past step 6000)", flush=True)
        print(f"trainer: {trainer_speed(os.path.join(ROOT, 'bot_6_train.py')):.1f} steps/s "
              "(median, rows past step 6000)", flush=True)
    if args.only != "train":
        fps, average = play_speed()
        print(f"bot_6_dqn.py, 10 games: {fps:.0f} frames/s ({average})", flush=True)
        for screen in ("last", "average"):
            with_resets, steps_alone = random_loop(screen)
            print(f"random actions, one environment, {screen} screen: {with_resets:.0f} frames/s "
                  f"({steps_alone:.0f} counting the steps alone)", flush=True)


if __name__ == "__main__":
    main()
