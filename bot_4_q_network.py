"""Bot 4 -- a Q-network in PyTorch learns FrozenLake (the tutorial's Step 4)."""

import numpy as np
import torch

import bot_common

NUM_EPISODES = 4000  # training episodes
DISCOUNT_FACTOR = 0.99  # how much a reward one step later is worth
LEARNING_RATE = 0.15  # plain SGD on the squared TD error
HIDDEN = 0  # units in a hidden layer; 0 is the tutorial's linear network Q(s) = W one_hot(s)
REPORT_EVERY = 500  # episodes between report lines


def exploration_probability(episode):
    """Probability of a random action: 50 / (episode + 10), from 0.9 down to about 0.01."""
    return 50.0 / (episode + 10)


class QNetwork(torch.nn.Module):
    """Q-values of every action for a state, from its one-hot encoding.

    hidden = 0: Q(s) = W one_hot(s), no bias, W uniform in [0, 0.01) (the tutorial's model).
    hidden = H: Q(s) = W2 relu(W1 one_hot(s) + b1) + b2, PyTorch's default initialisation.
    A product with one_hot(s) is column s of the matrix, so forward() indexes instead.
    """

    def __init__(self, n_states, n_actions, hidden=HIDDEN):
        super().__init__()
        self.hidden = hidden
        if hidden:
            self.layer1 = torch.nn.Linear(n_states, hidden)
            self.layer2 = torch.nn.Linear(hidden, n_actions)
        else:
            self.layer = torch.nn.Linear(n_states, n_actions, bias=False)
            torch.nn.init.uniform_(self.layer.weight, 0.0, 0.01)

    def forward(self, states):
        """states: int64 tensor [B] -> Q-values [B, n_actions]."""
        if self.hidden:
            h = torch.relu(self.layer1.weight[:, states].T + self.layer1.bias)
            return self.layer2(h)
        return self.layer.weight[:, states].T


class SGDStep:
    """One plain SGD step on (y - Q(s, a))^2, its gradient written out, for one state at a time.

    Autograd would build a graph of a dozen tiny tensors per environment step; here every
    step works on numpy views of the network's own parameters, updated in place. The
    gradients are those of the loss above (tests check them against torch.autograd):
      delta = 2 (Q(s, a) - y);  linear: dL/dW[a, s] = delta;
      hidden: dL/dW2[a] = delta h, dL/db2[a] = delta,
              dL/dW1[:, s] = dL/db1 = delta W2[a] * 1{W1[:, s] + b1 > 0}.
    """

    def __init__(self, network, learning_rate):
        self.lr = learning_rate
        self.hidden = network.hidden
        params = [p.detach().numpy() for p in network.parameters()]
        if self.hidden:
            self.w1, self.b1, self.w2, self.b2 = params
        else:
            (self.w,) = params

    def q(self, state):
        """Q-values of one state, as a numpy array."""
        if self.hidden:
            h = np.maximum(self.w1[:, state] + self.b1, 0.0)
            return self.w2 @ h + self.b2
        return self.w[:, state].copy()

    def __call__(self, state, action, target):
        if self.hidden:
            pre = self.w1[:, state] + self.b1
            h = np.maximum(pre, 0.0)
            delta = 2.0 * (self.w2[action] @ h + self.b2[action] - target)
            back = delta * self.w2[action] * (pre > 0)
            self.w2[action] -= self.lr * delta * h
            self.b2[action] -= self.lr * delta
            self.w1[:, state] -= self.lr * back
            self.b1 -= self.lr * back
        else:
            self.w[action, state] -= self.lr * 2.0 * (self.w[action, state] - target)

    def q_table(self):
        if self.hidden:
            return np.maximum(self.w1.T + self.b1, 0.0) @ self.w2.T + self.b2
        return self.w.T.copy()


def train(env, episodes=NUM_EPISODES, discount_factor=DISCOUNT_FACTOR, learning_rate=LEARNING_RATE,
          hidden=HIDDEN, rng=None, report_every=REPORT_EVERY, on_episode=None):
    """Q-learning with a Q-network; return (episode rewards, Q table of the trained network).

    Each step minimises (y - Q(s, a))^2 by one SGD step, where the target
    y = r + discount * max_a' Q(s', a') comes from the same network and is held fixed
    (no gradient through it); the max term is dropped when s' ends the episode by
    termination, kept on truncation. With probability exploration_probability(episode)
    the action is random, else argmax_a Q(s, a).
    """
    rng = rng if rng is not None else np.random.default_rng()
    network = QNetwork(env.observation_space.n, env.action_space.n, hidden)
    step = SGDStep(network, learning_rate)
    rewards = []
    for episode in range(1, episodes + 1):
        state, _ = env.reset()
        episode_reward = 0.0
        explore = exploration_probability(episode)
        while True:
            q = step.q(state)
            action = int(env.action_space.sample()) if rng.random() < explore else int(np.argmax(q))
            state2, reward, terminated, truncated, _ = env.step(action)
            target = reward if terminated else reward + discount_factor * step.q(state2).max()
            step(state, action, target)
            episode_reward += reward
            state = state2
            if terminated or truncated:
                break
        bot_common.end_episode(rewards, episode_reward, episode, report_every, on_episode, step.q_table)
    return rewards, step.q_table()


def main(argv=None):
    parser = bot_common.frozen_lake_parser(__doc__, NUM_EPISODES, DISCOUNT_FACTOR, LEARNING_RATE,
                                           bot_common.positive_float)
    parser.add_argument("--hidden", type=bot_common.non_negative_int, default=HIDDEN,
                        help="units in one hidden layer; 0 = the tutorial's linear network (default 0)")
    args = parser.parse_args(argv)
    return bot_common.run_frozen_lake_bot(args, train, hidden=args.hidden)


if __name__ == "__main__":
    bot_common.quit_quietly_when_output_closes()
    main()
