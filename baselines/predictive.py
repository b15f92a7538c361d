"""``fnc-predict``: re-plan every step on a constant-velocity forecast of the swarm.

No knowledge of the future: each step the planner reads where the nodes are now and where
they were over the last ``window`` steps (what an observation with ``history`` channels
shows), extrapolates every replayed node at its mean velocity over that window, and runs
the exhaustive (step, cell) search of :mod:`baselines.exhaustive` on the forecast. It plays
the first move of the best plan and re-plans next step (model-predictive control).

A slot that jumped further than the mobility's speed limit inside the window was handed
to a new flight; its velocity is measured only after the jump. Other agents are assumed
to stay where they are.
"""

from __future__ import annotations

import numpy as np

from baselines.exhaustive import _fields, _single_agent_plans
from policies.base import WorldPolicy
from uanet_swarm.core import STAY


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


class PredictivePolicy(WorldPolicy):
    """Receding-horizon exact search on a constant-velocity forecast (present + past only).

    Args:
        horizon: steps planned ahead (at most the steps left in the episode).
        window: past steps used to estimate velocities.
    """

    name = "fnc-predict"

    def __init__(self, horizon: int = 12, window: int = 4):
        if horizon < 1 or window < 1:
            raise ValueError(f"horizon and window must be >= 1, got {horizon}, {window}")
        self.horizon, self.window = int(horizon), int(window)

    def act(self, observations, infos):
        world = self._env.world
        cfg = world.config
        t, g, k = world.t, cfg.grid_size, cfg.n_agents
        horizon = min(self.horizon, cfg.max_steps - t)
        if horizon <= 0:
            return {a: STAY for a in observations}
        max_speed = int(getattr(self._env.mobility, "max_speed", 1))
        replayed = forecast(world.trajectories[0, :t + 1], horizon, g, max_speed, self.window)
        free = ~world.obstacles[0]
        out = {}
        for agent in observations:
            i = self._index[agent]
            others = [j for j in range(k) if j != i and world.alive[0, j]]
            agents_now = np.repeat(world.agent_pos[0, others][None], horizon, axis=0)
            nodes = np.concatenate([agents_now, replayed], axis=1)
            fields = _fields(nodes[None], world.links, g)
            plan = _single_agent_plans(fields, free[None], world.agent_pos[0, i][None],
                                       cfg.threshold)[0]
            out[agent] = int(plan.actions[0, 0]) if len(plan.actions) else STAY
        return out
