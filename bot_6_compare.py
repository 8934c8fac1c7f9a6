"""Bot 6, choosing a network: play several candidate models on the same games and rank them by mean score.

The evaluations during training are short (16 games, a standard error near 60), so the network
they call best is an optimistic pick. This plays every candidate on the same seeded games, more
of them and on seeds the run's evaluations never use (they use 10,000 and up), ranks them, and
says by how many standard errors of the difference the first leads each of the others:

    python bot_6_compare.py runs/mine/evaluated/step-*.safetensors runs/mine/last.safetensors --episodes 32
"""

import bot_common  # first, so that a Ctrl-C while torch loads ends in one line

if __name__ == "__main__":
    bot_common.stop_quietly_while_loading()

import os
import signal
import time

import atari_model
import bot_6_dqn
import games_file

NUM_EPISODES = 32  # games per candidate: a 32-game mean has a standard error near 50, enough to drop the weak
SEED = 1000  # outside the seeds of the training run's own evaluations (10,000 and up)


def summarize(path, scores):
    """Mean, standard deviation, standard error of the mean, min and max of one candidate's games."""
    summary = bot_6_dqn.score_summary(scores)
    # np.std divides by n: over n - 1 it gives the standard error of the mean
    return {"model": path, "games": len(scores), **summary, "se": summary["std"] / max(len(scores) - 1, 1) ** 0.5}


def lead(first, other):
    """How far `first` leads `other`: the difference of their means, its standard error and the
    ratio of the two. Two networks' games part ways within a few steps even on the same seeds, so
    the two means count as independent: their standard errors add in quadrature."""
    difference = first["mean"] - other["mean"]
    se = (first["se"] ** 2 + other["se"] ** 2) ** 0.5
    if se == 0:  # every game of each scored alike (a cap on steps, say): no spread to measure a lead by
        return difference, se, None
    return difference, se, difference / se


def lead_line(place, first, other):
    difference, se, ratio = lead(first, other)
    if ratio is None:
        return (f"  1. leads {place}. by {difference:.1f}: every game of each scored alike, so there is no "
                "standard error to weigh it by")
    return f"  1. leads {place}. by {difference:.1f} ± {se:.1f}: {ratio:.1f} standard errors of the difference"


def result_line(result):
    return (f"{result['mean']:7.1f} ± {result['se']:5.1f}  (std {result['std']:.1f}, min {result['min']:.0f}, "
            f"max {result['max']:.0f})  {result['model']}")


def compare(paths, episodes, seed, env_id=bot_6_dqn.ENV_ID, epsilon=bot_6_dqn.EVAL_EPSILON, device="cpu",
            max_steps=None, on_result=None, screen="model", bf16=False, kept_games=None, n_act_taus=None):
    """Play `episodes` games of every model in `paths`, each on the same seeds; return their
    summaries, best mean first. Every file is loaded (and checked) before any game is played.
    screen: "model" (each network sees the screen it was trained on) or a key of SCREENS; bf16:
    the forward passes in bf16 autocast. kept_games: a games_file.GamesFile to keep the games
    in and go on from (the models it holds as played out are not played again). n_act_taus: IQN
    networks act on that many fractions (None: each its own)."""
    networks = [bot_6_dqn.show_screen(atari_model.load_model(path, device), screen, n_act_taus) for path in paths]
    results = []
    for index, (path, network) in enumerate(zip(paths, networks)):
        scores, _ = games_file.play_once(kept_games, index, lambda: bot_6_dqn.play(
            network, episodes, seed, env_id, epsilon, device, max_steps, bf16=bf16, kept_games=kept_games))
        results.append(summarize(path, scores))
        if on_result:
            on_result(results[-1])
    return sorted(results, key=lambda r: r["mean"], reverse=True)


def parse_args(argv):
    parser = bot_common.make_parser(__doc__.splitlines()[0], NUM_EPISODES, seed=SEED)
    parser.add_argument("models", nargs="+", metavar="MODEL", help="safetensors models to compare")
    bot_6_dqn.add_play_options(parser)
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes: a mean's standard error needs at least 2 games of each model")
    seen = {}
    for path in args.models:  # the same file twice would be ranked against itself
        where = os.path.realpath(path)
        if where in seen:
            parser.error(f"{path} is given twice (as {seen[where]} too): name each model once")
        seen[where] = path
    return args


def main(argv=None):
    signal.signal(signal.SIGINT, signal.default_int_handler)  # loaded: Ctrl-C is Python's again
    args = parse_args(argv)
    start = time.perf_counter()
    try:
        for path in args.models:  # before their cards are read and the games file hashes them
            atari_model.check_model_file(path)
        device = bot_6_dqn.prepare_play(args, args.models)
        kept_games = bot_6_dqn.open_games_file(args, args.models, device)
        with games_file.stops_caught(kept_games):
            ranking = compare(args.models, args.episodes, args.seed, args.env, args.epsilon, device, args.max_steps,
                              on_result=lambda result: print(result_line(result), flush=True), screen=args.screen,
                              bf16=args.bf16, kept_games=kept_games, n_act_taus=args.n_act_taus)
    except games_file.Stopped:
        bot_6_dqn.stopped(args)
    except KeyboardInterrupt:  # without a games file: nothing is kept
        bot_6_dqn.interrupted()
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    seconds = time.perf_counter() - start if kept_games is None else kept_games.seconds()
    print(f"Ranking, {args.episodes} games each on seed {args.seed} (mean ± standard error), {seconds:.0f} s:")
    for place, result in enumerate(ranking, 1):
        print(f"{place:3d}. {result_line(result)}")
    for place, result in enumerate(ranking[1:], 2):
        print(lead_line(place, ranking[0], result))
    if kept_games is not None:  # the games are done and reported: nothing is left to go on from
        kept_games.remove()
    return ranking


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
