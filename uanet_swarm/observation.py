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
4..   ``nodes_t-j``     (``history`` = h > 0) 1 on the cells of all nodes in the network
                        (this agent included) j = 1..h steps ago
next  ``fnc_field``     (``fnc_field_channel``) FNC the swarm would have with this agent at
                        each cell, other nodes where they are now
last  ``fnc_field_t+h`` (``lookahead`` = (h, ...)) the same field with the replayed nodes
                        where they will be h steps from now: forecast from their past, or
                        (``lookahead_source="replay"``, privileged) the replay's truth;
                        other agents where they are now, crashed ones left out
====  ================  ======================================================================
"""

from __future__ import annotations

import numpy as np

from uanet_swarm.config import EnvConfig
from uanet_swarm.core import compile_kernel
from uanet_swarm.world import World


def channel_names(config: EnvConfig) -> list[str]:
    names = ["obstacles", "nodes", "goal", "self"]
    names += [f"nodes_t-{j}" for j in range(1, config.history + 1)]
    if config.fnc_field_channel:
        names.append("fnc_field")
    names += [f"fnc_field_t+{h}" for h in config.lookahead]
    return names


def observe(world: World) -> np.ndarray:
    """float32 ``(B, k, C, G, G)`` observations of every agent in every world."""
    cfg = world.config
    b, k, g = world.batch_size, cfg.n_agents, cfg.grid_size
    c = len(channel_names(cfg))
    obs = np.zeros((b, k, c, g * g), np.float32)
    active = world.active
    _paint_present(obs, world.node_positions(), active, world.labels, world.obstacles)

    for j in range(1, cfg.history + 1):
        past = _flat_cells(world.node_positions(ago=j), g)
        wb, wj = np.nonzero(active)
        seen = np.zeros((b, g * g), np.float32)
        seen[wb, past[wb, wj]] = 1.0
        obs[:, :, 3 + j] = seen[:, None, :]

    first = 4 + cfg.history
    if cfg.fnc_field_channel:
        for a in range(k):
            obs[:, a, first] = world.relay_field(a).reshape(b, g * g)
        first += 1
    if cfg.lookahead:
        for i, ahead in enumerate(world.replayed_at(cfg.lookahead)):  # shared by all agents
            for a in range(k):
                obs[:, a, first + i] = world.relay_field(a, ahead).reshape(b, g * g)
    return obs.reshape(b, k, c, g, g)


def _paint_present(obs: np.ndarray, pos: np.ndarray,  # pragma: no cover - compiled
                   active: np.ndarray, labels: np.ndarray, obstacles: np.ndarray) -> None:
    """Channels 0-3 of every agent's observation, into zeros ``obs`` ``(B, k, C, G * G)``:
    obstacles, the other nodes in the network, those among them in the agent's
    component (the goal map), the agent's own cell."""
    b, k = obs.shape[:2]
    n = active.shape[1]
    g = obstacles.shape[1]
    for w in range(b):
        for a in range(k):
            for row in range(g):
                for col in range(g):
                    obs[w, a, 0, row * g + col] = obstacles[w, row, col]
            for j in range(n):
                if j != a and active[w, j]:
                    cell = int(pos[w, j, 0]) * g + int(pos[w, j, 1])  # int16 would overflow
                    obs[w, a, 1, cell] = 1.0
                    if labels[w, j] == labels[w, a]:
                        obs[w, a, 2, cell] = 1.0
            obs[w, a, 3, int(pos[w, a, 0]) * g + int(pos[w, a, 1])] = 1.0


_paint_present = compile_kernel(_paint_present, boundscheck=False)


def state_channel_names(config: EnvConfig) -> list[str]:
    """Channels of :func:`global_state`: ``obstacles``, ``replayed`` (cells holding a
    replayed node) and ``uav_i`` (agent i's cell, empty once it has crashed)."""
    return ["obstacles", "replayed", *(f"uav_{i}" for i in range(config.n_agents))]


def global_state(world: World) -> np.ndarray:
    """float32 ``(B, 2 + k, G, G)``: the whole swarm of every world, for a centralised
    critic (PettingZoo's ``state()``); channels :func:`state_channel_names`."""
    cfg = world.config
    b, k, g = world.batch_size, cfg.n_agents, cfg.grid_size
    state = np.zeros((b, 2 + k, g * g), np.float32)
    state[:, 0] = world.obstacles.reshape(b, g * g)
    now = _flat_cells(world.node_positions(), g)  # (B, n), agents first
    rows = np.arange(b)[:, None]
    state[rows, 1, now[:, k:]] = 1.0
    wb, wa = np.nonzero(world.alive)
    state[wb, 2 + wa, now[wb, wa]] = 1.0
    return state.reshape(b, 2 + k, g, g)


def _flat_cells(positions: np.ndarray, g: int) -> np.ndarray:
    return positions[..., 0].astype(np.intp) * g + positions[..., 1]
