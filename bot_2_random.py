"""Bot 2 -- a random agent plays SpaceInvaders: the baseline to beat (the tutorial's Step 2)."""

import bot_common

ENV_ID = "SpaceInvaders-v0"  # the tutorial's game: sticky actions 0.25, 2-4 frames per step
NUM_EPISODES = 10  # full games, all lives


def play(env, episodes):
    """Play `episodes` games with uniformly random actions; return each game's score."""
    rewards = []
    for _ in range(episodes):
        env.reset()
        episode_reward = 0.0
        while True:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            episode_reward += reward
            if terminated or truncated:
                break
        print("Reward: %d" % episode_reward, flush=True)
        rewards.append(episode_reward)
    return rewards


def main(argv=None):
    parser = bot_common.make_parser(__doc__, NUM_EPISODES)
    parser.add_argument("--env", default=ENV_ID, help="environment id (default %(default)s)")
    args = parser.parse_args(argv)
    bot_common.seed_everything(args.seed)
    try:
        env = bot_common.make_env(args.env)
    except bot_common.UserError as error:
        bot_common.fail(str(error))
    bot_common.seed_env(env, args.seed)  # the first game is seeded; the others follow on from it
    rewards = play(env, args.episodes)
    bot_common.print_game_rewards(rewards)
    return rewards


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
