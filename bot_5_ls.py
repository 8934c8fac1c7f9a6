"""Bot 5 -- least-squares (ridge regression) Q-learning on FrozenLake (the tutorial's Step 5)."""

import numpy as np

import bot_common

NUM_EPISODES = 5000  # training episodes
DISCOUNT_FACTOR = 0.85  # how much a reward one step later is worth
LEARNING_RATE = 0.9  # how far a label moves from Q(s, a) towards its target
W_LR = 0.5  # how far each refit moves the weights towards the new ridge solution
RIDGE = 1e-3  # the ridge regulariser (lambda)
REFIT_EVERY = 10  # samples between refits
MAX_SAMPLES = 10_000  # the samples are forgotten, at the start of an episode, past this many
REPORT_EVERY = 500  # episodes between report lines


class RidgeQ:
    """Q(s) = one_hot(s) W, refit to (state, label) samples by ridge regression in closed form:

    W_new = (X^T X + lambda I)^-1 X^T Y,   W <- w_lr W_new + (1 - w_lr) W,

    X holding the samples' one-hot states and Y their labels. Only X^T X and X^T Y are
    kept, updated as each sample arrives: the same solution, without storing the samples.
    """

    def __init__(self, n_states, n_actions, rng, ridge=RIDGE, w_lr=W_LR):
        self.w = rng.normal(0.0, 0.1, (n_states, n_actions))
        self.ridge, self.w_lr = ridge, w_lr
        self.forget()

    def forget(self):
        n_states, n_actions = self.w.shape
        self.xtx = np.zeros((n_states, n_states))
        self.xty = np.zeros((n_states, n_actions))
        self.samples = 0

    def add(self, state, label):
        self.xtx[state, state] += 1.0  # one_hot(s) one_hot(s)^T
        self.xty[state] += label
        self.samples += 1

    def refit(self):
        new_w = np.linalg.solve(self.xtx + self.ridge * np.eye(len(self.xtx)), self.xty)
        self.w = self.w_lr * new_w + (1 - self.w_lr) * self.w


def train(env, episodes=NUM_EPISODES, discount_factor=DISCOUNT_FACTOR, learning_rate=LEARNING_RATE,
          w_lr=W_LR, rng=None, report_every=REPORT_EVERY, on_episode=None):
    """Least-squares Q-learning; return (episode rewards, Q table).

    Each step adds the sample (s, label), label = Q(s) with its action's entry moved
    towards the target:  label[a] = (1 - lr) Q(s, a) + lr (r + discount * max_a' Q(s', a')),
    the max term dropped when s' ends the episode by termination, kept on truncation.
    Every REFIT_EVERY samples the weights are refit. Actions are argmax_a (Q(s, a) + noise),
    noise uniform in [0, 1) / episode.
    """
    rng = rng if rng is not None else np.random.default_rng()
    n_actions = env.action_space.n
    model = RidgeQ(env.observation_space.n, n_actions, rng, RIDGE, w_lr)
    rewards = []
    for episode in range(1, episodes + 1):
        if model.samples >= MAX_SAMPLES:
            model.forget()
        state, _ = env.reset()
        episode_reward = 0.0
        while True:
            noise = rng.random(n_actions) / episode
            action = int(np.argmax(model.w[state] + noise))
            state2, reward, terminated, truncated, _ = env.step(action)
            target = reward if terminated else reward + discount_factor * model.w[state2].max()
            label = model.w[state].copy()
            label[action] = (1 - learning_rate) * label[action] + learning_rate * target
            model.add(state, label)
            if model.samples % REFIT_EVERY == 0:
                model.refit()
            episode_reward += reward
            state = state2
            if terminated or truncated:
                break
        bot_common.end_episode(rewards, episode_reward, episode, report_every, on_episode, lambda: model.w)
    return rewards, model.w


def main(argv=None):
    parser = bot_common.frozen_lake_parser(__doc__, NUM_EPISODES, DISCOUNT_FACTOR, LEARNING_RATE)
    parser.add_argument("--w-lr", type=bot_common.probability, default=W_LR,
                        help="how far each refit moves the weights (default %(default)s)")
    args = parser.parse_args(argv)
    return bot_common.run_frozen_lake_bot(args, train, w_lr=args.w_lr)


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
