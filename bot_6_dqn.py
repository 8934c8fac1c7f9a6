"""Bot 6 -- a deep Q-network, trained by bot_6_train.py, plays SpaceInvaders from pixels."""

import bot_common  # first, so that a Ctrl-C while torch loads ends in one line

if __name__ == "__main__":
    bot_common.stop_quietly_while_loading()

import json
import os
import signal
import sys
import time

import numpy as np
import torch

import atari_model
import games_file
import side_by_side

ENV_ID = "SpaceInvaders-v0"  # the tutorial's game: sticky actions 0.25, 2-4 frames per step
MODEL_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "models", "SpaceInvaders-v0.safetensors")
NUM_EPISODES = 10  # full games, all lives
EVAL_EPSILON = 0.01  # a random action 1% of the time, the usual evaluation setting for Atari
MAX_PARALLEL = 16  # games played side by side, one forward pass for all of them
VIDEO_FPS = 20  # one video frame per agent step (2-4 emulator frames)


def predict_quantiles(network, frames, bf16=False):
    """The quantiles of the return, [B, A, N] in float32, as play chooses from them: the forward
    pass in bf16 autocast when bf16, the result in float32 so that Q, their mean, is not rounded
    to bf16's steps (0.03 wide near Q = 6, more than the usual gap between the two best actions)."""
    with torch.no_grad(), torch.autocast(frames.device.type, dtype=torch.bfloat16, enabled=bf16):
        return network.quantiles(frames).float()


def play(network, episodes, seed, env_id=ENV_ID, epsilon=EVAL_EPSILON, device="cpu",
         max_steps=None, record=None, on_game_end=None, on_frames=None, show_values=False, bf16=False,
         kept_games=None):
    """Play `episodes` full games side by side; return (scores in game order, frames played).

    Up to MAX_PARALLEL games run at once (side_by_side.Games: one environment each, seeded once
    with seed + slot, the next game in a slot whose game ended); one forward pass chooses the
    actions of them all, by argmax of Q(s, a), the mean of the quantiles, or at random with
    probability epsilon. max_steps caps the agent steps of one game (its score so far counts).
    record: a path for a video of game 0. on_game_end(game, score, frames) is called as each game
    ends, on_frames(n) after each step with the emulator frames it played in all games.
    show_values: the video shows beside each screen the quantiles the network predicts for each
    action (value_panel.py). The games show the screen the network was trained on
    (network.screen). bf16: the forward pass in bf16 autocast (the weights stay float32).
    kept_games: a games_file.GamesFile that keeps the actions of the steps, written every few
    minutes and on Ctrl-C or SIGTERM (then games_file.Stopped is raised); where it holds games
    in progress, their steps are played again first (reported as the unbroken run did), and the
    games go on from there.
    """
    with side_by_side.Games(env_id, network.screen, episodes, seed, MAX_PARALLEL, max_steps) as games:
        if network.n_actions != games.n_actions:
            raise atari_model.ModelError(
                f"the model has {network.n_actions} actions but {env_id} has {games.n_actions}: pick its own --env")
        rng = np.random.default_rng(seed)
        video, values = [games.first_screen] if record else [], []  # game 0's screens; its predictions and actions
        if kept_games is not None:  # the steps an earlier run played, played again; those from now on, kept
            kept_games.follow(games, rng, on_game_end, on_frames)
        while games.active:
            if kept_games is not None and kept_games.due():  # the games as they stand, every few minutes and at a stop
                kept_games.save()
            quantiles = predict_quantiles(network, torch.from_numpy(games.stack.frames[games.active]).to(device), bf16)
            actions = quantiles.mean(dim=2).argmax(dim=1).cpu().numpy()  # Q(s, a): the mean of the quantiles
            explore = rng.random(len(actions)) < epsilon
            actions[explore] = rng.integers(games.n_actions, size=int(explore.sum()))
            if show_values and games.playing(0):
                values.append((quantiles[0].cpu().numpy(), int(actions[0])))
            played = games.step(actions, on_game_end, video.append if record else None)
            if on_frames:
                on_frames(played)
        action_names = games.envs[0].unwrapped.get_action_meanings()
    if record:
        if show_values:
            import value_panel

            video = value_panel.annotate(video, values, action_names)
        write_video(record, video)
    return games.scores(), games.frames


