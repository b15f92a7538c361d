"""What a learning agent is told: the paper's observation map and connectivity goal map.

Channels of ``observation`` (float32 ``(C, G, G)``, row 0 north), in this order:

====  ================  ======================================================================
idx   name              content
====  ================  ======================================================================
0     ``obstacles``     1 on obstacle cells
1     ``nodes``         1 on cells holding at least one other node in the network
2     ``goal``          connectivity goal map: 1 on cells of nodes that can communicate with
                        this agent now (same component, directly or over hops), 0 elsewhere
3     ``self``          1 on the agent's own cell
4..   ``nodes_t-j``     (``history`` = h > 0) channel 1 as it was j = 1..h steps ago
last  ``fnc_field``     (``fnc_field_channel``) FNC the swarm would have with this agent at
                        each cell, other nodes where they are now
====  ================  ======================================================================
"""

from __future__ import annotations

import numpy as np

from uanet_swarm.config import EnvConfig
from uanet_swarm.world import World


def channel_names(config: EnvConfig) -> list[str]:
    names = ["obstacles", "nodes", "goal", "self"]
    names += [f"nodes_t-{j}" for j in range(1, config.history + 1)]
    if config.fnc_field_channel:
        names.append("fnc_field")
    return names


def observe(world: World) -> np.ndarray:
    """float32 ``(B, k, C, G, G)`` observations of every agent in every world."""
    cfg = world.config
    b, k, g = world.batch_size, cfg.n_agents, cfg.grid_size
    n = cfg.n_nodes
    c = len(channel_names(cfg))
    obs = np.zeros((b, k, c, g * g), np.float32)
    active = world.active
    bi = np.arange(b)[:, None]

    obs[:, :, 0] = world.obstacles.reshape(b, 1, g * g)
    for j in range(cfg.history + 1):
        cell = _flat_cells(world.node_positions(world.t - j), g)  # (B, n)
        count = np.zeros((b, g * g), np.int32)
        np.add.at(count, (np.broadcast_to(bi, (b, n)), cell), active)
        ch = 1 if j == 0 else 3 + j
        obs[:, :, ch] = count[:, None, :] > 0
        if j == 0:
            now, count_now = cell, count
    # channel 1 shows the *other* nodes: take this agent out of its own cell's count
    own = now[:, :k]
    ai = np.arange(k)[None, :]
    obs[bi, ai, 1, own] = (count_now[bi, own] - world.alive) > 0
    obs[bi, ai, 3, own] = 1.0

    labels = world.labels
    same = (labels[:, :k, None] == labels[:, None, :]) & active[:, None, :]  # (B, k, n)
    same[:, np.arange(k), np.arange(k)] = False
    wb, wa, wj = np.nonzero(same)
    obs[wb, wa, 2, now[wb, wj]] = 1.0

    if cfg.fnc_field_channel:
        for a in range(k):
            obs[:, a, -1] = world.relay_field(a).reshape(b, g * g)
    return obs.reshape(b, k, c, g, g)


def _flat_cells(positions: np.ndarray, g: int) -> np.ndarray:
    return positions[..., 0].astype(np.intp) * g + positions[..., 1]
