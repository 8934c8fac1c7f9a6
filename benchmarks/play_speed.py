"""bot_6's play beside the emulation alone: frames a second of each, and their ratio, in one run.

    python benchmarks/play_speed.py                     # the shipped network, 10 games of 2000 steps
    python benchmarks/play_speed.py --n-act-taus 8      # acting on 8 fractions instead of 32

1. The emulation alone: the games bot_6_dqn.py plays side by side (the same environment and
   screen, seeds 0-9), each step's screen preprocessed and pushed onto its frame stack as play
   does, random actions, one thread, no network.
2. `bot_6_dqn.play` on the same games, float32 unless --precision says otherwise, each game cut
   at --steps agent steps (the cost per frame does not depend on how long a game runs).

Both are timed from the making of their environments on: each loads the game twice (about 0.1 s
a time), seconds that a short benchmark would otherwise charge to one side only.

Run it with nothing else busy on the cores.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import atari_model  # noqa: E402
import bot_6_dqn  # noqa: E402
import bot_common  # noqa: E402


def emulation_alone(env_id, screen, games, steps):
    """Frames a second of `games` environments stepped side by side with random actions, with
    play's preprocessing and frame stacks, up to `steps` agent steps a game."""
    import cv2

    cv2.setNumThreads(1)
    start = time.perf_counter()  # from the making of the environments on, as play() is timed
    envs = [atari_model.make_env(env_id, screen, disable_env_checker=True) for _ in range(games)]
    stack = atari_model.FrameStack(games)
    for slot, env in enumerate(envs):
        obs, _ = bot_common.seed_env(env, slot)
        stack.reset(slot, atari_model.preprocess(obs))
    rng, frames = np.random.default_rng(0), 0
    for _ in range(steps):
        for slot, env in enumerate(envs):
            obs, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            if terminated or truncated:  # counted, and a new game in its place
                frames += info["episode_frame_number"]
                obs, _ = env.reset()
                stack.reset(slot, atari_model.preprocess(obs))
            else:
                stack.append(slot, atari_model.preprocess(obs))
    seconds = time.perf_counter() - start
    frames += sum(env.unwrapped.ale.getEpisodeFrameNumber() for env in envs)
    for env in envs:
        env.close()
    return frames / seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=bot_6_dqn.MODEL_PATH, help="the network that plays")
    parser.add_argument("--games", type=bot_common.positive_int, default=bot_6_dqn.NUM_EPISODES,
                        help="games side by side (bot_6_dqn.py's default %(default)s)")
    parser.add_argument("--steps", type=bot_common.positive_int, default=2000, help="agent steps a game")
    parser.add_argument("--threads", type=bot_common.positive_int, default=bot_common.cpu_cores(),
                        help="threads of the network (the emulation runs on one)")
    parser.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    parser.add_argument("--n-act-taus", type=bot_common.positive_int, default=None, metavar="K",
                        help="IQN: act on K fractions (default: the network's own)")
    args = parser.parse_args(argv)
    try:
        network = bot_6_dqn.show_screen(atari_model.load_model(args.model), "model", args.n_act_taus)
        bf16 = atari_model.use_bf16(args.precision, torch.device("cpu"))
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    env_id = atari_model.read_card(args.model).get("env", bot_6_dqn.ENV_ID)
    alone = emulation_alone(env_id, network.screen, args.games, args.steps)
    print(f"emulation alone, {args.games} games, one thread: {alone:.0f} frames/s", flush=True)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    _, frames = bot_6_dqn.play(network, args.games, 0, env_id, max_steps=args.steps, bf16=bf16)
    played = frames / (time.perf_counter() - start)
    taus = f", {network.n_act_taus} fractions" if network.head_kind == "iqn" else ""
    print(f"bot_6_dqn.play, {args.games} games, {args.threads} threads, {atari_model.arithmetic(bf16)}{taus}: "
          f"{played:.0f} frames/s")
    print(f"ratio: {played / alone:.2f}")


if __name__ == "__main__":
    main()
