"""The games bot_6 plays side by side: one environment a slot, the next game in a slot whose game ended.

`bot_6_dqn.play` chooses the actions; this keeps the rest: which game each slot plays, its score,
steps and emulator frames, the frame stacks the network sees, and what a progress file needs to
put the games back (`bookkeeping`, the names of progress_file.GAMES).
"""

import atari_model
import bot_common
import progress_file


class Games:
    """`episodes` games of env_id, up to `parallel` at once, each slot's environment seeded once
    with seed + slot; max_steps caps the agent steps of a game (its score so far counts)."""

    def __init__(self, env_id, screen, episodes, seed, parallel, max_steps=None):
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
        self.scores = [0.0] * episodes
        self.steps = [0] * len(self.envs)
        self.game_frames = [0] * len(self.envs)  # emulator frames of each slot's game so far
        self.last_steps = [None] * len(self.envs)  # [action, frames] of each slot's last step: what its emulator holds
        self.next_game, self.active, self.frames = len(self.envs), list(slots), 0

    def bookkeeping(self):
        """What a progress file keeps besides the emulators and stacks: {name in GAMES: value}."""
        return {name: getattr(self, name) for name in progress_file.GAMES}

    def put_back(self, kept):
        for name, value in kept.items():
            setattr(self, name, value)

    def playing(self, game):
        """Whether `game` is being played in the first active slot (the one whose screens a video keeps)."""
        return self.active[0] == 0 and self.game_of[0] == game

    def step(self, actions, on_game_end=None, on_screen=None):
        """One step of each active slot's game, actions in the order of self.active; return the
        emulator frames played. on_game_end(game, score, frames) as each game ends; on_screen(rgb)
        with each screen of game 0."""
        still_active, played = [], 0
        for slot, action in zip(self.active, actions):
            env = self.envs[slot]
            obs, reward, terminated, truncated, info = env.step(int(action))
            self.last_steps[slot] = [int(action), int(info["episode_frame_number"] - self.game_frames[slot])]
            played += self.last_steps[slot][1]
            self.game_frames[slot] = info["episode_frame_number"]
            game = self.game_of[slot]
            self.scores[game] += reward
            self.steps[slot] += 1
            if on_screen and game == 0:
                on_screen(obs)
            capped = self.max_steps is not None and self.steps[slot] >= self.max_steps
            if terminated or truncated or capped:
                self.frames += info["episode_frame_number"]
                if on_game_end:
                    on_game_end(game, self.scores[game], info["episode_frame_number"])
                if self.next_game >= self.episodes:
                    continue  # no game left for this slot
                self.game_of[slot], self.steps[slot], self.game_frames[slot] = self.next_game, 0, 0
                self.next_game += 1
                obs, _ = env.reset()
                self.last_steps[slot] = None
                self.stack.reset(slot, atari_model.preprocess(obs))
            else:
                self.stack.append(slot, atari_model.preprocess(obs))
            still_active.append(slot)
        self.active = still_active
        return played

    def close(self):
        for env in self.envs:
            env.close()
