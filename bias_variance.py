"""The tutorial's lesson, measured: how model complexity drives sample complexity on FrozenLake.

Each learner of bot_3, bot_4 and bot_5 is trained over several seeds with its own train
function and its tutorial defaults. Every --eval-every episodes the exact success probability
of its greedy policy is computed (dynamic programming over the environment's transition
table: no sampling noise). Per learner the table gives the sample complexity (episodes until
that probability first reaches --threshold, 0.70 by default: Gymnasium's threshold for
FrozenLake-v1, whose optimum is 0.744), the final success and the parameter count. A CSV holds
every curve, and a PNG shows them.
"""

import argparse
import csv
import multiprocessing
import os

import numpy as np

import bot_3_q_table
import bot_4_q_network
import bot_5_ls
import bot_common

SEEDS = 10  # seeds per learner: 0, 1, ..., SEEDS - 1
EVAL_EVERY = 50  # episodes between exact evaluations of the greedy policy
THRESHOLD = 0.70  # success probability that counts as solved
OUT_DIR = "results"
HIDDEN_EPISODES = 16_000  # 4x the linear network's 4000: room to test "a second layer quadruples it"

# name -> (module, extra train() arguments, training episodes, parameter count on the 4x4 map)
LEARNERS = {
    "Q-table (bot_3)": (bot_3_q_table, {}, bot_3_q_table.NUM_EPISODES, 16 * 4),
    "linear Q-network (bot_4)": (bot_4_q_network, {"hidden": 0}, bot_4_q_network.NUM_EPISODES, 16 * 4),
    "Q-network, 16 hidden": (bot_4_q_network, {"hidden": 16}, HIDDEN_EPISODES, 16 * 16 + 16 + 16 * 4 + 4),
    "Q-network, 64 hidden": (bot_4_q_network, {"hidden": 64}, HIDDEN_EPISODES, 16 * 64 + 64 + 64 * 4 + 4),
    "least squares (bot_5)": (bot_5_ls, {}, bot_5_ls.NUM_EPISODES, 16 * 4),
}


def run_one(task):
    """Train one learner on one seed; return its curve [(episode, exact success), ...]."""
    name, seed, episodes, eval_every = task
    module, extra, default_episodes, _ = LEARNERS[name]
    if module is bot_4_q_network:
        import torch

        torch.set_num_threads(1)  # the processes already use every core
    rng = bot_common.seed_everything(seed)
    env = bot_common.make_frozen_lake()
    bot_common.seed_env(env, seed)
    curve = []

    def record(episode, q_table):
        if episode % eval_every == 0:
            curve.append((episode, bot_common.greedy_success(env, q_table())))

    module.train(env, episodes=episodes or default_episodes, rng=rng, report_every=0, on_episode=record,
                 **extra)
    return curve


def first_reaching(curve, threshold):
    """The first evaluated episode whose success is at least `threshold`, or inf."""
    return next((episode for episode, success in curve if success >= threshold), float("inf"))


def summarize(name, curves, threshold, budget):
    reached = np.array([first_reaching(c, threshold) for c in curves])
    final = np.array([c[-1][1] for c in curves])
    return {"learner": name, "parameters": LEARNERS[name][3], "budget": budget,
            "reached": float(np.isfinite(reached).mean()), "median": float(np.median(reached)),
            "min": float(reached.min()), "max": float(reached.max()),
            "final_mean": float(final.mean()), "final_std": float(final.std())}


def episodes_text(value, budget):
    return f">{budget}" if not np.isfinite(value) else f"{value:.0f}"


def table(rows, threshold):
    header = (f"{'learner':<26} {'params':>6} {'budget':>6}  {'reached ' + format(threshold, '.2f'):>12}  "
              f"{'episodes to reach: median [range]':<34} {'final success':>15}")
    lines = [header, "-" * len(header)]
    for r in rows:
        spread = f"{episodes_text(r['median'], r['budget'])} [{episodes_text(r['min'], r['budget'])}" \
                 f"-{episodes_text(r['max'], r['budget'])}]"
        lines.append(f"{r['learner']:<26} {r['parameters']:>6} {r['budget']:>6}  {r['reached']:>12.0%}  "
                     f"{spread:<34} {r['final_mean']:>7.3f} ± {r['final_std']:.3f}")
    return "\n".join(lines)


