"""The games bot_6 plays side by side: one environment a slot, the next game in a slot whose game ended.

`bot_6_dqn.play` chooses the actions; this keeps the rest: which game each slot plays, its score,
steps and emulator frames, the frame stacks the network sees, and the scores of the games ended.
Each slot's environment is seeded once (seed + slot) and its later games follow on without a new
seed, so the actions of the steps fix the games: `log` keeps them where a games file asks,
and the same steps given to fresh Games of the same arguments play the same games again.
"""

import array
import hashlib

import numpy as np

import atari_model
import bot_common

# the score of every game ended is kept (16 bytes a game) for play() to return: a count past this is refused
MAX_EPISODES = 10_000_000


class Games:
    """`episodes` games of env_id, up to `parallel` at once, each slot's environment seeded once
    with seed + slot; max_steps caps the agent steps of a game (its score so far counts). What is
    kept grows with the slots and the games ended, not with the games to come."""

    def __init__(self, env_id, screen, episodes, seed, parallel, max_steps=None):
        if episodes > MAX_EPISODES:
            raise bot_common.UserError(f"--episodes {episodes}: one run plays at most {MAX_EPISODES:,} games (it keeps "
                                       f"the score of each); play them as several runs, their --seed {parallel} or "
                                       "more apart")
        self.episodes, self.max_steps = episodes, max_steps
        self.envs = [atari_model.make_env(env_id, screen, disable_env_checker=True)
                     for _ in range(min(episodes, parallel))]
        self.n_actions = self.envs[0].action_space.n
        self.stack = atari_model.FrameStack(len(self.envs))
        slots = range(len(self.envs))
        self.first_screen = None  # game 0's first screen, for a video
        for slot, env in zip(slots, self.envs):
            obs, _ = bot_common.seed_env(env, seed + slot)
            self.stack.reset(slot, atari_model.preprocess(obs))
            self.first_screen = obs if slot == 0 else self.first_screen
        self.game_of = list(slots)  # which game each slot is playing
        self.score = [0.0] * len(self.envs)  # the score of each slot's game so far
        self.steps = [0] * len(self.envs)
        self.game_frames = [0] * len(self.envs)  # emulator frames of each slot's game so far
        self.next_game, self.active, self.frames = len(self.envs), list(slots), 0
        self.ended_games, self.ended_scores = array.array("q"), array.array("d")  # the games ended, as they ended
        self.log = None  # a bytearray that takes each step's actions (uint8, in the order of active), or None

    def scores(self):
        """The scores of the games ended, in game order: of all the games, once they are played."""
        return np.array(self.ended_scores)[np.argsort(np.array(self.ended_games), kind="stable")].tolist()

    def fingerprint(self):
        """A digest of where the games stand (the screens the network sees, each slot's game, score,
        steps and frames, the games ended): the same steps from the same seeds give the same."""
        digest = hashlib.sha256(self.stack.frames.tobytes())
        digest.update(self.ended_games.tobytes() + self.ended_scores.tobytes())
        where = [self.game_of, self.score, self.steps, self.game_frames, self.active, self.next_game, self.frames]
        digest.update(repr(where).encode())
        return digest.hexdigest()

    def playing(self, game):
        """Whether `game` is being played in the first active slot (the one whose screens a video keeps)."""
        return self.active[0] == 0 and self.game_of[0] == game

    def step(self, actions, on_game_end=None, on_screen=None):
        """One step of each active slot's game, actions in the order of self.active; return the
        emulator frames played. on_game_end(game, score, frames) as each game ends; on_screen(rgb)
        with each screen of game 0."""
        if self.log is not None:
            self.log += np.asarray(actions[:len(self.active)], dtype=np.uint8).tobytes()
        still_active, played = [], 0
        for slot, action in zip(self.active, actions):
            env = self.envs[slot]
            obs, reward, terminated, truncated, info = env.step(int(action))
            played += info["episode_frame_number"] - self.game_frames[slot]
            self.game_frames[slot] = info["episode_frame_number"]
            game = self.game_of[slot]
            self.score[slot] += reward
            self.steps[slot] += 1
            if on_screen and game == 0:
                on_screen(obs)
            capped = self.max_steps is not None and self.steps[slot] >= self.max_steps
            if terminated or truncated or capped:
                self.frames += info["episode_frame_number"]
                self.ended_games.append(game)
                self.ended_scores.append(self.score[slot])
                if on_game_end:
                    on_game_end(game, self.score[slot], info["episode_frame_number"])
                if self.next_game >= self.episodes:
                    continue  # no game left for this slot
                self.game_of[slot], self.score[slot], self.steps[slot] = self.next_game, 0.0, 0
                self.game_frames[slot] = 0
                self.next_game += 1
                obs, _ = env.reset()
                self.stack.reset(slot, atari_model.preprocess(obs))
            else:
                self.stack.append(slot, atari_model.preprocess(obs))
            still_active.append(slot)
        self.active = still_active
        return played

    def replay(self, actions, on_game_end=None, on_frames=None, stop=None):
        """Play again the steps whose actions (uint8, as `log` took them) `actions` holds, in fresh
        Games of the arguments that played them: they come to the same games. on_game_end as step;
        on_frames(n) after each step; stop() before each: True ends the replay early, returning
        False. ValueError where `actions` are not the actions of whole steps of these games."""
        if len(actions) and int(np.max(actions)) >= self.n_actions:
            raise ValueError(f"its actions go up to {int(np.max(actions))}, and the game has {self.n_actions}")
        at = 0
        while at < len(actions):
            if stop is not None and stop():
                return False
            step = len(self.active)
            if not step or at + step > len(actions):
                raise ValueError("its actions end within a step")
            played = self.step(actions[at:at + step], on_game_end)
            at += step
            if on_frames:
                on_frames(played)
        return True

    def close(self):
        for env in self.envs:
            env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
