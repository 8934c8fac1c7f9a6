"""The networks a training run writes: evaluations and the best model, model cards, export and weight averaging."""

import glob
import os
import platform
import sys

import torch

import atari_model
import bot_6_dqn
import bot_common
from training import checkpoint, logs, options

def best_model(out, model_name):
    """Where the best network is kept: --model-name, which a resumed run reads from its checkpoint."""
    return os.path.join(out, model_name + ".safetensors")


def note_missing_best(args, progress):
    """On a resume: say so where the best network so far is missing (a new disk, where OUT/ holds
    only what was copied there, or a new --model-name); keeps_as_best then fills that file anew."""
    best = best_model(args.out, args.model_name)
    if progress["evals"] == 0 or os.path.exists(best):
        return
    print(f"note: {best} is not here: from now on it keeps the best network this start evaluates "
          f"(the run's best evaluation so far, {progress['best_eval']:.1f}, was of a network not in it)",
          file=sys.stderr, flush=True)


def keeps_as_best(mean, progress, best):
    """Count an evaluation's mean in the run's best; return whether its network replaces the one
    in `best`: the file is missing, or it beats the network the file holds (progress["best_kept"];
    a checkpoint from before that entry holds the run's best there)."""
    is_best = not os.path.exists(best) or mean > progress.get("best_kept", progress["best_eval"])
    progress["best_eval"] = max(mean, progress["best_eval"])
    if is_best:
        progress["best_kept"] = mean
    return is_best


def evaluated_dir(out):
    return os.path.join(out, "evaluated")


def evaluated(out, step):
    """Where the network evaluated at `step` is kept."""
    return os.path.join(evaluated_dir(out), f"step-{step:09d}.safetensors")


def evaluated_networks(out):
    """The kept evaluated networks, oldest first (the step in their names is zero-padded)."""
    return sorted(glob.glob(os.path.join(evaluated_dir(out), "step-*.safetensors")))


def note_machine(progress, args):
    """This start's machine and arithmetic, added to progress["machines"] ([[step, machine], ...],
    kept in the checkpoint) where they differ from the last start's: a run resumed on another
    computer says so in its cards. Returns the description."""
    machine = f"{hardware()}, {atari_model.arithmetic(args.bf16)}"
    machines = progress.setdefault("machines", [])  # a checkpoint older than the list begins it here
    if not machines or machines[-1][1] != machine:
        machines.append([progress["step"], machine])
    return machine


def hardware():
    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    if torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(0)} + {os.cpu_count()} CPU cores"
    return f"{os.cpu_count()} CPU cores ({cpu}), no GPU"


def model_card(args, progress):
    """What the JSON card beside a model says of its training: how far the network had learned
    (a network evaluated while the buffer refills is the one of the last update, before the
    start), and the options and schedules it learned with (a schedule's points after its last
    update are left out, those in training hours not yet reached too, and so are the machines of
    starts after it)."""
    trained = checkpoint.trained_so_far(progress)
    schedules = {key + "_schedule": learned_under(filter(options.at_step, args.schedules[key]), trained["step"])
                 for key in options.SCHEDULED}
    run_options = options.run_options(args)
    run_options.update({key: schedules[key + "_schedule"][-1][1] for key in options.SCHEDULED})
    return {"env": args.env, "trained_steps": trained["step"], "trained_frames": trained["frames"],
            "training_hours": round(trained["hours"], 3),
            "trained_on": learned_under(progress.get("machines", []), trained["step"]),  # [[step, machine], ...]
            "algorithm": f"{atari_model.HEADS[args.head]}, n-step returns, replay buffer, target network",
            "training_options": run_options, **schedules,
            "training_eval": {"games": args.eval_games, "best_mean": progress["best_eval"]}}


def learned_under(points, trained_step):
    """The points of a [[step, value], ...] list that the network learned under: the first, and
    those from before its last update."""
    return [point for n, point in enumerate(points) if n == 0 or point[0] < trained_step]