def write_video(path, rgb_frames):
    """Write RGB frames as .mp4/.avi (cv2.VideoWriter) or .gif (cv2.imwriteanimation), then read
    the new file back: OpenCV's writers fail without a word on a full disk, leaving an empty or
    cut file, so only a video that holds every frame takes the name (an older one stays until
    then). Anything less gives a UserError."""
    try:
        bot_common.atomic_write(path, lambda tmp: encode_video(tmp, os.path.splitext(path)[1].lower(), rgb_frames))
    except OSError as error:
        raise bot_common.UserError(f"--record {path} could not be written ({bot_common.why(error)})") from None


def encode_video(tmp, extension, rgb_frames):
    import cv2
    import cv2.utils.logging

    # a failing writer, and the reading back of what it left, warn frame by frame: the error says it once
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in rgb_frames]
    if extension == ".gif":
        animation = cv2.Animation()
        animation.frames = bgr
        animation.durations = [1000 // VIDEO_FPS] * len(bgr)
        cv2.imwriteanimation(tmp, animation)
    else:
        height, width = bgr[0].shape[:2]
        fourcc = {".mp4": "mp4v", ".avi": "MJPG"}[extension]
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*fourcc), VIDEO_FPS, (width, height))
        for frame in bgr:
            writer.write(frame)
        writer.release()
    if video_frames(tmp) != len(bgr):
        raise OSError(f"the video encoder left {video_frames(tmp)} of its {len(bgr)} frames (is the disk full?)")


def video_frames(path):
    """How many frames a video file holds, as OpenCV reads it back (0 for an empty or missing one)."""
    import cv2

    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return 0
    saved = os.dup(2)  # OpenCV's AVI reader prints what it finds wrong in a cut file straight to stderr
    try:
        with open(os.devnull, "w") as quiet:
            os.dup2(quiet.fileno(), 2)
            capture, frames = cv2.VideoCapture(path), 0
            while capture.read()[0]:
                frames += 1
            capture.release()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return frames


def print_reward(score):
    """The tutorial's report line for one game."""
    print("Reward: %d" % score, flush=True)


class GamesBar:
    """The progress of the games on the terminal's stderr (none where stderr is not a terminal):
    frames played, games finished, the mean score so far and the time left, estimated from the
    frames of the finished games. The report lines ("Reward: N") go to stdout, as in the tutorial."""

    def __init__(self, episodes, file=None, delay=2.0):
        from tqdm import tqdm

        self.episodes, self.ended, self.frames, self.ended_frames = episodes, [], 0, 0
        # shown after `delay` seconds: the emulator's banner comes first
        self.bar = tqdm(unit=" frames", unit_scale=True, dynamic_ncols=True, mininterval=0.5, file=file, delay=delay,
                        disable=None if file is None else False, desc=f"0/{episodes} games")

    def update(self, frames):
        self.frames += frames
        self.bar.update(frames)

    def game_ended(self, game, score, frames):
        self.bar.clear()
        print_reward(score)
        self.ended.append(score)
        self.ended_frames += frames
        self.bar.set_description(f"{len(self.ended)}/{self.episodes} games", refresh=False)
        self.bar.set_postfix(mean=f"{np.mean(self.ended):.1f}", refresh=False)
        # the games left are expected to last as long as those ended so far
        if len(self.ended) < self.episodes:
            self.bar.total = max(self.frames, round(self.ended_frames / len(self.ended) * self.episodes))
        self.bar.refresh()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.bar.total = self.bar.n  # every game has ended: the bar ends full
        self.bar.close()


