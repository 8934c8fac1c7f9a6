"""bot_6_train.py's options: one declaration each, and what is made from them.

Each option is declared once, as an `Option`: the hyperparameters at the top of bot_6_train.py,
and this command's own options below (`COMMAND_OPTIONS`). From those declarations come the
command line, what a checkpoint keeps of a run, what a resume may change, the check of a recipe
and the table of options in docs/training.md (`python -m training.options` prints it).

What a resume does with an option is its kind:

* fixed: fixes the run (its network, its games, its buffer): kept in the checkpoint; given on the
  command line with --resume, a value unlike the checkpoint's is refused, never silently dropped.
* adjustable: decides only how long the run goes and what is logged, measured and written: kept
  in the checkpoint; given with --resume, a value replaces the checkpoint's.
* scheduled: steers learning and may follow a schedule, a list of points [step, value] (the first
  at step 0; a point [S, v] applies to the steps after S), then points in training hours ["6.4h",
  v]: once the run has trained that long (and passed the points before it) such a point becomes
  one at the step reached, kept so in the checkpoint; given with --resume, a value becomes a new
  point of its schedule from the checkpoint's step on (the schedule's later points are dropped).
* command: this command's only (where to write, how many threads): not kept, not in a recipe.

Where an option's value comes from, first match wins: the command line; on --resume, the run's
checkpoint; the recipe (--recipe FILE, a new run only); its declared default.

A recipe is a JSON file {"about": "...", "from": "OTHER.json", "options": {"learning_rate": ...}}
whose keys are option names with underscores. "from" (optional) names the recipe, in the same
folder, whose options it starts from: it then lists only what it changes. A recipe without "from"
that lists every option of a run replays that run whatever the defaults become; one with "from"
replays it as long as the recipes it starts from stay as they are (tests/test_recipes.py holds
each committed recipe to the options its run ran with). Everything a run will do is fixed when it
starts, and one command replays it.
"""

import argparse
import functools
import importlib
import itertools
import json
import math
import os
import sys
import typing

import atari_model
import bot_common

KINDS = ("fixed", "adjustable", "scheduled", "command")  # what a resume does with an option (above)


class Option(typing.NamedTuple):
    """One option of bot_6_train.py, declared once."""
    name: str  # with underscores: the recipe's key; --learning-rate on the command line is "learning_rate"
    default: object
    type: object  # text -> value (raising argparse.ArgumentTypeError), or the tuple of values allowed, or bool (a flag)
    kind: str  # one of KINDS: what a resume does with it
    help: str
    label: tuple = None  # scheduled: (its name in messages, how the curve labels a value: a format string)
    metavar: str = None
    alone: bool = False  # an option that writes one file and exits: at most one such option in a command

    @property
    def flag(self):
        return "--" + self.name.replace("_", "-")


def hours_limit(text):
    """--hours: a positive number of training hours, or "none" (a recipe's null) for no limit."""
    return None if str(text).lower() == "none" else bot_common.positive_float(text)


COMMAND_OPTIONS = (
    Option("recipe", None, str, "command", "a JSON recipe: the options of a whole run, with schedules for the "
           "scheduled ones", metavar="FILE"),
    Option("out", "runs/mine", str, "command", "folder for the checkpoint, logs, curve and best model"),
    Option("resume", False, bool, "command", "continue the run whose checkpoint is in --out"),
    Option("export", False, bool, "command", "write the checkpoint's current network as OUT/last.safetensors and "
           "exit; its card gives the last evaluation's score where nothing was learned after it", alone=True),
    Option("average", None, bot_common.positive_int, "command", "write the mean of the weights of the newest K "
           "networks in OUT/evaluated as OUT/average.safetensors (with its card) and exit", metavar="K",
           alone=True),
    Option("threads", None, bot_common.positive_int, "command", "CPU threads for torch (none given: one a core "
           "this process may use)"),
    Option("device", "auto", ("auto", "cpu", "cuda"), "command", "where the network runs"),
    Option("precision", "auto", ("auto", "bf16", "fp32"), "command", "arithmetic of the network during training "
           "(auto: bf16 where the hardware is fast at it)"),
)


VARIANTS = ("training.prioritized_replay", "training.munchausen", "training.distill")  # each declares its OPTIONS


@functools.cache  # the declarations are constants: what is made of them is asked for at every step
def declared(hp=None):
    """Every option: this command's, the hyperparameters of bot_6_train.py (or of the module hp), the variants'."""
    hp = hp or importlib.import_module("bot_6_train")  # run as a script, bot_6_train is that module too
    options = COMMAND_OPTIONS + tuple(hp.HYPERPARAMETERS)
    options += sum((importlib.import_module(name).OPTIONS for name in VARIANTS), ())
    assert all(option.kind in KINDS for option in options), "an option of an unknown kind"
    return options