def write_csv(path, results):
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["learner", "seed", "episode", "greedy_success"])
            for name, curves in results.items():
                for seed, curve in enumerate(curves):
                    for episode, success in curve:
                        writer.writerow([name, seed, episode, f"{success:.6f}"])

    bot_common.atomic_write(path, write)


def plot(path, results, rows, threshold, optimum):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [3, 2]})
    for (name, curves), color in zip(results.items(), plt.cm.tab10.colors):
        length = min(len(c) for c in curves)
        episodes = np.array([e for e, _ in curves[0][:length]])
        success = np.array([[s for _, s in c[:length]] for c in curves])
        mean, std = success.mean(axis=0), success.std(axis=0)
        left.plot(episodes, mean, color=color, label=name)
        left.fill_between(episodes, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=color, alpha=0.15)
    left.axhline(optimum, color="black", linestyle="--", linewidth=1, label=f"optimum within 100 steps ({optimum:.3f})")
    left.axhline(threshold, color="grey", linestyle=":", linewidth=1, label=f"threshold ({threshold:.2f})")
    left.set_xlabel("training episodes")
    left.set_ylabel("exact success of the greedy policy")
    left.set_title(f"FrozenLake 4x4: mean and ± 1 std over {len(curves)} seeds")
    left.set_ylim(0, 0.8)
    left.legend(fontsize=8, loc="lower right")
    for r, color in zip(rows, plt.cm.tab10.colors):
        if np.isfinite(r["median"]):
            low, high = r["median"] - r["min"], (r["max"] if np.isfinite(r["max"]) else r["budget"]) - r["median"]
            right.errorbar(r["parameters"], r["median"], yerr=[[low], [high]], fmt="o", color=color, capsize=4,
                           label=f"{r['learner']} ({r['reached']:.0%} reached)")
        else:
            right.plot(r["parameters"], r["budget"], marker="^", color=color, linestyle="none",
                       label=f"{r['learner']} (median not reached in {r['budget']})")
    right.set_xscale("log")
    right.set_xlabel("parameters")
    right.set_ylabel(f"episodes until success >= {threshold:.2f} (median, range)")
    right.set_title("sample complexity against model size")
    right.legend(fontsize=8)
    fig.tight_layout()
    bot_common.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=bot_common.positive_int, default=SEEDS,
                        help="seeds per learner, 0 .. N-1 (default %(default)s)")
    parser.add_argument("--episodes", type=bot_common.positive_int, default=None,
                        help="training episodes for every learner (default: each learner's own: "
                             f"4000, 5000, and {HIDDEN_EPISODES} for the hidden-layer networks)")
    parser.add_argument("--eval-every", type=bot_common.positive_int, default=EVAL_EVERY,
                        help="episodes between exact evaluations (default %(default)s)")
    parser.add_argument("--threshold", type=bot_common.probability, default=THRESHOLD,
                        help="success probability that counts as solved (default %(default)s)")
    parser.add_argument("--jobs", type=bot_common.positive_int, default=bot_common.cpu_cores(),
                        help="parallel processes (default: the number of cores, %(default)s)")
    parser.add_argument("--out", default=OUT_DIR, help="folder for curves.csv and bias_variance.png")
    args = parser.parse_args(argv)
    if args.episodes is not None and args.episodes < args.eval_every:
        parser.error("--episodes must be at least --eval-every")
    return args


def main(argv=None):
    args = parse_args(argv)
    tasks = [(name, seed, args.episodes, args.eval_every) for name in LEARNERS for seed in range(args.seeds)]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        curves = pool.map(run_one, tasks, chunksize=1)
    results = {name: curves[i * args.seeds:(i + 1) * args.seeds] for i, name in enumerate(LEARNERS)}
    rows = [summarize(name, results[name], args.threshold, args.episodes or LEARNERS[name][2]) for name in LEARNERS]
    optimum = bot_common.optimal_success(bot_common.make_frozen_lake())
    print(table(rows, args.threshold))
    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "curves.csv"), results)
    plot(os.path.join(args.out, "bias_variance.png"), results, rows, args.threshold, optimum)
    print(f"\ncurves: {os.path.join(args.out, 'curves.csv')}, figure: {os.path.join(args.out, 'bias_variance.png')}")
    return rows


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
