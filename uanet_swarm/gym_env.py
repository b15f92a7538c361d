"""A Gymnasium single-agent view of the swarm (``n_agents=1``): ``gymnasium.make(GYM_ENV_ID)``.

The view is a thin shell over :class:`UanetParallelEnv`: the same observation
``{"observation": float32 (C, G, G), "action_mask": int8 (9,)}``, the same ``Discrete(9)``
actions, rewards and infos, and the same episodes for the same seeds (``reset(seed=s)``
plays episode ``s``; later seedless resets draw from a stream seeded by ``s``, exactly as
the ParallelEnv does). Keywords are the fields of :class:`EnvConfig`.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from uanet_swarm.env import UanetParallelEnv, episode_option
from uanet_swarm.scenario import check_seed

GYM_ENV_ID = "UanetSwarm-v0"
_AGENT = "uav_0"


class UanetGymEnv(gymnasium.Env):
    """One learning UAV among ``n_nodes - 1`` replayed nodes, as a ``gymnasium.Env``."""

    metadata = {
        "render_modes": UanetParallelEnv.metadata["render_modes"],
        "render_fps": UanetParallelEnv.metadata["render_fps"],
    }

    def __init__(self, **kwargs: Any):
        if kwargs.setdefault("n_agents", 1) != 1:
            raise ValueError(f"the Gymnasium view has one agent; got n_agents="
                             f"{kwargs['n_agents']!r} (use uanet_swarm.parallel_env for more)")
        self.swarm = UanetParallelEnv(**kwargs)
        self.config = self.swarm.config
        self.render_mode = self.config.render_mode
        self.observation_space = self.swarm.observation_space(_AGENT)
        self.action_space = self.swarm.action_space(_AGENT)

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict]:
        """As the ParallelEnv's ``reset``: a ``seed`` reseeds the stream (with
        ``options={"episode": ep}`` too), and a refused reset changes nothing."""
        episode = episode_option(options)
        seed = check_seed(seed) if seed is not None else None
        old_rng, old_seed = self._np_random, self._np_random_seed
        old_state = old_rng.bit_generator.state if old_rng is not None else None
        super().reset(seed=seed)
        # One RNG: a seedless reset draws the episode seed from np_random, which Gymnasium
        # seeds like the ParallelEnv's stream (default_rng(seed)), so both play the same list;
        # a replayed episode draws nothing, as in the ParallelEnv.
        if seed is None and episode is None:
            seed = int(self.np_random.integers(2**31 - 1))
        try:
            observations, infos = self.swarm.reset(seed=seed, options=options)
        except BaseException:  # the generator as it was, where it was
            if old_rng is not None and old_state is not None:
                old_rng.bit_generator.state = old_state
            self._np_random, self._np_random_seed = old_rng, old_seed
            raise
        return observations[_AGENT], infos[_AGENT]

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        if self.swarm.world is None:  # never reset
            raise RuntimeError("call reset() before step()")
        if not self.swarm.agents:
            raise RuntimeError("the episode has ended; call reset()")
        observations, rewards, terminations, truncations, infos = self.swarm.step(
            {_AGENT: action})
        return (observations[_AGENT], rewards[_AGENT], terminations[_AGENT],
                truncations[_AGENT], infos[_AGENT])

    def action_masks(self) -> np.ndarray:
        """bool ``(9,)``: the moves allowed now (sb3-contrib's ``MaskablePPO`` asks for this)."""
        if self.swarm.world is None:
            raise RuntimeError("call reset() before action_masks()")
        return self.swarm.world.action_mask()[0, 0].astype(bool)

    def render(self) -> np.ndarray | None:
        return self.swarm.render()

    def close(self) -> None:
        self.swarm.close()


def register() -> None:
    """Register :data:`GYM_ENV_ID` with Gymnasium (done once, when this module is imported)."""
    if GYM_ENV_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ENV_ID, entry_point=f"{__name__}:UanetGymEnv")


register()
