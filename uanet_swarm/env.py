"""The PettingZoo environment: a view over one ``World``.

``parallel_env(**config)`` is the native :class:`pettingzoo.ParallelEnv`; ``env(**config)``
the AEC version (``parallel_to_aec`` with PettingZoo's usual wrappers); ``raw_env`` the
AEC version without them. Both check each action on its own turn. Keywords are the fields
of :class:`EnvConfig`.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from gymnasium.logger import warn
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from uanet_swarm.config import EnvConfig
from uanet_swarm.core import N_ACTIONS, as_action
from uanet_swarm.mobility import Mobility, resolve_mobility, speed_of
from uanet_swarm.observation import channel_names, global_state, observe, state_channel_names
from uanet_swarm.scenario import Episode, check_episode_fits, check_seed, generate_episode
from uanet_swarm.world import World

if TYPE_CHECKING:
    from uanet_swarm.render import Renderer


class UanetParallelEnv(ParallelEnv):
    """A UANET of ``n_nodes`` UAVs; ``n_agents`` of them learn to restore connectivity.

    Observations: ``{"observation": float32 (C, G, G), "action_mask": int8 (9,)}`` (channels
    in :mod:`uanet_swarm.observation`). Actions: ``Discrete(9)`` (:data:`ACTION_DELTAS`).
    ``infos[agent]``: ``fnc``, ``nc`` (length ``n_nodes``), ``outcome``, ``step``,
    ``steps_above``, ``fraction_above`` (share of steps with FNC >= threshold) and
    ``seed`` (the episode's).

    ``reset(options={"episode": ep})`` replays a given :class:`Episode` instead of drawing one.
    """

    metadata: dict[str, Any] = {
        "name": "uanet_swarm_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(self, **kwargs: Any):
        self.config = EnvConfig.from_kwargs(**kwargs)
        self.render_mode = self.config.render_mode
        self.mobility = resolve_mobility(self.config.mobility)
        k, g = self.config.n_agents, self.config.grid_size
        self.possible_agents = [f"uav_{i}" for i in range(k)]
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.channels = channel_names(self.config)
        high = 1.0
        # one space object per agent: seeding or sampling one leaves the others alone
        self.observation_spaces = {a: spaces.Dict({
            "observation": spaces.Box(0.0, high, (len(self.channels), g, g), np.float32),
            "action_mask": spaces.Box(0, 1, (N_ACTIONS,), np.int8),
        }) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_channels = state_channel_names(self.config)
        self.state_space = spaces.Box(0.0, 1.0, (len(self.state_channels), g, g), np.float32)
        self.agents: list[str] = []
        self.world: World | None = None
        self.episode: Episode | None = None
        self._seed_stream: np.random.Generator | None = None
        self._renderer: Renderer | None = None

    def __deepcopy__(self, memo: dict[int, Any]) -> UanetParallelEnv:
        """A copy of the env as it is, mid-episode included: its world (cloned), live
        agents, seed stream and spaces, so stepping either leaves the other alone. The
        copy shares the read-only mobility source and episode, and has no window: it
        opens its own."""
        other = object.__new__(type(self))
        memo[id(self)] = other
        memo[id(self.mobility)] = self.mobility  # also where the config holds it
        if self.episode is not None:  # as World.clone shares its episodes
            memo[id(self.episode)] = self.episode
        if self.world is not None:  # so a copy of (env, env.world) holds one world
            memo[id(self.world)] = self.world.clone()
        for key, value in self.__dict__.items():
            other.__dict__[key] = None if key == "_renderer" else copy.deepcopy(value, memo)
        return other

    def __getstate__(self) -> dict[str, Any]:
        """``pickle`` keeps the running episode as :meth:`__deepcopy__` does; a named
        mobility (``"paris"``, a file) is resolved again on loading, not pickled."""
        state = {**self.__dict__, "_renderer": None}
        if not isinstance(self.config.mobility, Mobility):
            del state["mobility"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "mobility" not in state:
            state = {**state, "mobility": resolve_mobility(state["config"].mobility)}
        self.__dict__.update(state)

    def state(self) -> np.ndarray:
        """The global state for centralised critics (MAPPO, QMIX): float32 ``(2 + k, G, G)``,
        channels ``state_channels`` (obstacles, replayed nodes, each agent's cell)."""
        world, _ = self._running()
        return global_state(world)[0]

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # --- episode -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict]]:
        """Start the episode of ``seed``; with no seed, the next one of the seeded stream.

        ``options={"episode": ep}`` replays ``ep`` instead (a ``seed`` given with it still
        reseeds the stream). Everything is checked and built before any attribute changes,
        so a refused reset leaves the running episode as it was.
        """
        episode = episode_option(options)
        stream, state = self._seed_stream, None
        if seed is not None:
            stream = np.random.default_rng(check_seed(seed))
        elif stream is None:
            stream = np.random.default_rng()
        elif episode is None:
            state = stream.bit_generator.state  # put back if this reset fails
        try:
            if episode is not None:
                check_episode_fits(episode, self.config, self.mobility)
            else:
                episode_seed = int(seed) if seed is not None else int(
                    stream.integers(2**31 - 1))
                episode = generate_episode(self.config, episode_seed, self.mobility)
            world = World(self.config, [episode], max_speed=speed_of(self.mobility))
            agents = list(self.possible_agents)
            observations = self._observations(world, agents)
            infos = self._infos(world, episode, agents, {a: "running" for a in agents})
        except BaseException:
            if state is not None:
                stream.bit_generator.state = state
            raise
        self._seed_stream, self.episode, self.world, self.agents = stream, episode, world, agents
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
        world, episode = self._running()
        observations = self._observations(world, acting)
        # a live agent means the world's outcome is not "crash" (that needs none alive)
        world_outcome = world.outcome(0)
        outcomes = {a: world_outcome if world.alive[0, i] else "crash"
                    for a, i in zip(acting, idx)}
        infos = self._infos(world, episode, acting, outcomes)
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _validate(self, actions: dict[str, Any]) -> np.ndarray:
        """Check every action before any state changes; return the (k,) action array.

        Live agents need a valid action. For an agent that has ended, None is ignored and
        any other value is checked like a live agent's, then ignored.
        """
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
        live = set(self.agents)
        for agent, value in actions.items():
            if agent not in live and value is not None:
                _as_action(agent, value, " (it has ended: pass None or a valid action)")
        return chosen

    def _running(self) -> tuple[World, Episode]:
        """The world and episode of the running episode (set by ``reset``)."""
        if self.world is None or self.episode is None:
            raise RuntimeError("call reset() first")
        return self.world, self.episode

    def _observations(self, world: World, agents: list[str]
                      ) -> dict[str, dict[str, np.ndarray]]:
        obs = observe(world)[0]
        mask = world.action_mask()[0]
        return {a: {"observation": obs[self._index[a]], "action_mask": mask[self._index[a]]}
                for a in agents}

    def _infos(self, w: World, episode: Episode, agents: list[str], outcomes: dict[str, str]
               ) -> dict[str, dict]:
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


#: The keys ``reset(options=...)`` understands.
RESET_OPTIONS = ("episode",)
#: Keys accepted and ignored: PettingZoo's API tests probe ``reset(options={"options": 1})``.
IGNORED_RESET_OPTIONS = ("options",)


def episode_option(options: Any) -> Episode | None:
    """The ``Episode`` of ``reset(options=...)`` (None: draw one), or ``ValueError`` naming a
    non-dict ``options``, an unknown key or a value that is not an ``Episode``."""
    if options is None:
        return None
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict (or None), got {options!r}")
    unknown = sorted(map(repr, set(options) - set(RESET_OPTIONS) - set(IGNORED_RESET_OPTIONS)))
    if unknown:
        raise ValueError(f"unknown reset option(s) {', '.join(unknown)}; known: "
                         f"{list(RESET_OPTIONS)}")
    episode = options.get("episode")
    if episode is not None and not isinstance(episode, Episode):
        raise ValueError(f"options['episode'] must be an Episode, got {episode!r}")
    return episode


def _as_action(agent: str, value: Any, note: str = "") -> int:
    try:
        return as_action(value)
    except ValueError as err:
        raise ValueError(f"action for {agent!r}{note}: {err}") from None


def parallel_env(**kwargs: Any) -> UanetParallelEnv:
    """The swarm as a PettingZoo ParallelEnv (keywords: :class:`EnvConfig` fields)."""
    return UanetParallelEnv(**kwargs)


def _check_turn(aec: Any, action: Any) -> int | None:
    """An AEC turn's action checked as the ParallelEnv checks it (``as_action``), before
    it is stored: an ended agent's turn takes None."""
    agent = aec.agent_selection
    if aec.terminations[agent] or aec.truncations[agent]:
        if action is not None:
            raise ValueError(f"action for {agent!r} (it has ended: its turn takes None): got "
                             f"{action!r}")
        return None
    return _as_action(agent, action)


class _CheckedParallelToAEC(parallel_to_aec_wrapper):
    """``parallel_to_aec`` checking each action on its own turn (:func:`_check_turn`): a bad
    one is a ``ValueError`` naming the agent and value, and the turn stays with that agent.
    A subclass rather than a wrapper, so ``aec_to_parallel`` still unwraps it to the
    native ParallelEnv."""

    def step(self, action: Any) -> None:
        super().step(_check_turn(self, action))


class _CheckedActions(wrappers.BaseWrapper):
    """The same check in front of PettingZoo's ``AssertOutOfBoundsWrapper``, whose own
    message does not name the value."""

    def step(self, action: Any) -> None:
        super().step(_check_turn(self, action))


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC version as ``parallel_to_aec`` gives it (with only its own order check), each
    action checked on its own turn."""
    return wrappers.OrderEnforcingWrapper(_CheckedParallelToAEC(UanetParallelEnv(**kwargs)))


def env(**kwargs: Any) -> AECEnv:
    """The AEC version with PettingZoo's usual wrappers (bounds and order checks); our own
    action check comes first, so a bad action's error names it."""
    aec = wrappers.AssertOutOfBoundsWrapper(parallel_to_aec_wrapper(UanetParallelEnv(**kwargs)))
    return wrappers.OrderEnforcingWrapper(_CheckedActions(aec))  # checked once, outermost
