"""bot_6_train.py's command line, its recipes, and the schedules of the options that change during a run.

Where an option's value comes from, first match wins: the command line; on --resume, the run's
checkpoint; the recipe (--recipe FILE, a new run only); the hyperparameters at the top of
bot_6_train.py.

A recipe is a JSON file {"about": "...", "options": {"learning_rate": ..., ...}} whose keys are
option names with underscores. A scheduled option (SCHEDULED) may be given as a schedule, a list
of points [step, value]: the first point's step is 0, and a point [S, v] applies to the steps
after S. Everything a run will do is then fixed when it starts, and one command replays it.
"""

import argparse
import json
import sys

import atari_model
import bot_6_dqn
import bot_common
from training import prioritized_replay

# Options that fix the run: kept in the checkpoint, read back on --resume
RUN_OPTIONS = ("env", "screen", "seed", "num_envs", "buffer_size", "batch_size", "replay", "priority_exponent",
               "importance_exponent", "train_every", "learning_starts", "learning_rate", "adam_eps", "gamma",
               "n_step", "head", "torso", "n_quantiles", "n_taus", "n_target_taus", "n_act_taus", "embedding_dim",
               "target_update", "double_q", "munchausen", "munchausen_alpha", "munchausen_tau", "teacher", "epsilon_start", "epsilon_end", "epsilon_steps", "max_grad_norm",
               "eval_every", "eval_games", "eval_max_steps", "log_every", "model_name", "steps", "hours",
               "refill", "keep_replay", "moment_updates")
# Options that only decide how long the run goes and what is logged, measured and written: a
# value given on the command line with --resume replaces the checkpoint's. A new --model-name
# keeps a shipped model apart from the run's later best networks.
ADJUSTABLE = ("steps", "hours", "eval_every", "eval_games", "eval_max_steps", "log_every", "model_name", "refill",
              "keep_replay", "moment_updates")
# Options that steer learning and follow a schedule; given on the command line with --resume, a
# value becomes a new point [step, value] of its schedule from the checkpoint's step on (the
# schedule's later points are dropped). Each key: its name in messages, and how the curve labels it.
SCHEDULED = {"learning_rate": ("learning rate", lambda value: f"lr {float(value):g}"),
             "train_every": ("steps per update", lambda value: f"1 update per {int(value)} steps"),
             "screen": ("screen", lambda value: f"{value} screen"),
             "replay": ("replay", lambda value: f"{value} replay"),
             "double_q": ("double Q", lambda value: f"double Q {value}")}
# Options that fix the run for good (its network, its games, its buffer): given on the command line with
# --resume, a value unlike the checkpoint's is refused, never silently dropped
FIXED = tuple(key for key in RUN_OPTIONS if key not in ADJUSTABLE and key not in SCHEDULED)
# Run options newer than the first checkpoints, and the value those checkpoints ran with
OLD_CHECKPOINT_OPTIONS = {"head": "qr", "torso": "nature", "screen": "last", "replay": "uniform", "double_q": "off",
                          "munchausen": "off", "munchausen_alpha": 0.9, "munchausen_tau": 0.03, "teacher": None}


