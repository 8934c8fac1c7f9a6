"""Munchausen-IQN (Vieillard et al. 2020): `bot_6_train.py --munchausen on`.

The learner of bot_6_train.py with another target. The target network's values give a policy
pi = softmax(Q_target / tau) (tau: --munchausen-tau), and the target samples become

    y_j = G + alpha tau max(log pi(a|s), -1) + g^n sum_a' pi(a'|s') (Z_tau'_j(s', a') - tau log pi(a'|s')):

the reward is given a bonus, the scaled log-policy of the action taken (alpha: --munchausen-alpha;
clipped at -1, so that an action the policy all but rules out costs a bounded amount), and the
next state is valued softly, by the policy's mean of its quantiles less the policy's entropy
term, instead of by its greedy action's. The bonus favours the actions the agent already takes:
it regularises learning toward the agent's own policy. docs/experiments/10-one-night-pilots.md
measures it against plain IQN.
"""

import torch

import bot_6_train
import bot_common
from training.options import Option

# this variant's options (bot_6_train.py declares the others)
OPTIONS = (
    Option("munchausen", "off", ("off", "on"), "fixed", "on: Munchausen's target, below"),
    Option("munchausen_alpha", 0.9, bot_common.probability, "fixed", "munchausen: the scale of its bonus"),
    Option("munchausen_tau", 0.03, bot_common.positive_float, "fixed", "munchausen: the temperature of the policy "
           "softmax(Q / tau)"),
)


class MunchausenLearner(bot_6_train.Learner):
    def target_samples(self, batch, to):
        """y_j above, [B, N']."""
        tau = self.args.munchausen_tau
        next_states = to(batch.next_states)
        next_quantiles = self.target(next_states, self.target.fractions(len(batch.actions), self.args.n_target_taus))
        log_pi = torch.log_softmax(next_quantiles.float().mean(dim=2) / tau, dim=1)[:, :, None]
        soft_value = (log_pi.exp() * (next_quantiles.float() - tau * log_pi)).sum(dim=1)
        target = to(batch.returns)[:, None] + to(batch.discounts)[:, None] * soft_value
        return target + self.bonus(to(batch.states), to(batch.actions))

    def bonus(self, states, actions):
        """alpha tau max(log pi(a|s), -1), [B, 1]: the target network's log-policy of the action taken."""
        tau = self.args.munchausen_tau
        fractions = self.target.fractions(len(actions), self.args.n_target_taus)
        log_pi = torch.log_softmax(self.target(states, fractions).float().mean(dim=2) / tau, dim=1)
        return self.args.munchausen_alpha * tau * log_pi.gather(1, actions[:, None]).clamp(-1.0)
