"""Prioritized replay (Schaul et al. 2016): replay in proportion to how badly each transition was last predicted.

P(i) = p_i / sum_k p_k with p_i = loss_i^alpha, the loss of transition i when it was last
replayed (a new transition gets the largest priority so far, so that it is seen soon); learning
weighs each sampled loss by w_i = (P(i) / min_batch P)^-beta, which undoes part of the bias of
not sampling uniformly, as Dopamine's Rainbow does. The transitions themselves stay in
bot_6_train's ReplayBuffer: `PrioritizedReplay` wraps one and only decides what is drawn.
"""

import numpy as np
import torch

import atari_model
import bot_common
from training.options import Option

# this variant's options (bot_6_train.py declares the others)
OPTIONS = (
    Option("replay", "uniform", ("uniform", "prioritized"), "scheduled", "draw transitions uniformly, or by their "
           "last loss^alpha", label=("replay", "{} replay")),
    Option("priority_exponent", 0.5, bot_common.non_negative_float, "fixed", "prioritized: P(i) in proportion to "
           "loss_i^alpha (0: uniform)"),
    Option("importance_exponent", 0.5, bot_common.probability, "fixed", "prioritized: each loss weighed by "
           "P(i)^-beta (1: unbiased), as in Dopamine's Rainbow"),
)


class SumTree:
    """Non-negative priorities of `size` items, summed pairwise up a binary tree, so that drawing
    an item with probability priority / total and changing priorities take log2(size) steps."""

    def __init__(self, size):
        self.leaves = 1 << max(1, (size - 1).bit_length())  # a power of two, at least `size`
        self.tree = np.zeros(2 * self.leaves)  # node k has children 2k and 2k+1; the root is node 1

    def total(self):
        return self.tree[1]

    def get(self, items):
        return self.tree[items + self.leaves]

    def set(self, items, priorities):
        nodes = items + self.leaves
        self.tree[nodes] = priorities
        while nodes[0] > 1:  # all leaves are at one depth; a node listed twice gets the same sum twice
            nodes = nodes // 2
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]

    def find(self, values):
        """For each value in [0, total): the item where the running sum of priorities passes it."""
        nodes = np.ones(len(values), dtype=np.int64)
        while nodes[0] < self.leaves:
            left = self.tree[2 * nodes]
            right = values >= left
            values = np.where(right, values - left, values)
            nodes = 2 * nodes + right
        return nodes - self.leaves


class PrioritizedReplay:
    """A ReplayBuffer's transitions, drawn by priority. Only transitions that can be learned from
    have a priority above zero: a slot gets its priority once its n steps are stored, and loses
    it when it is rewritten or when its frame stack would reach into frames already overwritten.
    Wrapping a buffer that already holds transitions gives each of those the priority 1."""

    def __init__(self, storage, priority_exponent, importance_exponent):
        self.storage = storage
        self.priorities = SumTree(storage.n_envs * storage.capacity)  # item e * capacity + slot
        self.alpha, self.beta = priority_exponent, importance_exponent
        self.largest = 1.0
        self.every_game = np.arange(storage.n_envs)
        self.prioritize_stored()

    @property
    def size(self):
        return self.storage.size

    @property
    def capacity(self):
        return self.storage.capacity

    @property
    def pos(self):
        return self.storage.pos

    def items(self, games, slots):
        return games * self.storage.capacity + slots

    def prioritize_stored(self):
        """Priority `largest` for every stored transition that uniform replay could draw."""
        s = self.storage
        if s.size <= s.n_step:
            return
        full = s.size == s.capacity
        offsets = np.arange(atari_model.STACK - 1 if full else 0, s.size - s.n_step)
        slots = ((s.pos if full else 0) + offsets) % s.capacity
        games, slots = np.repeat(self.every_game, len(slots)), np.tile(slots, s.n_envs)
        valid = s.n_step_returns(games, slots)[2]
        self.priorities.set(self.items(games, slots), np.where(valid, self.largest, 0.0))

    def add(self, frames, first, actions, rewards, terminal):
        s, p = self.storage, self.storage.pos
        s.add(frames, first, actions, rewards, terminal)
        at = lambda slot: np.full(s.n_envs, slot % s.capacity)
        slots, priorities = [at(p)], [np.zeros(s.n_envs)]  # the new slot's n steps are still to come
        if s.size == s.capacity:  # this stack now reaches into the frame just written
            slots.append(at(p + atari_model.STACK - 1))
            priorities.append(np.zeros(s.n_envs))
        if s.size > s.n_step:  # the slot n steps back now has all its rewards
            slots.append(at(p - s.n_step))
            priorities.append(np.where(s.n_step_returns(self.every_game, slots[-1])[2], self.largest, 0.0))
        games = np.tile(self.every_game, len(slots))
        self.priorities.set(self.items(games, np.concatenate(slots)), np.concatenate(priorities))

    def can_sample(self):
        return self.priorities.total() > 0

    def sample(self, batch_size):
        """A batch drawn in proportion to priority, one draw from each of batch_size equal parts
        of the total, with its importance weights."""
        total = self.priorities.total()
        values = (np.arange(batch_size) + self.storage.rng.random(batch_size)) * (total / batch_size)
        items = self.priorities.find(np.minimum(values, np.nextafter(total, 0)))
        chosen = self.priorities.get(items)
        while not chosen.all():  # rounding in the sums can land on an empty item: draw those again
            again = chosen == 0
            items[again] = self.priorities.find(self.storage.rng.random(int(again.sum())) * total)
            chosen = self.priorities.get(items)
        weights = (chosen / chosen.min()) ** -self.beta
        games, slots = np.divmod(items, self.storage.capacity)
        returns, discounts, _ = self.storage.n_step_returns(games, slots)
        return self.storage.batch(games, slots, returns, discounts, weights.astype(np.float32))

    def mean_loss(self, batch, losses):
        """The batch's loss: its transitions' losses [B] weighed by their importance weights; each
        transition's loss becomes its new priority."""
        loss = (torch.from_numpy(batch.weights).to(losses.device) * losses).mean()
        self.update_priorities(batch.where, losses.detach())
        return loss

    def update_priorities(self, where, losses):
        """Each replayed transition's new priority: its loss^alpha (a little above zero, so that
        it can be drawn again). losses: an array, or a tensor on any device."""
        if isinstance(losses, torch.Tensor):
            losses = losses.cpu().numpy()
        priorities = (np.asarray(losses, dtype=np.float64) + 1e-6) ** self.alpha
        self.largest = max(self.largest, float(priorities.max()))
        self.priorities.set(self.items(*where), priorities)


def drawing(replay, args):
    """The buffer drawing as args.replay says: the same transitions, uniformly or by priority."""
    storage = getattr(replay, "storage", replay)
    if args.replay == "prioritized":
        return replay if replay is not storage else PrioritizedReplay(storage, args.priority_exponent,
                                                                      args.importance_exponent)
    return storage
