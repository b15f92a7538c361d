"""PettingZoo wrappers that MARL libraries need around the swarm (docs/byop.md).

- :class:`SB3View`: for SuperSuit + Stable-Baselines3 (``examples/train_sb3_ppo.py``);
- :class:`NumericInfos`: for TorchRL's ``PettingZooWrapper`` (``examples/torchrl_rollout.py``).

Both wrap the unmodified :class:`uanet_swarm.env.UanetParallelEnv`; the env itself stays
as PettingZoo's API tests check it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from uanet_swarm.core import OUTCOMES


class SB3View(BaseParallelWrapper):
    """The swarm with a Box observation and every agent present until the episode ends.

    - SB3's ``MlpPolicy`` wants a Box: the view keeps the ``(C, G, G)`` map of the Dict
      observation (``SB3Policy`` applies the action mask at play time);
    - a vector env has a fixed number of slots: a crashed agent keeps its slot with zero
      observations and zero reward until the episode ends ("black death"), and every slot
      is done together, when the episode ends;
    - reset infos are empty: SuperSuit's auto-reset merges them over the last step's,
      which would hide the ended episode's outcome, step and FNC from SB3 callbacks;
    - ``infos[agent]["TimeLimit.truncated"]`` tells SB3 which ends to bootstrap.
    """

    def __init__(self, env: Any):
        super().__init__(env)
        self.agents: list[str] = []
        self._dead_obs = np.zeros_like(self.observation_space(env.possible_agents[0]).low)

    def observation_space(self, agent: str) -> Any:
        return self.env.observation_space(agent)["observation"]

    @property
    def observation_spaces(self) -> dict[str, Any]:
        """The Box of every agent, as :meth:`observation_space` gives it (the dict some
        wrappers read instead; the base wrapper would pass on the env's Dict spaces)."""
        return {a: self.observation_space(a) for a in self.env.possible_agents}

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict, dict]:
        observations, _ = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.possible_agents)
        return {a: o["observation"] for a, o in observations.items()}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, int | None]) -> tuple[dict, dict, dict, dict, dict]:
        """Step the live agents; a crashed agent's action is ignored (passed on as None).
        The env checks the rest before it steps: a ``ValueError`` for an unknown agent or
        a live one without an action."""
        if isinstance(actions, dict):
            live = set(self.env.agents)
            actions = {a: v if a in live else None for a, v in actions.items()}
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        ended = not self.env.agents
        obs, rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:
            if a in observations:  # acted this step (it may have just crashed)
                obs[a], rew[a], info[a] = observations[a]["observation"], rewards[a], infos[a]
            else:  # crashed earlier: black death
                obs[a], rew[a], info[a] = self._dead_obs, 0.0, {}
            term[a] = ended and not truncations.get(a, False)
            trunc[a] = ended and truncations.get(a, False)
            info[a] = {**info[a], "TimeLimit.truncated": trunc[a]}
        if ended:
            self.agents = []
        return obs, rew, term, trunc, info


class NumericInfos(BaseParallelWrapper):
    """The swarm with ``infos[agent]["outcome"]`` as an index into
    :data:`uanet_swarm.core.OUTCOMES`: TorchRL's ``PettingZooWrapper`` turns every info
    entry into a tensor of a spec fixed at construction, and a string has none."""

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict, dict]:
        observations, infos = self.env.reset(seed=seed, options=options)
        return observations, _numeric(infos)

    def step(self, actions: dict[str, int | None]) -> tuple[dict, dict, dict, dict, dict]:
        *out, infos = self.env.step(actions)
        return (*out, _numeric(infos))


def _numeric(infos: dict) -> dict:
    return {a: {**info, "outcome": OUTCOMES.index(info["outcome"])} for a, info in infos.items()}
