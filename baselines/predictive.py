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

from baselines.exhaustive import fnc_fields, single_agent_plans
from policies.base import Actions, Infos, Observations, WorldPolicy
from uanet_swarm.connectivity import LinkModel
from uanet_swarm.core import STAY, as_int
from uanet_swarm.mobility.forecast import forecast

__all__ = ["PredictivePolicy", "first_move"]


def first_move(nodes: np.ndarray, free: np.ndarray, start: np.ndarray,
               links: LinkModel, threshold: float) -> int:
    """The first action of the exact one-agent plan (:mod:`baselines.exhaustive`) from
    ``start`` when the other nodes will be at ``nodes`` ``(H, m, 2)`` after steps 1..H;
    ``free`` bool ``(G, G)``. Stay when there is nothing to plan."""
    fields = fnc_fields(nodes[None], links, free.shape[0])
    plan = single_agent_plans(fields, free[None], np.asarray(start)[None], threshold)[0]
    return int(plan.actions[0, 0]) if len(plan.actions) else STAY


class PredictivePolicy(WorldPolicy):
    """Receding-horizon exact search on a constant-velocity forecast (present + past only).

    Args:
        horizon: steps planned ahead (an int >= 1; at most the steps left are planned).
        window: past steps used to estimate velocities (an int >= 1).
    """

    name = "fnc-predict"

    def __init__(self, horizon: int = 12, window: int = 4):
        self.horizon = as_int("PredictivePolicy horizon", horizon, minimum=1)
        self.window = as_int("PredictivePolicy window", window, minimum=1)

    def act(self, observations: Observations, infos: Infos) -> Actions:
        world = self.world
        cfg = world.config
        t, g, k = world.t, cfg.grid_size, cfg.n_agents
        horizon = min(self.horizon, cfg.max_steps - t)
        if horizon <= 0:
            return {a: STAY for a in observations}
        replayed = forecast(world.trajectories[0, :t + 1], horizon, g, world.max_speed,
                            self.window)
        free = ~world.obstacles[0]
        out = {}
        for agent in observations:
            i = self._index[agent]
            others = [j for j in range(k) if j != i and world.alive[0, j]]
            agents_now = np.repeat(world.agent_pos[0, others][None], horizon, axis=0)
            nodes = np.concatenate([agents_now, replayed], axis=1)
            out[agent] = first_move(nodes, free, world.agent_pos[0, i], world.links,
                                    cfg.threshold)
        return out
