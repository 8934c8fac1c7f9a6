"""Bot 3 -- a Q-table learns FrozenLake (the tutorial's Step 3)."""

import numpy as np

import bot_common

NUM_EPISODES = 4000  # training episodes
DISCOUNT_FACTOR = 0.8  # how much a reward one step later is worth
LEARNING_RATE = 0.9  # how far each update moves Q[s, a] towards its target
REPORT_EVERY = 500  # episodes between report lines


def train(env, episodes=NUM_EPISODES, discount_factor=DISCOUNT_FACTOR, learning_rate=LEARNING_RATE,
          rng=None, report_every=REPORT_EVERY, on_episode=None):
    """Tabular Q-learning; return (episode rewards, Q table).

    Q[s, a] <- (1 - lr) Q[s, a] + lr (r + discount * max_a' Q[s', a'])

    where the max term is dropped when s' ends the episode by termination (a hole or the
    goal), but kept when the time limit truncates it. Actions are argmax_a (Q[s, a] + noise),
    noise uniform in [0, 1) / episode^2: exploration fades quadratically.
    on_episode(episode, q_table) is called after each episode (q_table() gives Q now).
    """
    rng = rng if rng is not None else np.random.default_rng()
    n_actions = env.action_space.n
    q = np.zeros((env.observation_space.n, n_actions))
    rewards = []
    for episode in range(1, episodes + 1):
        state, _ = env.reset()
        episode_reward = 0.0
        while True:
            noise = rng.random(n_actions) / episode**2
            action = int(np.argmax(q[state] + noise))
            state2, reward, terminated, truncated, _ = env.step(action)
            target = reward + (0.0 if terminated else discount_factor * q[state2].max())
            q[state, action] = (1 - learning_rate) * q[state, action] + learning_rate * target
            episode_reward += reward
            state = state2
            if terminated or truncated:
                break
        bot_common.end_episode(rewards, episode_reward, episode, report_every, on_episode, lambda: q)
    return rewards, q


def main(argv=None):
    parser = bot_common.frozen_lake_parser(__doc__, NUM_EPISODES, DISCOUNT_FACTOR, LEARNING_RATE)
    args = parser.parse_args(argv)
    return bot_common.run_frozen_lake_bot(args, train)


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