def score_summary(scores):
    """Mean, standard deviation (over games), min and max of a list of game scores."""
    return {"mean": float(np.mean(scores)), "std": float(np.std(scores)), "min": min(scores), "max": max(scores)}


def add_play_options(parser):
    """How the games are played: options shared with bot_6_compare.py."""
    parser.add_argument("--env", default=None,
                        help=f"Atari environment id (default: the game the model's card names, else {ENV_ID})")
    parser.add_argument("--epsilon", type=bot_common.probability, default=EVAL_EPSILON,
                        help="probability of a random action at each step (default %(default)s)")
    parser.add_argument("--max-steps", type=bot_common.positive_int, default=None,
                        help="end each game after this many agent steps (default: play to the end)")
    parser.add_argument("--screen", choices=["model", *sorted(atari_model.SCREENS)], default="model",
                        help="what the network is shown of each step: the screen it was trained on "
                             "(default), the average of the last two emulator frames, or the last one")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                        help="where the network runs (default auto: cuda when present)")
    parser.add_argument("--threads", type=bot_common.positive_int, default=bot_common.cpu_cores(),
                        help="CPU threads for the network (default: the number of cores, %(default)s); "
                             "use 1 while another program keeps the cores busy")
    parser.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                        help="arithmetic of the forward pass (default auto: bf16 where the hardware is fast "
                             "at it and two or more games run side by side; one game alone runs faster in "
                             "float32)")
    parser.add_argument("--n-act-taus", type=bot_common.positive_int, default=None, metavar="K",
                        help="IQN networks: Q(s, a) as the mean of the quantiles at K evenly spaced fractions "
                             "(default: the network's own, 32 for the shipped one; fewer cost less)")
    parser.add_argument("--games-file", metavar="PATH", default=None,
                        help="keep the games in progress in PATH (every 5 minutes, and on Ctrl-C or kill): "
                             "the same command run again goes on from them; removed when the games are done")


def show_screen(network, screen, n_act_taus=None):
    """Let the network see `screen` (a key of SCREENS) instead of its own ("model" keeps its own),
    and an IQN network act on n_act_taus fractions (None keeps its own)."""
    if screen != "model":
        network.screen = screen
    if n_act_taus is not None:
        if network.head_kind != "iqn":
            raise bot_common.UserError("--n-act-taus is for IQN networks: a QR-DQN network's quantiles are fixed")
        network.n_act_taus = n_act_taus
    return network


def card_game(path, strict=False):
    """The game a model's card names (ENV_ID where it names none, or there is no card). UserError for a
    card that names something else than an id; for one that cannot be read, too where strict (for
    --save-score), else None (the game is not known) and why on stderr."""
    try:
        card = atari_model.read_card_strictly(path)
    except atari_model.ModelError as error:
        if strict:  # --save-score would write it anew, and lose what it holds
            raise bot_common.UserError(f"--save-score: {error}; it is left as it is: mend it, or move it away, "
                                       "then play again") from None
        print(f"note: {error}: the game it was trained on is not known", file=sys.stderr)
        return None
    game = card.get("env", ENV_ID)
    if not isinstance(game, str) or not game:
        raise bot_common.UserError(f"the card {atari_model.card_path(path)} names the game {json.dumps(game)}, "
                                   'not an environment id: mend its "env", or give --env')
    return game


def choose_game(args, model_paths):
    """args.env: --env where given, else the game the models' cards name (SpaceInvaders-v0 where a
    card names none). Raises UserError for an unknown environment, and for a card that cannot be read
    with --save-score, which would rewrite it. A model played on another game than its card's is
    said so on stderr, once the game is known to exist."""
    strict = getattr(args, "save_score", False)
    games = {path: card_game(path, strict) for path in model_paths}
    known = sorted({game for game in games.values() if game is not None})
    if args.env is None:
        if len(known) > 1:
            raise bot_common.UserError(f"the models were trained on different games ({', '.join(known)}):"
                                       " pick the one to play with --env")
        args.env = known[0] if known else ENV_ID
    bot_common.check_env_id(args.env)
    for path, game in games.items():
        if game is not None and game != args.env:
            print(f"note: {path} was trained on {game}; it plays {args.env}, as --env asks", file=sys.stderr)


