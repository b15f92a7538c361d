"""The batched simulator: B worlds stepped in lockstep (VMAS style).

A ``World`` holds B episodes of the same config. Node order in every world is the
``n_agents`` learning agents first (``uav_0 ...``), then the replayed nodes. One step:
agents move (or crash), replayed nodes advance one row of their trajectory, connectivity
is recomputed (Eqs. 6-7) and the paper's rewards are paid (Section 4). Worlds whose
episode has ended are frozen: ``step`` ignores their actions, and their positions and
connectivity stay as they were at their last step (``end_step``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, overload

import numpy as np

from uanet_swarm.config import EnvConfig
from uanet_swarm.connectivity import (
    component_labels,
    connectivity_from_labels,
    fnc_field,
)
from uanet_swarm.core import ACTION_DELTAS, N_ACTIONS, reaches_threshold
from uanet_swarm.mobility.base import speed_of
from uanet_swarm.scenario import Episode, check_seed, generate_episode

if TYPE_CHECKING:
    from uanet_swarm.mobility import Mobility

_PADDED_DELTAS = ACTION_DELTAS + 1  # index into the padded obstacle map


class World:
    """B UANET episodes stepped together.

    Attributes (``k`` agents, ``m`` replayed nodes, ``n = k + m``, ``T = max_steps``):
        t: steps taken (the same in every world).
        trajectories: int16 ``(B, T + 1, m, 2)`` replayed cells.
        obstacles: bool ``(B, G, G)``.
        agent_path: int16 ``(B, T + 1, k, 2)``; row ``t`` is where the agents are now.
        alive: bool ``(B, k)``: not crashed.
        done: bool ``(B,)``: the episode has ended.
        success: bool ``(B,)``: FNC reached the threshold (first time, in continuous mode).
        labels, nc, fnc: connectivity of the current positions.
        steps_above: int ``(B,)`` steps ending with FNC >= threshold.
    """

    def __init__(self, config: EnvConfig, episodes: Sequence[Episode],
                 max_speed: int | None = None):
        """``max_speed``: the episodes' mobility's (look-ahead forecasts need it); None
        resolves ``config.mobility`` the first time it is asked for."""
        if not episodes:
            raise ValueError("a World needs at least one episode")
        self.config = config
        self.episodes = list(episodes)
        self._max_speed = max_speed
        b, k, t_max = len(episodes), config.n_agents, config.max_steps
        self.batch_size = b
        self._world_index = np.arange(b)[:, None]
        self.links = config.link_model
        self.trajectories = np.stack([e.mobility.positions for e in episodes])
        self.obstacles = np.stack([e.obstacles for e in episodes])
        # obstacles with a one-cell border of "off the map": one gather gives the mask
        self._blocked = np.ones((b, config.grid_size + 2, config.grid_size + 2), bool)
        self._blocked[:, 1:-1, 1:-1] = self.obstacles
        self.agent_path = np.zeros((b, t_max + 1, k, 2), np.int16)
        self.agent_path[:, 0] = np.stack([e.agent_start for e in episodes])
        self.t = 0
        self._set_alive(np.ones((b, k), bool))
        self.done = np.zeros(b, bool)
        self.end_step = np.full(b, t_max)  # the step each episode ended at (once done)
        self.success = np.zeros(b, bool)
        self.crashed_at = np.full((b, k), -1)
        self.steps_above = np.zeros(b, np.int64)
        self._update_connectivity()

    @classmethod
    def from_seeds(cls, config: EnvConfig, seeds: Sequence[int] | np.ndarray,
                   mobility: Mobility | None = None) -> World:
        """Generate one episode per seed (``generate_episode``) and batch them."""
        from uanet_swarm.mobility import resolve_mobility

        source = mobility if mobility is not None else resolve_mobility(config.mobility)
        return cls(config, [generate_episode(config, check_seed(s), source) for s in seeds],
                   max_speed=speed_of(source))

    # --- state views -------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return self.config.n_nodes

    @property
    def agent_pos(self) -> np.ndarray:
        """int16 ``(B, k, 2)`` current agent cells."""
        return self.agent_path[:, self.t]

    def node_positions(self, *, ago: int = 0) -> np.ndarray:
        """int16 ``(B, n, 2)`` cells of all nodes (agents first) ``ago`` steps before now
        (no earlier than step 0).

        A world whose episode has ended stays as it was at its last step, which is its
        "now": ``ago`` counts back from there.
        """
        if ago < 0:
            raise ValueError(f"ago must be >= 0 steps, got {ago}")
        if not self._ended_early.any():
            t = max(self.t - ago, 0)
            return np.concatenate([self.agent_path[:, t], self.trajectories[:, t]], axis=1)
        rows = np.maximum(self.own_step - ago, 0)
        w = np.arange(self.batch_size)
        return np.concatenate([self.agent_path[w, rows], self.trajectories[w, rows]], axis=1)

    @property
    def _ended_early(self) -> np.ndarray:
        return self.end_step < self.t

    @property
    def own_step(self) -> np.ndarray:
        """int ``(B,)``: each world's step, ``t``, or its last step once it has ended (an
        ended world stays as it was then)."""
        return np.minimum(self.t, self.end_step)

    @property
    def active(self) -> np.ndarray:
        """bool ``(B, n)``: nodes in the network (crashed agents have left it)."""
        return self._active

    def _set_alive(self, alive: np.ndarray) -> None:
        self.alive = alive
        m = self.trajectories.shape[2]
        self._active = np.concatenate([alive, np.ones((self.batch_size, m), bool)], axis=1)

    def _update_connectivity(self, frozen: np.ndarray | None = None) -> None:
        """Connectivity of the current positions; ``frozen`` worlds keep their values and
        cost nothing.

        Labels are comparable within a world only.
        """
        active = self.active
        pos = np.concatenate([self.agent_path[:, self.t], self.trajectories[:, self.t]], axis=1)
        span = self.config.grid_size - 1
        if frozen is None or not frozen.any():
            self.labels = component_labels(pos, self.links, active, span=span)
            self.nc, self.fnc = connectivity_from_labels(self.labels, active)
            return
        run = ~frozen
        if not run.any():
            return
        lab = component_labels(pos[run], self.links, active[run], span=span)
        nc, fnc = connectivity_from_labels(lab, active[run])
        self.labels, self.nc, self.fnc = self.labels.copy(), self.nc.copy(), self.fnc.copy()
        self.labels[run], self.nc[run], self.fnc[run] = lab, nc, fnc

    def action_mask(self) -> np.ndarray:
        """int8 ``(B, k, 9)``: 1 for moves that stay on the map and off obstacles."""
        target = self.agent_path[:, self.t, :, None, :] + _PADDED_DELTAS  # (B, k, 9, 2)
        blocked = self._blocked[self._world_index[:, :, None], target[..., 0], target[..., 1]]
        return (~blocked).view(np.int8)

    def relay_field(self, agent: int, replayed: np.ndarray | None = None) -> np.ndarray:
        """FNC field ``(B, G, G)`` for ``agent``: FNC if it stood at each cell now, or with
        the replayed nodes at ``replayed`` ``(B, m, 2)`` instead (``replayed_at``; the
        other agents stay where they are)."""
        others = np.ones(self.n_nodes, bool)
        others[agent] = False
        pos = self.node_positions()  # a fresh array
        if replayed is not None:
            pos[:, self.config.n_agents:] = replayed
        return fnc_field(pos[:, others], self.links, self.config.grid_size,
                         active=self.active[:, others])

    def replayed_at(self, steps: Sequence[int]) -> np.ndarray:
        """int16 ``(S, B, m, 2)``: the replayed nodes each of ``steps`` steps from now (at
        most the episode's last step), forecast from their past (one forecast per world, to
        the furthest step) or, with ``lookahead_source="replay"``, the replay's own future
        (privileged)."""
        from uanet_swarm.mobility.forecast import forecast

        ahead = np.asarray(steps, np.int64)
        t_max = self.trajectories.shape[1] - 1
        now = self.own_step
        if self.config.lookahead_source == "replay":
            rows = np.minimum(now[None] + ahead[:, None], t_max)  # (S, B)
            return self.trajectories[np.arange(self.batch_size)[None], rows]
        out = np.empty((len(ahead),) + self.trajectories[:, 0].shape, self.trajectories.dtype)
        for t in np.unique(now):
            sel = np.flatnonzero(now == t)
            past = self.trajectories[sel, :t + 1]  # (b, t + 1, m, 2): what has been seen
            reach = np.minimum(ahead, t_max - int(t))  # no further than the last step
            b, seen, m, _ = past.shape
            flat = past.transpose(1, 0, 2, 3).reshape(seen, b * m, 2)  # nodes independent
            # row h - 1 of a forecast is the same for any horizon >= h; row -1: now
            guess = np.concatenate([forecast(flat, int(reach.max()), self.config.grid_size,
                                             self.max_speed), flat[-1:]])
            out[:, sel] = guess[reach - 1].reshape(len(ahead), b, m, 2)
        return out

    @property
    def max_speed(self) -> int:
        """Most cells a replayed node moves per step (its mobility's ``max_speed``)."""
        if self._max_speed is None:
            from uanet_swarm.mobility import resolve_mobility

            self._max_speed = speed_of(resolve_mobility(self.config.mobility))
        return self._max_speed

    # --- dynamics ----------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every running world one step.

        Args:
            actions: int ``(B, k)`` in ``[0, 9)``; entries of dead agents / ended worlds
                are ignored.

        Returns:
            ``(rewards, terminated, truncated)``, each ``(B, k)``; only agents alive at
            the start of the step and in running worlds get non-zero / True entries.
        """
        cfg = self.config
        actions = np.asarray(actions)
        b, k = self.alive.shape
        if actions.shape != (b, k):
            raise ValueError(f"actions must have shape {(b, k)}, got {actions.shape}")
        if actions.dtype.kind not in "iu":
            raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
        if self.t >= cfg.max_steps:
            raise RuntimeError("every episode has reached max_steps; reset first")
        moving = self.alive & ~self.done[:, None]
        bad = moving & ((actions < 0) | (actions >= N_ACTIONS))
        if bad.any():
            raise ValueError(f"action {actions[bad][0]} is outside Discrete({N_ACTIONS})")

        g = cfg.grid_size
        old = self.agent_path[:, self.t]
        new = old + ACTION_DELTAS[actions * moving]
        off_map = ((new < 0) | (new >= g)).any(axis=-1)  # only movers can leave the map
        if off_map.any():
            new[off_map] = old[off_map]  # a node never leaves the map
        crash = self.obstacles[self._world_index, new[..., 0], new[..., 1]]
        crash &= moving
        crash |= off_map
        if k > 1 and cfg.agent_collision == "block":
            # only agents still in the air block a cell: crashed ones have left
            new = _cancel_collisions(old, new, moving & ~crash, self.alive & ~crash)

        self.t += 1
        self.agent_path[:, self.t] = new
        if crash.any():
            self._set_alive(self.alive & ~crash)
            self.crashed_at[crash] = self.t
        was_done = self.done.copy()
        self._update_connectivity(frozen=was_done)

        reached = reaches_threshold(self.fnc, cfg.threshold)
        reached &= ~was_done
        reached &= self.alive.any(axis=1)
        self.steps_above += reached
        self.success |= reached
        live = moving & ~crash
        won = live & reached[:, None]
        # each reward as given (not reward_step + (reward_success - reward_step): 0.3
        # would come out 0.30000000000000004)
        rewards = np.where(live, float(cfg.reward_step), 0.0)  # float for int settings too
        rewards[won] = cfg.reward_success
        if crash.any():
            rewards[crash] = cfg.reward_crash
        terminated = crash if cfg.continuous else crash | won
        last = self.t >= cfg.max_steps
        truncated = live & ~terminated if last else np.zeros_like(live)
        ended = np.logical_not(self.alive.any(axis=1))
        if last:
            ended[:] = True
        if not cfg.continuous:
            ended |= reached
        self.end_step[ended & ~was_done] = self.t
        self.done |= ended
        return rewards, terminated, truncated

    @overload
    def outcome(self, index: None = None) -> np.ndarray: ...
    @overload
    def outcome(self, index: int) -> str: ...
    def outcome(self, index: int | None = None) -> np.ndarray | str:
        """Outcome "success", "crash" (no agent left), "timeout" or "running": an object
        array over worlds, or the string of world ``index``."""
        if index is not None:  # one world, without the arrays (the env asks every step)
            if self.success[index] and (self.done[index] or not self.config.continuous):
                return "success"
            if not self.done[index]:
                return "running"
            return "timeout" if self.alive[index].any() else "crash"
        out = np.full(self.batch_size, "running", dtype=object)
        out[self.done & ~self.success] = "timeout"
        out[self.done & ~self.success & ~self.alive.any(axis=1)] = "crash"
        out[self.success & (self.done | (not self.config.continuous))] = "success"
        return out

    # --- derived views for planners and renderers ---------------------------------------
    def clone(self) -> World:
        """An independent copy (planners roll it forward to look ahead)."""
        other = object.__new__(World)
        other.__dict__ = {key: (value.copy() if isinstance(value, np.ndarray) else value)
                          for key, value in self.__dict__.items()}
        other.episodes = list(self.episodes)
        return other


def _cancel_collisions(old: np.ndarray, new: np.ndarray, movable: np.ndarray,
                       present: np.ndarray) -> np.ndarray:
    """Anti-collision: agents that would end in a cell shared with another agent stay put.

    Only ``present`` agents (alive after this step) occupy cells. Repeats until no two
    share a cell (a reverted agent may now block another); at most k rounds.
    """
    new = new.copy()
    k = new.shape[1]
    for _ in range(k):
        same = np.all(new[:, :, None] == new[:, None, :], axis=-1)
        same &= present[:, :, None] & present[:, None, :]
        same[:, np.arange(k), np.arange(k)] = False
        clash = same.any(axis=2) & movable & np.any(new != old, axis=-1)
        if not clash.any():
            break
        new[clash] = old[clash]
    return new