def build_parser(hp):
    """The parser of bot_6_train.py; hp: the module whose upper-case names are the defaults."""
    parser = argparse.ArgumentParser(description=hp.__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pos = bot_common.positive_int
    add = parser.add_argument
    add("--recipe", metavar="FILE", default=None,
        help="a JSON recipe: the options of a whole run, with schedules for the scheduled ones")
    add("--steps", type=pos, default=hp.STEPS, help="environment steps in all (the run's total, also on --resume)")
    add("--hours", type=hours_limit, default=hp.HOURS,
        help="stop (with a checkpoint, to be resumed) once the run has trained this many hours in all "
             "(none: no limit, the run goes on to its --steps)")
    add("--out", default=hp.OUT_DIR, help="folder for the checkpoint, logs, curve and best model")
    add("--resume", action="store_true", help="continue the run whose checkpoint is in --out")
    # the two export modes each write one file and exit, so asking for both is a mistake
    export_mode = parser.add_mutually_exclusive_group()
    export_mode.add_argument("--export", action="store_true",
        help="write the checkpoint's current network as OUT/last.safetensors and exit; its card "
             "gives the last evaluation's score where nothing was learned after it")
    export_mode.add_argument("--average", type=pos, metavar="K", default=None,
        help="write the mean of the weights of the newest K networks in OUT/evaluated as "
             "OUT/average.safetensors (with its card) and exit")
    add("--threads", type=pos, default=bot_common.cpu_cores(), help="CPU threads for torch")
    add("--seed", type=bot_common.seed_int, default=0, help="seed for every random number generator")
    add("--device", choices=["auto", "cpu", "cuda"], default="auto", help="where the network runs")
    add("--precision", choices=["auto", "bf16", "fp32"], default="auto",
        help="arithmetic of the network during training (auto: bf16 where the hardware is fast at it)")
    add_learning_options(parser, hp)
    return parser


def hours_limit(text):
    """--hours: a positive number of training hours, or "none" (a recipe's null) for no limit."""
    return None if str(text).lower() == "none" else bot_common.positive_float(text)


def add_learning_options(parser, hp):
    """The options of what is learned and how: the hyperparameters at the top of bot_6_train.py."""
    pos, nonneg, posf, prob = (bot_common.positive_int, bot_common.non_negative_int,
                               bot_common.positive_float, bot_common.probability)
    add = parser.add_argument
    add("--env", default=bot_6_dqn.ENV_ID, help="Atari environment id to train and evaluate on")
    add("--screen", choices=sorted(atari_model.SCREENS), default=hp.SCREEN,
        help="what the network sees of each step: the average of the last two emulator frames, or the "
             "last one (scheduled)")
    add("--model-name", default=hp.MODEL_NAME,
        help="file name (without .safetensors) of the best model (default: the game's id, as "
             "SpaceInvaders-v0); may be given anew on --resume, the new file then written by the first "
             "evaluation and by every one that beats the run's best")
    add("--num-envs", type=pos, default=hp.NUM_ENVS, help="games played side by side")
    add("--buffer-size", type=pos, default=hp.BUFFER_SIZE, help="replay buffer size in transitions")
    add("--batch-size", type=pos, default=hp.BATCH_SIZE, help="transitions per gradient update")
    add("--replay", choices=["uniform", "prioritized"], default=hp.REPLAY,
        help="draw replayed transitions uniformly, or in proportion to their last loss^alpha (scheduled)")
    add("--priority-exponent", type=bot_common.non_negative_float, default=hp.PRIORITY_EXPONENT,
        help="alpha of prioritized replay: 0 draws uniformly")
    add("--importance-exponent", type=prob, default=hp.IMPORTANCE_EXPONENT,
        help="beta of prioritized replay: how much of its bias the loss weights undo (1: all)")
    add("--train-every", type=pos, default=hp.TRAIN_EVERY, help="environment steps per gradient update (scheduled)")
    add("--learning-starts", type=nonneg, default=hp.LEARNING_STARTS, help="steps stored before learning")
    add("--refill", type=nonneg, default=hp.REFILL,
        help="on --resume: steps stored in the emptied replay buffer before learning goes on, from the "
             "run's --learning-starts (none given) up to --buffer-size; kept for later resumes, so a "
             "recipe's value serves every resume of its run")
    add("--moment-updates", type=pos, default=hp.MOMENT_UPDATES,
        help="on --resume from a checkpoint without Adam's moments: replayed batches at learning rate 0 "
             "that re-estimate them before learning goes on")
    add("--keep-replay", choices=["off", "on"], default=hp.KEEP_REPLAY,
        help="on: each stop writes the replay buffer to OUT/replay/ (about 7 GB when full: the disk's, not "
             "git's), and --resume reads it back instead of refilling; kept for later resumes")
    add("--learning-rate", type=posf, default=hp.LEARNING_RATE, help="Adam's learning rate (scheduled)")
    add("--adam-eps", type=posf, default=hp.ADAM_EPS, help="Adam's epsilon")
    add("--gamma", type=prob, default=hp.GAMMA, help="discount factor")
    add("--n-step", type=pos, default=hp.N_STEP, help="steps of reward before bootstrapping")
    add("--head", choices=sorted(atari_model.HEADS), default=hp.HEAD,
        help="qr: N quantiles at fixed fractions (QR-DQN); iqn: quantiles at sampled fractions (IQN)")
    add("--torso", choices=list(atari_model.TORSOS), default=hp.TORSO,
        help="the convolutions: nature (the Nature DQN's 3), impala (IMPALA's 15, residual) or impala-half "
             "(IMPALA's at half the channels)")
    add("--n-quantiles", type=pos, default=hp.N_QUANTILES, help="quantiles per action (qr)")
    add("--n-taus", type=pos, default=hp.N_TAUS, help="fractions drawn for the online network's quantiles (iqn: N)")
    add("--n-target-taus", type=pos, default=hp.N_TARGET_TAUS, help="fractions drawn for the target's (iqn: N')")
    add("--n-act-taus", type=pos, default=hp.N_ACT_TAUS, help="fractions that Q(s, a) averages when acting (iqn: K)")
    add("--embedding-dim", type=pos, default=hp.EMBEDDING_DIM, help="cosines that embed a fraction (iqn)")
    add("--target-update", type=pos, default=hp.TARGET_UPDATE, help="gradient updates between target copies")
    add("--double-q", choices=["off", "on"], default=hp.DOUBLE_Q,
        help="on: the online network picks the next action that the target network values (scheduled)")
    add("--munchausen", choices=["off", "on"], default=hp.MUNCHAUSEN,
        help="on: Munchausen's target (the scaled log-policy of the action taken added to the reward, "
             "the soft value of the next state)")
    add("--munchausen-alpha", type=prob, default=hp.MUNCHAUSEN_ALPHA, help="munchausen: the scale of its bonus")
    add("--munchausen-tau", type=posf, default=hp.MUNCHAUSEN_TAU,
        help="munchausen: the temperature of the policy softmax(Q / tau)")
    add("--teacher", metavar="MODEL", default=hp.TEACHER,
        help="a model file whose quantiles the network learns instead of the rewards' (distillation)")
    add("--epsilon-start", type=prob, default=hp.EPSILON_START, help="initial exploration probability")
    add("--epsilon-end", type=prob, default=hp.EPSILON_END, help="final exploration probability")
    add("--epsilon-steps", type=pos, default=hp.EPSILON_STEPS, help="steps over which exploration decays")
    add("--max-grad-norm", type=posf, default=hp.MAX_GRAD_NORM, help="gradient clipping norm")
    add("--eval-every", type=pos, default=hp.EVAL_EVERY, help="steps between evaluations")
    add("--eval-games", type=pos, default=hp.EVAL_GAMES, help="games per evaluation")
    add("--eval-max-steps", type=pos, default=hp.EVAL_MAX_STEPS,
        help="cut evaluation games short after this many steps")
    add("--log-every", type=pos, default=hp.LOG_EVERY, help="steps between rows of train_log.csv")
    add("--checkpoint-minutes", type=posf, default=hp.CHECKPOINT_MINUTES, help="minutes between checkpoints")


def parse_args(argv, hp):
    """The options, each from the command line, the recipe or its default; args.explicit names
    those given on the command line and args.schedules holds the scheduled options' schedules."""
    parser = build_parser(hp)
    unset = object()  # argparse keeps a value the namespace already has unless the option is given
    keys = [action.dest for action in parser._actions if action.dest != "help"]
    args = parser.parse_args(argv, argparse.Namespace(**dict.fromkeys(keys, unset)))
    args.explicit = {key for key in keys if getattr(args, key) is not unset}
    recipe = read_recipe(args.recipe, parser) if args.recipe is not unset and args.recipe else {}
    args.schedules = {}
    for key in keys:
        if getattr(args, key) is unset:
            setattr(args, key, recipe.get(key, parser.get_default(key)))
    for key in SCHEDULED:
        value = getattr(args, key)
        args.schedules[key] = [[0, value]] if key in args.explicit or not isinstance(value, list) else value
        setattr(args, key, args.schedules[key][0][1])
    if args.model_name is None:  # the best network is named after its game (a resume reads the run's own name)
        args.model_name = args.env
    return args


def read_recipe(path, parser):
    """The options of a recipe file, checked as the command line would check them."""
    def refuse(why):
        raise bot_common.UserError(f"--recipe {path}: {why}")

    try:
        with open(path) as f:
            recipe = json.load(f)
    except OSError as error:
        refuse(f"cannot be read ({error.strerror})")
    except ValueError as error:
        refuse(f"is not valid JSON ({error})")
    options = recipe.get("options") if isinstance(recipe, dict) else None
    if not isinstance(options, dict):
        refuse('has no "options" object')
    actions = {a.dest: a for a in parser._actions}
    for key, value in options.items():
        if key not in RUN_OPTIONS:
            refuse(f"{key!r} is not an option a recipe can set")
        if isinstance(value, list) and key not in SCHEDULED:
            refuse(f"{key} takes one value, not a list: only {', '.join(SCHEDULED)} follow a schedule")
        points = value if key in SCHEDULED and isinstance(value, list) else [[0, value]]
        steps = [p[0] if isinstance(p, list) and len(p) == 2 else None for p in points]
        # a step is a whole number: JSON's true, 1000.5, "a" and null are none
        if not points or any(type(step) is not int for step in steps) or steps[0] != 0 or \
                steps != sorted(set(steps)):
            refuse(f"the schedule of {key} needs points [step, value], whole-number steps, the first at step 0, "
                   f"steps rising (as in [[0, 0.0001], [8000000, 2.5e-05]]), not {json.dumps(value)[:60]}")
        for point in points:
            point[1] = checked_value(actions[key], point[1], refuse)
        options[key] = points if key in SCHEDULED and isinstance(value, list) else points[0][1]
    return options


def checked_value(action, value, refuse):
    """A recipe's value for one option, converted and checked by the option's own type and choices."""
    if value is None and action.default is None:
        return None
    if action.type is None and action.choices is None and not isinstance(value, str):
        refuse(f"{action.dest}: expected a name in quotes, not {json.dumps(value)}")
    try:
        converted = action.type(str(value)) if action.type else value
    except argparse.ArgumentTypeError as error:
        refuse(f"{action.dest}: {error}")
    if action.choices is not None and converted not in action.choices:
        refuse(f"{action.dest}: {value!r} is not one of {', '.join(map(str, action.choices))}")
    return converted


def restore(args, state, renew=True):
    """The run's options come from its checkpoint; with `renew`, the adjustable and scheduled ones
    given on the command line replace the checkpoint's (a scheduled one from the checkpoint's step)."""
    if args.recipe and renew:
        raise bot_common.UserError("--recipe starts a new run; --resume continues the recipe kept in the checkpoint")
    given_anew = args.explicit & set(ADJUSTABLE + tuple(SCHEDULED)) if renew else set()
    options, progress = state["options"], state["progress"]
    for key in FIXED if renew else ():
        if key in args.explicit and key in options and getattr(args, key) != options[key]:
            flag = "--" + key.replace("_", "-")
            raise bot_common.UserError(
                f"--resume: {flag} {getattr(args, key)} cannot change the run in {args.out}, which has {flag} "
                f"{options[key]} from its start; leave it out, or start a new run in another --out")
    if options.get("head", "qr") not in atari_model.HEADS:
        raise bot_common.UserError(f"--resume: the run's head {options['head']!r} is not one this trainer has "
                                   f"({', '.join(atari_model.HEADS)})")
    for key in RUN_OPTIONS:  # options added since the checkpoint was written keep their value
        if key in options and key not in given_anew:
            setattr(args, key, options[key])
    for key, (name, _) in SCHEDULED.items():
        schedule = [list(point) for point in progress[key + "_schedule"]]
        if key in given_anew and scheduled_value(schedule, progress["step"] + 1) != getattr(args, key):
            print(f"{name} {scheduled_value(schedule, progress['step'] + 1)} -> {getattr(args, key)} "
                  f"from step {progress['step']}", file=sys.stderr, flush=True)
            schedule = [point for point in schedule if point[0] < progress["step"] or point[0] == 0]
            schedule.append([progress["step"], getattr(args, key)])
        args.schedules[key] = schedule
        setattr(args, key, scheduled_value(schedule, progress["step"] + 1))


def scheduled_value(schedule, step):
    """The value in use for the steps leading up to `step` (a change at step S applies after S)."""
    current = schedule[0][1]
    for start, value in schedule:
        if start < step:
            current = value
    return current


def run_options(args):
    """What the checkpoint keeps of the options."""
    return {key: getattr(args, key) for key in RUN_OPTIONS}


def follow_schedules(args, progress, learner, games, replay, rng):
    """Apply the scheduled options' values for the step about to be played (bot_6_train's loop
    calls it before each step); return the replay buffer to use."""
    for key, (name, _) in SCHEDULED.items():
        value = scheduled_value(args.schedules[key], progress["step"] + args.num_envs)
        if value == getattr(args, key):
            continue
        print(f"{name} {getattr(args, key)} -> {value} from step {progress['step']} (scheduled)", file=sys.stderr,
              flush=True)
        setattr(args, key, value)
        if key == "learning_rate":
            for group in learner.optimizer.param_groups:
                group["lr"] = value
        elif key == "replay":
            replay = prioritized_replay.drawing(replay, args)
        elif key == "screen":  # the emulators show the new screen from a reset of the game on
            learner.online.screen = learner.target.screen = value
            games.start(int(rng.integers(2**31)), screen=value)
    return replay