def prepare_play(args, model_paths=()):
    """Seeding, threads and memory, the device, the arithmetic (args.bf16) and the game (choose_game)
    of the play options; returns the device. Raises UserError for an unknown environment, a missing
    GPU or --precision bf16 on hardware without it."""
    choose_game(args, model_paths)  # the game checked to exist
    bot_common.seed_everything(args.seed)
    torch.set_num_threads(args.threads)
    atari_model.keep_freed_memory()  # each batch of games reuses the memory the last one freed
    device = atari_model.pick_device(args.device)
    side_by_side = min(args.episodes, MAX_PARALLEL)
    args.bf16 = atari_model.use_bf16(args.precision, device) and (args.precision == "bf16" or side_by_side > 1)
    return device


def games_identity(args, model_paths, device):
    """What fixes the games a command plays, as a --games-file names it: a run that goes on
    from the file must ask for the same games."""
    return {"models": [bot_common.file_digest(path) for path in model_paths], "env": args.env,
            "seed": args.seed, "episodes": args.episodes, "epsilon": args.epsilon, "max_steps": args.max_steps,
            "screen": args.screen, "n_act_taus": args.n_act_taus, "arithmetic": atari_model.arithmetic(args.bf16),
            "device": device.type}


def open_games_file(args, model_paths, device):
    """The --games-file of the command (None without one); says on stderr what it goes on from."""
    kept_games = games_file.open_games_file(args.games_file, games_identity(args, model_paths, device))
    if kept_games is not None and kept_games.going_on_line():
        print(kept_games.going_on_line(), file=sys.stderr)
    return kept_games


def interrupted(record=None):
    """Ctrl-C without a games file. With --record, which refuses one, no video was written either."""
    if record is None:
        bot_common.fail("interrupted: the games so far are not kept (--games-file PATH keeps them, to go on from)",
                        code=130)
    older = " (an older file there is left as it was)" if os.path.exists(record) else ""
    bot_common.fail(f"interrupted: the games so far are not kept, and --record {record} was not written{older}",
                    code=130)


def stopped(args):
    bot_common.fail(f"stopped: the games so far are kept in {args.games_file}; run the same command "
                    f"again to go on from them", code=130)


def check_score_card(args):
    """--save-score, before the games: the card must be the model's own game's, read (one that cannot
    be read is left as it is: choose_game refuses it) and replaceable (a read-only folder, a full disk)."""
    path, card = atari_model.card_path(args.model), atari_model.read_card_strictly(args.model)
    own_game = card.get("env", ENV_ID)  # choose_game has checked it is an id
    if args.env != own_game:  # the card's score is of its own game
        raise bot_common.UserError(f"--save-score records the model's score on {own_game}, its own game: "
                                   f"leave out --env {args.env}")
    try:  # room for the card as it will be, with its score
        bot_common.check_room(path, len(json.dumps(card, indent=2)) + 1024)
    except OSError as error:
        raise bot_common.UserError(f"--save-score: the card {path} cannot be replaced ({bot_common.why(error)}): "
                                   "no game was played; free space there, or copy the model where it can be") from None


def save_score(args, scores):
    """Write the games' score into the model's card, as the card is now; one line where it cannot be
    (the card left as it was, the score said in the line)."""
    path, summary = atari_model.card_path(args.model), score_summary(scores)
    score = {"env": args.env, "games": args.episodes, "seed": args.seed, "epsilon": args.epsilon,
             "arithmetic": atari_model.arithmetic(args.bf16), **summary,
             "mean": round(summary["mean"], 2), "std": round(summary["std"], 2)}
    lost = f"the score, not saved: mean {score['mean']:.2f}, std {score['std']:.2f} over {len(scores)} games"
    try:
        card = atari_model.read_card_strictly(args.model)  # another program may have changed it meanwhile
        atari_model.write_card(args.model, dict(card, score=score))
    except atari_model.ModelError as error:
        bot_common.fail(f"--save-score: {error}; it is left as it is; {lost}")
    except OSError as error:
        bot_common.fail(f"--save-score: the card {path} could not be written ({bot_common.why(error)}); "
                        f"it is left as it was; {lost}")
    print(f"score written into {path}", file=sys.stderr)


