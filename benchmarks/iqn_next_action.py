"""How much IQN's next action a* depends on which fractions choose it, for a trained IQN network.

    python benchmarks/iqn_next_action.py models/pilot-iqn/checkpoint.safetensors

The trainer takes a* = argmax_a mean_j Z_tau'_j(s', a) from the same N' random fractions that give
the target samples; the IQN paper draws K further fractions to choose a*. This plays 8 games with
the network (1 in 20 actions random) and keeps every third state, then compares, on those states,
the action chosen from N' = 8 random fractions with the one from the K = 32 evenly spaced
fractions that the network acts with, and how far the max over the first lies above the second.
"""

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import atari_model  # noqa: E402
import bot_common  # noqa: E402
import bot_6_train  # noqa: E402
from training import checkpoint, models, options  # noqa: E402


def played_states(network, steps=300, games=8, seed=0):
    """Frame stacks from `games` games played by the network, every third step."""
    rng = np.random.default_rng(seed)
    envs = [atari_model.make_env("SpaceInvaders-v0", network.screen, disable_env_checker=True) for _ in range(games)]
    stack, kept = atari_model.FrameStack(games), []
    for i, env in enumerate(envs):
        stack.reset(i, atari_model.preprocess(env.reset(seed=seed + i)[0]))
    for t in range(steps):
        with torch.no_grad():
            actions = network.q_values(torch.from_numpy(stack.frames)).argmax(1).numpy()
        actions = np.where(rng.random(games) < 0.05, rng.integers(network.n_actions, size=games), actions)
        for i, env in enumerate(envs):
            obs, _, terminated, truncated, _ = env.step(int(actions[i]))
            if terminated or truncated:
                stack.reset(i, atari_model.preprocess(env.reset()[0]))
            else:
                stack.append(i, atari_model.preprocess(obs))
        if t % 3 == 0:
            kept.append(stack.frames.copy())
    return torch.from_numpy(np.concatenate(kept))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="an IQN run's checkpoint.safetensors")
    parser.add_argument("--n-target-taus", type=bot_common.positive_int, default=8)
    args = parser.parse_args(argv)
    from safetensors import SafetensorError

    try:
        state = checkpoint.read(args.checkpoint)
        if state["options"].get("head") != "iqn":
            raise ValueError("not the checkpoint of an IQN run")
    except (OSError, ValueError, KeyError, SafetensorError) as error:
        bot_common.fail(f"{args.checkpoint}: not a readable IQN checkpoint ({str(error)[:80]})")
    torch.manual_seed(0)
    run = bot_6_train.parse_args([])  # the run's options, as --export restores them
    options.restore(run, state, renew=False)
    network = bot_6_train.build_network(run, state["online"]["head.bias"].numel() // models.outputs_per_action(run))
    network.load_state_dict(state["online"])
    network.eval()
    states = played_states(network)
    with torch.no_grad():
        q_acting = network.q_values(states)
        sampled = torch.stack([network(states, network.fractions(len(states), args.n_target_taus)).mean(2)
                               for _ in range(20)])
    top2 = q_acting.topk(2, dim=1).values
    same = (sampled.argmax(2) == q_acting.argmax(1)).float().mean().item()
    print(f"{len(states)} states from step {state['progress']['step']:,}: a* from {args.n_target_taus} random "
          f"fractions is the acting choice ({run.n_act_taus} fractions) in {same:.1%} of 20 draws")
    print(f"median gap between the best and second Q: {top2[:, 0].sub(top2[:, 1]).median():.4f}; "
          f"mean |Q|: {q_acting.abs().mean():.3f}")
    print(f"max_a over random fractions minus max_a over the acting ones, mean: "
          f"{(sampled.max(2).values - q_acting.max(1).values).mean():.4f}")


if __name__ == "__main__":
    main()