def of_kind(*kinds):
    return tuple(option.name for option in declared() if option.kind in kinds)


def label(option, value):
    """How messages and the curve show a scheduled option's value (a log's text or the value itself)."""
    return option.label[1].format(option.type(str(value)) if callable(option.type) else value)


def run_option_names():
    """What a checkpoint keeps of a run: every option but the command's own."""
    return of_kind("fixed", "adjustable", "scheduled")


def scheduled_options():
    """{name: (its name in messages, a function that labels a value)} of the scheduled options."""
    return {o.name: (o.label[0], lambda value, o=o: label(o, value)) for o in declared() if o.kind == "scheduled"}


def __getattr__(name):
    """The names of the options of each kind, made from the declarations when first asked for:
    RUN_OPTIONS (what a checkpoint keeps), FIXED, ADJUSTABLE, and SCHEDULED ({name: (its name in
    messages, a function that labels a value)})."""
    if name == "RUN_OPTIONS":
        return run_option_names()
    if name in ("FIXED", "ADJUSTABLE"):
        return of_kind(name.lower())
    if name == "SCHEDULED":
        return scheduled_options()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def build_parser(hp):
    """The parser of bot_6_train.py, one argument per declared option."""
    parser = argparse.ArgumentParser(description=hp.__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    alone = parser.add_mutually_exclusive_group()  # each writes one file and exits: asking for two is a mistake
    for option in declared(hp):
        add = (alone if option.alone else parser).add_argument
        if option.type is bool:
            add(option.flag, action="store_true", help=option.help)
        elif isinstance(option.type, tuple):
            add(option.flag, choices=option.type, default=option.default, help=option.help)
        else:
            kind = None if option.type is str else option.type  # a name: a recipe must give it in quotes
            add(option.flag, type=kind, default=option.default, help=option.help, metavar=option.metavar)
    return parser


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
    for key in scheduled_options():
        value = getattr(args, key)
        # a copy: a point in hours becomes a step's in the run's schedule, not in the recipe or the default
        args.schedules[key] = [[0, value]] if key in args.explicit or not isinstance(value, list) else \
            [list(point) for point in value]
        setattr(args, key, args.schedules[key][0][1])
    if args.model_name is None:  # the best network is named after its game (a resume reads the run's own name)
        args.model_name = args.env
    if args.threads is None:
        args.threads = bot_common.cpu_cores()
    return args


def read_recipe(path, parser, inside=()):
    """The options of a recipe file, over those of the recipe it starts from ("from"), checked as
    the command line would check them. inside: the recipes that start from this one, so far."""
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
        if key not in run_option_names():
            refuse(f"{key!r} is not an option a recipe can set")
        if isinstance(value, list) and key not in scheduled_options():
            refuse(f"{key} takes one value, not a list: only {', '.join(scheduled_options())} follow a schedule")
        points = value if key in scheduled_options() and isinstance(value, list) else [[0, value]]
        if not is_schedule(points):
            refuse(f"the schedule of {key} needs points [step, value], whole-number steps, the first at step 0, "
                   f"steps rising, then any points in training hours, rising (as in [[0, 0.0001], [3500000, "
                   f'2.5e-05]] or [[0, 0.0001], ["6.4h", 2.5e-05]]), not {json.dumps(value)[:60]}')
        for point in points:
            point[1] = checked_value(actions[key], point[1], refuse)
        options[key] = points if key in scheduled_options() and isinstance(value, list) else points[0][1]
    base = recipe.get("from")
    if base is None:
        return options
    if not isinstance(base, str):
        refuse(f'"from" names the recipe it starts from, as "pilot-iqn.json", not {json.dumps(base)[:60]}')
    base_path = os.path.join(os.path.dirname(path), base)
    if os.path.abspath(base_path) in inside + (os.path.abspath(path),):
        refuse(f'"from": {base} starts from this recipe itself')
    return {**read_recipe(base_path, parser, inside + (os.path.abspath(path),)), **options}


def point_hours(start):
    """The training hours of a schedule point given in hours ("6.4h"); None for any other start."""
    if not (isinstance(start, str) and start.endswith("h")):
        return None
    try:
        hours = float(start[:-1])
    except ValueError:
        return None
    return hours if math.isfinite(hours) and hours > 0 else None


def is_schedule(points):
    """Points [start, value]: whole-number steps rising from 0, then any in training hours, rising."""
    starts = [p[0] if isinstance(p, list) and len(p) == 2 else None for p in points]
    # a step is a whole number: JSON's true, 1000.5, "a" and null are none
    steps = list(itertools.takewhile(lambda start: type(start) is int, starts))
    hours = [point_hours(start) for start in starts[len(steps):]]
    return bool(steps) and steps[0] == 0 and steps == sorted(set(steps)) and None not in hours and \
        hours == sorted(set(hours))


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


def from_checkpoint(args, state, renew=True):
    """The run's options come from its checkpoint; with `renew`, the adjustable and scheduled ones
    given on the command line replace the checkpoint's (a scheduled one from the checkpoint's step)."""
    if args.recipe and renew:
        raise bot_common.UserError("--recipe starts a new run; --resume continues the recipe kept in the checkpoint")
    given_anew = args.explicit & set(of_kind("adjustable") + tuple(scheduled_options())) if renew else set()
    options, progress = state["options"], state["progress"]
    for key in of_kind("fixed") if renew else ():
        if key in args.explicit and key in options and getattr(args, key) != options[key]:
            flag = "--" + key.replace("_", "-")
            raise bot_common.UserError(
                f"--resume: {flag} {getattr(args, key)} cannot change the run in {args.out}, which has {flag} "
                f"{options[key]} from its start; leave it out, or start a new run in another --out")
    if options.get("head", "qr") not in atari_model.HEADS:  # a head removed since (C51's)
        raise bot_common.UserError(f"--resume: the run's head {options['head']!r} is not one this trainer has "
                                   f"({', '.join(atari_model.HEADS)})")
    for key in run_option_names():  # options added since the checkpoint was written keep their value
        if key in options and key not in given_anew:
            setattr(args, key, options[key])
    for key, (name, _) in scheduled_options().items():
        schedule = [list(point) for point in progress[key + "_schedule"]]
        if key in given_anew and scheduled_value(schedule, progress["step"] + 1) != getattr(args, key):
            print(f"{name} {scheduled_value(schedule, progress['step'] + 1)} -> {getattr(args, key)} "
                  f"from step {progress['step']}", file=sys.stderr, flush=True)
            schedule = [point for point in filter(at_step, schedule)  # before the resume's step; none in hours
                        if point[0] < progress["step"] or point[0] == 0]
            schedule.append([progress["step"], getattr(args, key)])
        args.schedules[key] = schedule
        setattr(args, key, scheduled_value(schedule, progress["step"] + 1))


def at_step(point):
    """Whether a schedule's point is at a step; the others are in training hours, not yet reached."""
    return isinstance(point[0], int)


def scheduled_value(schedule, step):
    """The value in use for the steps leading up to `step` (a change at step S applies after S;
    a point in hours, not yet reached, applies to none)."""
    current = schedule[0][1]
    for point in filter(at_step, schedule):
        if point[0] < step:
            current = point[1]
    return current


def reach_hours(schedule, step, hours):
    """The first point in training hours of a schedule, once `hours` have passed it and `step` has
    passed every point at a step, becomes a point at `step`; returns its hours, or None."""
    due = next((n for n, point in enumerate(schedule) if not at_step(point)), None)
    at_hours = None if due is None else point_hours(schedule[due][0])
    if at_hours is None or hours < at_hours or schedule[due - 1][0] >= step:
        return None
    schedule[due] = [step, schedule[due][1]]
    return at_hours


def run_options(args):
    """What the checkpoint keeps of the options."""
    return {key: getattr(args, key) for key in run_option_names()}


def follow_schedules(args, progress, learner, games, replay, rng, hours):
    """Apply the scheduled options' values for the step about to be played (bot_6_train's loop
    calls it before each step, with the run's training hours so far); return the replay buffer."""
    for key, (name, _) in scheduled_options().items():
        at_hours = reach_hours(args.schedules[key], progress["step"], hours)  # a point in hours becomes a step's
        value = scheduled_value(args.schedules[key], progress["step"] + args.num_envs)
        if value == getattr(args, key):
            continue
        when = f" at {at_hours:g} training hours" if at_hours else ""
        print(f"{name} {getattr(args, key)} -> {value} from step {progress['step']} (scheduled{when})",
              file=sys.stderr, flush=True)
        setattr(args, key, value)
        if key == "learning_rate":
            for group in learner.optimizer.param_groups:
                group["lr"] = value
        elif key == "replay":
            from training import prioritized_replay
            replay = prioritized_replay.drawing(replay, args)
        elif key == "screen":  # the emulators show the new screen from a reset of the game on
            learner.online.screen = learner.target.screen = value
            games.start(int(rng.integers(2**31)), screen=value)
    return replay


def markdown_table(hp=None):
    """The table of every option for docs/training.md: its flag, default, kind and meaning."""
    def shown(value):
        return "none" if value is None else value if isinstance(value, str) else json.dumps(value)

    rows = ["| option | default | on --resume | what it does |", "|---|---|---|---|"]
    for option in declared(hp):
        default = "" if option.type is bool else f"`{shown(option.default)}`"
        choices = f" ({', '.join(option.type)})" if isinstance(option.type, tuple) else ""
        rows.append(f"| `{option.flag}` | {default} | {option.kind} | {option.help}{choices} |".replace("\n", " "))
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown_table())
