"""Constant-velocity forecast of replayed nodes from their observed past.

Used by the ``fnc-predict`` planner and by the observation's look-ahead channels
(``EnvConfig.lookahead``); neither reads the replay's future.
"""

from __future__ import annotations

import numpy as np

__all__ = ["forecast"]


def forecast(history: np.ndarray, horizon: int, grid_size: int, max_speed: int = 1,
             window: int = 4) -> np.ndarray:
    """Constant-velocity forecast ``(horizon, m, 2)`` of steps ``1..horizon`` ahead.

    Args:
        history: int ``(t + 1, m, 2)`` positions up to now (row ``-1`` is now).
        window: steps of the past used to estimate each node's velocity.
    """
    past = history[-(window + 1):].astype(np.float64)
    steps = np.arange(1, horizon + 1)[:, None, None]
    if past.shape[0] < 2:  # nothing seen move yet: stay where they are
        return np.repeat(history[-1:].astype(np.int16), horizon, axis=0)
    jumps = np.abs(np.diff(past, axis=0)).max(axis=2) > max_speed  # (w, m)
    # the first row of the window after the last jump of each node
    last_jump = np.where(jumps.any(axis=0),
                         past.shape[0] - 1 - np.argmax(jumps[::-1], axis=0), 0)
    span = past.shape[0] - 1 - last_jump
    origin = past[last_jump, np.arange(past.shape[1])]
    velocity = np.where(span[:, None] > 0,
                        (past[-1] - origin) / np.maximum(span, 1)[:, None], 0.0)
    velocity = np.clip(velocity, -max_speed, max_speed)
    guess = np.rint(past[-1][None] + steps * velocity[None])
    return np.clip(guess, 0, grid_size - 1).astype(np.int16)
