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
from uanet_swarm.core import ACTION_DELTAS, N_ACTIONS, compile_kernel, reaches_threshold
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
        new = np.empty_like(self.agent_path[:, 0])
        crash = np.empty((b, k), bool)
        # every action is checked before anything is written (an int64 view of a uint64
        # above 2**63 is negative: out of range too)
        bad = _move_agents(self.agent_path[:, self.t], actions.astype(np.int64, copy=False),
                           moving, self._blocked, _DELTAS, new, crash)
        if bad >= 0:
            raise ValueError(f"action {actions.flat[bad]} is outside Discrete({N_ACTIONS})")
        if k > 1 and cfg.agent_collision == "block":
            # only agents still in the air block a cell: crashed ones have left
            new = _cancel_collisions(self.agent_path[:, self.t], new, moving & ~crash,
                                     self.alive & ~crash)

        self.t += 1
        self.agent_path[:, self.t] = new
        if crash.any():
            self._set_alive(self.alive & ~crash)
            self.crashed_at[crash] = self.t
        was_done = self.done.copy()
        self._update_connectivity(frozen=was_done)

        rewards = np.empty((b, k))
        terminated = np.empty((b, k), bool)
        truncated = np.empty((b, k), bool)
        _settle(reaches_threshold(self.fnc, cfg.threshold), was_done, moving, crash,
                self.alive, float(cfg.reward_step), float(cfg.reward_success),
                float(cfg.reward_crash), cfg.continuous, self.t >= cfg.max_steps, self.t,
                self.steps_above, self.success, self.done, self.end_step,
                rewards, terminated, truncated)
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


def _move_agents(old: np.ndarray, actions: np.ndarray, moving: np.ndarray,  # pragma: no cover
                 blocked: np.ndarray, deltas: np.ndarray, new: np.ndarray,
                 crash: np.ndarray) -> int:
    """Where each agent's action takes it: ``new`` ``(B, k, 2)`` and ``crash`` ``(B, k)``.

    Action ``a`` moves by ``deltas[a]`` (``ACTION_DELTAS``; an argument, not a global,
    which numba would freeze into its cached code). An agent that is not ``moving``
    (crashed, or its world has ended) stays. One that leaves the map stays on its cell and
    crashes; one that flies onto an obstacle moves there and crashes (``blocked`` is the
    obstacle map with a border of "off the map"). Returns the flat index of the first
    moving agent whose action is not in ``[0, len(deltas))``, or -1; then nothing has been
    written.
    """
    b, k = actions.shape
    g = blocked.shape[1] - 2
    n_actions = deltas.shape[0]
    for w in range(b):
        for a in range(k):
            if moving[w, a] and not 0 <= actions[w, a] < n_actions:
                return w * k + a
    for w in range(b):
        for a in range(k):
            row, col = old[w, a, 0], old[w, a, 1]
            hit = False
            if moving[w, a]:
                to_row = row + deltas[actions[w, a], 0]
                to_col = col + deltas[actions[w, a], 1]
                hit = blocked[w, to_row + 1, to_col + 1]
                if 0 <= to_row < g and 0 <= to_col < g:  # off the map: stay on the cell
                    row, col = to_row, to_col
            new[w, a, 0], new[w, a, 1] = row, col
            crash[w, a] = hit
    return -1


def _settle(reached: np.ndarray, was_done: np.ndarray,  # pragma: no cover - compiled
            moving: np.ndarray, crash: np.ndarray, alive: np.ndarray, reward_step: float,
            reward_success: float, reward_crash: float, continuous: bool, last: bool, t: int,
            steps_above: np.ndarray, success: np.ndarray, done: np.ndarray,
            end_step: np.ndarray, rewards: np.ndarray, terminated: np.ndarray,
            truncated: np.ndarray) -> None:
    """The paper's rewards (Section 4) and the ends of episodes, after a step's moves.

    A running world whose FNC ``reached`` the threshold succeeds (its first success in
    continuous mode ends nothing). Agents that were ``moving`` and did not crash get
    ``reward_success`` if it did, else ``reward_step``; crashed ones ``reward_crash``,
    and they terminate, as do all live agents of a success outside continuous mode.
    At the ``last`` step every live agent is truncated. Updates ``steps_above``,
    ``success``, ``done`` and ``end_step`` in place; writes each reward exactly as
    configured (0.0 for agents that did not move).
    """
    b, k = crash.shape
    for w in range(b):
        won_here = reached[w] and not was_done[w]
        any_alive = False
        for a in range(k):
            any_alive |= alive[w, a]
        won_here &= any_alive
        steps_above[w] += won_here
        success[w] |= won_here
        for a in range(k):
            live = moving[w, a] and not crash[w, a]
            won = live and won_here
            if crash[w, a]:
                rewards[w, a] = reward_crash
            elif won:
                rewards[w, a] = reward_success
            elif live:
                rewards[w, a] = reward_step
            else:
                rewards[w, a] = 0.0
            terminated[w, a] = crash[w, a] or (won and not continuous)
            truncated[w, a] = last and live and not terminated[w, a]
        ended = last or not any_alive or (won_here and not continuous)
        if ended and not was_done[w]:
            end_step[w] = t
        done[w] |= ended


_DELTAS = ACTION_DELTAS.astype(np.int64)  # int64 sums: no int16 wrap-around in Python
_move_agents = compile_kernel(_move_agents, boundscheck=False)
_settle = compile_kernel(_settle, boundscheck=False)
