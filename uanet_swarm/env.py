"""The PettingZoo environment: a view over one ``World``.

``parallel_env(**config)`` is the native :class:`pettingzoo.ParallelEnv`; ``env(**config)``
the AEC version (``parallel_to_aec`` with PettingZoo's usual wrappers); ``raw_env`` the
AEC version without wrappers. Keywords are the fields of :class:`EnvConfig`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.logger import warn
from gymnasium.utils import EzPickle
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from uanet_swarm.config import EnvConfig
from uanet_swarm.core import N_ACTIONS, as_action
from uanet_swarm.mobility import resolve_mobility
from uanet_swarm.observation import channel_names, observe
from uanet_swarm.scenario import Episode, check_episode_fits, generate_episode
from uanet_swarm.world import World

if TYPE_CHECKING:
    from uanet_swarm.render import Renderer


class UanetParallelEnv(ParallelEnv, EzPickle):
    """A UANET of ``n_nodes`` UAVs; ``n_agents`` of them learn to restore connectivity.

    Observations: ``{"observation": float32 (C, G, G), "action_mask": int8 (9,)}`` (channels
    in :mod:`uanet_swarm.observation`). Actions: ``Discrete(9)`` (:data:`ACTION_DELTAS`).
    ``infos[agent]``: ``fnc``, ``nc`` (length ``n_nodes``), ``outcome``, ``step``,
    ``steps_above`` and ``fraction_above`` (share of steps with FNC >= threshold).

    ``reset(options={"episode": ep})`` replays a given :class:`Episode` instead of drawing one.
    """

    metadata: dict[str, Any] = {
        "name": "uanet_swarm_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(self, **kwargs: Any):
        EzPickle.__init__(self, **kwargs)
        self.config = EnvConfig.from_kwargs(**kwargs)
        self.render_mode = self.config.render_mode
        self.mobility = resolve_mobility(self.config.mobility)
        k, g = self.config.n_agents, self.config.grid_size
        self.possible_agents = [f"uav_{i}" for i in range(k)]
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.channels = channel_names(self.config)
        high = 1.0
        obs_space = spaces.Dict({
            "observation": spaces.Box(0.0, high, (len(self.channels), g, g), np.float32),
            "action_mask": spaces.Box(0, 1, (N_ACTIONS,), np.int8),
        })
        self._observation_spaces = {a: obs_space for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.agents: list[str] = []
        self.world: World | None = None
        self.episode: Episode | None = None
        self._seed_stream: np.random.Generator | None = None
        self._renderer: Renderer | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_spaces[agent]

    # --- episode -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict]]:
        """Start the episode of ``seed``; with no seed, the next one of the seeded stream."""
        episode = (options or {}).get("episode")
        if episode is not None:
            if not isinstance(episode, Episode):
                raise ValueError(f"options['episode'] must be an Episode, got {episode!r}")
            check_episode_fits(episode, self.config, self.mobility)
        else:
            if seed is not None:
                if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                    raise ValueError(f"seed must be a non-negative int, got {seed!r}")
                self._seed_stream = np.random.default_rng(int(seed))
                episode_seed = int(seed)
            else:
                if self._seed_stream is None:
                    self._seed_stream = np.random.default_rng()
                episode_seed = int(self._seed_stream.integers(2**31 - 1))
            episode = generate_episode(self.config, episode_seed, self.mobility)
        self.episode = episode
        self.world = World(self.config, [episode], max_speed=self.mobility.max_speed)
        self.agents = list(self.possible_agents)
        observations = self._observations(self.agents)
        infos = self._infos(self.agents, {a: "running" for a in self.agents})
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict[str, Any]) -> tuple[
            dict[str, dict[str, np.ndarray]], dict[str, float], dict[str, bool],
            dict[str, bool], dict[str, dict]]:
        """Move every live agent; see :meth:`World.step` for the dynamics and rewards."""
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            raise RuntimeError("the episode has ended (no live agents); call reset()")
        chosen = self._validate(actions)
        acting = list(self.agents)
        rewards_b, term_b, trunc_b = self.world.step(chosen[None])
        idx = [self._index[a] for a in acting]
        rewards = {a: float(rewards_b[0, i]) for a, i in zip(acting, idx)}
        terminations = {a: bool(term_b[0, i]) for a, i in zip(acting, idx)}
        truncations = {a: bool(trunc_b[0, i]) for a, i in zip(acting, idx)}
        observations = self._observations(acting)
        world_outcome = self.world.outcome(0)
        outcomes = {}
        for a, i in zip(acting, idx):
            if not self.world.alive[0, i]:
                outcomes[a] = "crash"
            elif world_outcome == "crash":
                outcomes[a] = "timeout"
            else:
                outcomes[a] = world_outcome
        infos = self._infos(acting, outcomes)
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _validate(self, actions: dict[str, Any]) -> np.ndarray:
        """Check every action before any state changes; return the (k,) action array."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions)}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"unknown agent {unknown[0]!r}; agents are {self.possible_agents}")
        chosen = np.zeros(self.config.n_agents, np.int64)
        for agent in self.agents:
            if agent not in actions:
                raise ValueError(f"no action for live agent {agent!r}")
            chosen[self._index[agent]] = _as_action(agent, actions[agent])
        return chosen

    def _running(self) -> tuple[World, Episode]:
        """The world and episode of the running episode (set by ``reset``)."""
        if self.world is None or self.episode is None:
            raise RuntimeError("call reset() first")
        return self.world, self.episode

    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        world, _ = self._running()
        obs = observe(world)[0]
        mask = world.action_mask()[0]
        return {a: {"observation": obs[self._index[a]], "action_mask": mask[self._index[a]]}
                for a in agents}

    def _infos(self, agents: list[str], outcomes: dict[str, str]) -> dict[str, dict]:
        w, episode = self._running()
        common = {
            "fnc": float(w.fnc[0]),
            "step": w.t,
            "steps_above": int(w.steps_above[0]),
            "fraction_above": float(w.steps_above[0]) / max(w.t, 1),
            "seed": episode.seed,
        }
        return {a: {**common, "nc": w.nc[0].copy(), "outcome": outcomes[a]} for a in agents}

    # --- drawing -----------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self.world is None or self.episode is None:
            raise RuntimeError("call reset() before render()")
        from uanet_swarm.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.config, human=self.render_mode == "human",
                                      fps=self.metadata["render_fps"])
        frame = self._renderer.draw(self.world, 0, self.episode)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _as_action(agent: str, value: Any) -> int:
    try:
        return as_action(value)
    except ValueError as err:
        raise ValueError(f"action for {agent!r}: {err}") from None


def parallel_env(**kwargs: Any) -> UanetParallelEnv:
    """The swarm as a PettingZoo ParallelEnv (keywords: :class:`EnvConfig` fields)."""
    return UanetParallelEnv(**kwargs)


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC version as ``parallel_to_aec`` gives it (with only its own order check)."""
    return parallel_to_aec(UanetParallelEnv(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    """The AEC version with PettingZoo's usual wrappers (bounds and order checks)."""
    aec = raw_env(**kwargs)
    aec = wrappers.AssertOutOfBoundsWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)
