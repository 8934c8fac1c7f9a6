"""What the network predicts, drawn beside the screen: bot_6_dqn.py --record GAME.gif --show-values.

The network does not predict one value per action but a distribution of the return: its
quantiles at evenly spaced fractions tau (IQN: the K fractions whose mean is Q(s, a); QR-DQN: its
N fixed ones). Each row of the panel is one action: a tick for each quantile on a shared axis of
return (they rise with tau, so the leftmost is the lowest fraction's) and a white bar at their
mean, Q(s, a). The action taken is
framed in yellow: mostly the one with the highest mean, sometimes a random one (epsilon).
"""

import cv2
import numpy as np

SCALE = 1  # screen pixels per Atari pixel: 2 looks better, but makes a GIF four times the size
PANEL_WIDTH = 250
LABEL_WIDTH = 70
MARGIN = 6
TOP, BOTTOM = 22, 30  # the title above the rows, the axis of return below them
FONT = 0.33
BACKGROUND, TEXT, CHOSEN, MEAN, TICK = (24, 24, 32), (220, 220, 220), (255, 210, 0), (255, 255, 255), (120, 150, 255)


def value_range(values):
    """One axis for the whole video, so that the ticks move only when the predictions do."""
    everything = np.concatenate([quantiles.reshape(-1) for quantiles, _ in values])
    low, high = np.percentile(everything, [1, 99])
    pad = max(high - low, 1e-3) * 0.05
    return float(low - pad), float(high + pad)


def draw(screen, quantiles, action, action_names, limits):
    """The RGB screen [210, 160, 3], enlarged, and beside it the panel of `quantiles` [A, K]."""
    big = cv2.resize(screen, (screen.shape[1] * SCALE, screen.shape[0] * SCALE), interpolation=cv2.INTER_NEAREST)
    height = big.shape[0]
    panel = np.full((height, PANEL_WIDTH, 3), BACKGROUND, dtype=np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(panel, "return quantiles per action", (MARGIN, 14), font, FONT, TEXT, 1, cv2.LINE_8)
    low, high = limits
    left, right = LABEL_WIDTH, PANEL_WIDTH - MARGIN
    x_of = lambda value: int(round(left + (np.clip(value, low, high) - low) / (high - low) * (right - left)))
    n_actions = len(quantiles)
    top, row = TOP, (height - TOP - BOTTOM) // n_actions
    for a in range(n_actions):
        y = top + a * row + row // 2
        if a == action:
            cv2.rectangle(panel, (2, y - row // 2 + 1), (PANEL_WIDTH - 3, y + row // 2 - 1), CHOSEN, 1)
        cv2.putText(panel, action_names[a], (MARGIN, y + 4), font, FONT, TEXT, 1, cv2.LINE_8)
        cv2.line(panel, (left, y), (right, y), (90, 90, 100), 1)
        for value in quantiles[a]:  # the quantiles rise with tau: the leftmost is tau's smallest
            x = x_of(value)
            cv2.line(panel, (x, y - 6), (x, y + 6), TICK, 1)
        mean = x_of(quantiles[a].mean())
        cv2.rectangle(panel, (mean, y - 9), (mean + 1, y + 9), MEAN, -1)
    axis = height - BOTTOM + 8
    cv2.line(panel, (left, axis), (right, axis), TEXT, 1)
    for value, anchor in ((low, left), (high, right - 24)):
        cv2.putText(panel, f"{value:.1f}", (anchor, axis + 13), font, FONT, TEXT, 1, cv2.LINE_8)
    cv2.putText(panel, "return", (left + (right - left) // 2 - 16, axis + 13), font, FONT, TEXT, 1, cv2.LINE_8)
    return np.concatenate([big, panel], axis=1)


def annotate(screens, values, action_names):
    """The video's frames with their panels: screens[t] is what the network saw newest when it
    predicted values[t] = (quantiles [A, K], action taken); the game's last screen keeps the
    last prediction."""
    limits = value_range(values)
    return [draw(screen, *values[min(t, len(values) - 1)], action_names, limits) for t, screen in enumerate(screens)]