def evaluate(learner, args, progress, stopwatch, device):
    """Play args.eval_games full games with the learner's online network; keep it, and the best model."""
    online = learner.online
    online.eval()
    scores, _ = bot_6_dqn.play(online, args.eval_games, seed=10_000 + progress["evals"], env_id=args.env,
                               device=device, max_steps=args.eval_max_steps)
    online.train()
    progress["evals"] += 1
    summary, hours = bot_6_dqn.score_summary(scores), stopwatch.hours()
    mean = summary["mean"]
    logs.append(logs.eval_log(args.out), logs.EVAL_FIELDS, {
        "step": progress["step"], "frames": progress["frames"], "hours": round(hours, 4),
        "games": len(scores), "score_mean": round(mean, 1), "score_std": round(summary["std"], 1),
        "score_min": summary["min"], "score_max": summary["max"]})
    best = best_model(args.out, args.model_name)
    is_best = keeps_as_best(mean, progress, best)  # before the card, which reports the run's best
    print(f"evaluation at step {progress['step']}: mean {mean:.1f} over {len(scores)} games "
          f"(best so far {progress['best_eval']:.1f})", file=sys.stderr, flush=True)
    # kept in the checkpoint: export_last gives this score while no update came after it
    progress["last_evaluation"] = {"games": len(scores), "mean": round(mean, 1)}
    progress["evaluated_updates"] = learner.updates
    card = dict(model_card(args, progress), evaluation=progress["last_evaluation"])
    # every evaluated network is kept, so that a longer evaluation can choose among them later
    kept = evaluated(args.out, progress["step"])
    atari_model.save_model(online, kept, card)
    if is_best:
        atari_model.copy_model(kept, best)
    plot(args)


def plot(args):
    logs.plot_curve(logs.train_log(args.out), logs.eval_log(args.out), logs.curve(args.out),
                    title=f"{args.env}, {atari_model.HEADS[args.head]} on the {atari_model.TORSO_NAMES[args.torso]} torso")


def export_last(args, build_network):
    """Write the checkpoint's online network as OUT/last.safetensors (with its card); return the path.
    build_network(args, n_actions): the trainer's network for the run's options. Where no update
    came after the last evaluation, the network is the one evaluated, and the card gives its score."""
    state = checkpoint.load(args.out, asked_by="--export")
    options.from_checkpoint(args, state, renew=False)  # the card tells how the checkpoint was trained
    network = build_network(args, int(state["online"]["head.bias"].numel()) // outputs_per_action(args))
    network.load_state_dict(state["online"])
    progress, card = state["progress"], model_card(args, state["progress"])
    if "last_evaluation" in progress and progress.get("evaluated_updates") == progress["updates"]:
        card["evaluation"] = progress["last_evaluation"]
    path = os.path.join(args.out, "last.safetensors")
    atari_model.save_model(network, path, card)
    return path


def outputs_per_action(args):
    return args.n_quantiles if args.head == "qr" else 1


def export_average(args):
    """Write the mean of the weights of the newest `--average` evaluated networks as OUT/average.safetensors.

    Networks of one run a few hundred thousand steps apart lie close enough together that their
    mean is a network too, and often a steadier player than any one of them (weight averaging,
    as in stochastic weight averaging); its card is the newest network's, plus what was averaged.
    """
    folder, kept = evaluated_dir(args.out), evaluated_networks(args.out)
    if not kept:
        raise bot_common.UserError(f"--average {args.average}: {folder} holds no evaluated networks yet (the run "
                                   "has not reached its first evaluation, --eval-every): train on")
    if len(kept) < args.average:
        raise bot_common.UserError(f"--average {args.average}: {folder} holds {len(kept)} "
                                   "evaluated networks; ask for fewer, or train on")
    chosen = kept[-args.average:]
    networks = [atari_model.load_model(path) for path in chosen]
    if any(n.config() != networks[0].config() for n in networks):
        raise bot_common.UserError(f"--average: the networks in {folder} differ in shape")
    if any(n.screen != networks[0].screen for n in networks):
        raise bot_common.UserError(f"--average: the newest {args.average} networks in {folder} were trained "
                                   "on different screens; ask for fewer")
    states = [n.state_dict() for n in networks]
    average = atari_model.network_from_config(networks[0].config(), screen=networks[0].screen)
    average.load_state_dict({key: torch.stack([state[key] for state in states]).mean(dim=0)
                             for key in states[0]})
    card = atari_model.read_card(chosen[-1])
    card.pop("evaluation", None)  # that score was the newest network's, not the average's
    card["averaged"] = {"rule": "mean of the weights", "networks": [os.path.basename(p) for p in chosen]}
    path = os.path.join(args.out, "average.safetensors")
    atari_model.save_model(average, path, card)
    return path