def parse_args(argv):
    parser = bot_common.make_parser(__doc__, NUM_EPISODES)
    parser.add_argument("--model", default=MODEL_PATH, help="safetensors weights (default: %(default)s)")
    add_play_options(parser)
    parser.add_argument("--record", metavar="PATH", default=None,
                        help="write a video of the first game (.mp4, .avi or .gif)")
    parser.add_argument("--show-values", action="store_true",
                        help="with --record: draw beside the screen the quantiles of the return the network "
                             "predicts for each action, the action taken framed")
    parser.add_argument("--save-score", action="store_true",
                        help="write the measured mean and standard deviation into the model's JSON card")
    args = parser.parse_args(argv)
    if args.record is not None:  # checked before the games: a video that cannot be written would waste them
        if not args.record.strip():
            parser.error(f"--record {args.record!r} names no file: give a path ending in .mp4, .avi or .gif")
        if os.path.splitext(args.record)[1].lower() not in (".mp4", ".avi", ".gif"):
            parser.error("--record needs a path ending in .mp4, .avi or .gif")
        problem = bot_common.output_problem(args.record)
        if problem:
            parser.error(f"--record {args.record}{problem}")
    if args.record and args.games_file:
        parser.error("--record keeps the video in memory, which a stop would lose: leave out --games-file")
    if args.show_values and not args.record:
        parser.error("--show-values draws on the video: give --record PATH too")
    if args.save_score and (args.screen != "model" or args.n_act_taus is not None):
        parser.error("--save-score records the model's score as it plays by default: leave out --screen and "
                     "--n-act-taus")
    if args.save_score and args.max_steps is not None:
        parser.error("--save-score records the score of whole games: leave out --max-steps")
    return args


def main(argv=None):
    signal.signal(signal.SIGINT, signal.default_int_handler)  # loaded: Ctrl-C is Python's again
    args = parse_args(argv)
    try:
        device = prepare_play(args, [args.model])  # a missing model is said by load_model, below
        if args.save_score:
            check_score_card(args)
        network = show_screen(atari_model.load_model(args.model, device), args.screen, args.n_act_taus)
        kept_games = open_games_file(args, [args.model], device)
        start = time.perf_counter()
        if kept_games is not None:  # the games that ended before the stop, reported again
            for score in kept_games.ended_scores(0):
                print_reward(score)
        with games_file.stops_caught(kept_games), GamesBar(args.episodes) as bar:
            scores, frames = games_file.play_once(kept_games, 0, lambda: play(
                network, args.episodes, args.seed, args.env, args.epsilon, device, args.max_steps, args.record,
                on_game_end=bar.game_ended, on_frames=bar.update, show_values=args.show_values, bf16=args.bf16,
                kept_games=kept_games))
    except games_file.Stopped:
        stopped(args)
    except KeyboardInterrupt:  # without a games file: nothing is kept
        interrupted(args.record)
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    seconds = time.perf_counter() - start if kept_games is None else kept_games.seconds()
    if args.record:
        print(f"video of the first game written to {os.path.abspath(args.record)}", file=sys.stderr)
    bot_common.print_game_rewards(scores)
    print("Played %d frames in %.1f s: %.0f frames/s, %s"
          % (frames, seconds, frames / seconds, atari_model.arithmetic(args.bf16)))
    if args.save_score:
        save_score(args, scores)
    if kept_games is not None:  # the games are done and reported: nothing is left to go on from
        kept_games.remove()
    return scores


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
