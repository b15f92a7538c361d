"""Thin adapters that turn other people's policies into a :class:`~policies.base.Policy`.

- :class:`AgentwisePolicy`: a callable ``f(observation, info) -> action`` for one agent,
  applied to every live agent (``FunctionPolicy`` wraps callables over all agents).
- :class:`SB3Policy`: a Stable-Baselines3 model, batched over the live agents, with invalid
  moves masked out (``action_mask``) at decision time.
- :class:`TorchRLPolicy`: a TorchRL policy module that reads the TensorDict layout of
  ``torchrl.envs.PettingZooWrapper`` (one group, dead agents masked).
- :func:`as_policy`: any of the above (or a ``Policy``) from the object itself.

The libraries are imported only when an adapter is used, so ``policies`` works without
the ``marl`` extra.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from policies.base import (
    Actions,
    FunctionPolicy,
    Infos,
    Observations,
    Policy,
    check_callable,
    check_name,
    n_positional_args,
)
from uanet_swarm.core import as_bool

#: The entries of the swarm's Dict observation (``UanetParallelEnv``).
OBS_KEYS = ("observation", "action_mask")


class AgentwisePolicy(Policy):
    """Apply ``fn(observation, info) -> action`` (or ``fn(observation)``) to each live agent."""

    def __init__(self, fn: Callable[..., Any], name: str | None = None):
        check_callable(fn, "AgentwisePolicy")
        if name is not None:
            check_name(name)
        self.fn = fn
        self.name = name or str(getattr(fn, "__name__", "agentwise"))
        self._with_info = n_positional_args(fn) >= 2

    def act(self, observations: Observations, infos: Infos) -> Actions:
        actions = {}
        for agent, obs in observations.items():
            try:
                actions[agent] = (self.fn(obs, infos.get(agent, {})) if self._with_info
                                  else self.fn(obs))
            except Exception as err:  # say which agent's decision failed
                raise RuntimeError(f"for agent {agent!r}: {type(err).__name__}: {err}") from err
        return actions


class SB3Policy(Policy):
    """A Stable-Baselines3 model as a planner: one batched forward pass over the live agents.

    Args:
        model: a trained ``BaseAlgorithm`` (PPO, A2C, DQN, or sb3-contrib's MaskablePPO).
        obs_key: the observation entry the model was trained on (``"observation"``, the
            (C, G, G) map, as in ``examples/train_sb3_ppo.py``); ``None`` if it was trained on
            the whole Dict (``MultiInputPolicy``). By default (``"auto"``) ``None`` when
            ``model.observation_space`` is a Dict, else ``"observation"``.
        deterministic: the most probable action (True) or a sample: from the policy's
            distribution (PPO, A2C), or for a value-based model (DQN) epsilon-greedy at
            its ``exploration_rate``; with ``use_mask`` over the allowed moves and with
            one coin per agent (SB3's own ``predict``, used when ``use_mask=False``,
            flips one coin for the whole batch and samples every move). Draws come from
            torch's and numpy's global generators and the model's action space, which
            ``compare``, ``record`` and ``demo`` seed per episode
            (``policies.base.seed_global_rngs``, then :meth:`reset`).
        use_mask: drop moves that ``action_mask`` forbids (off the map, onto an obstacle)
            before choosing. A model trained without masks then never crashes by a blunder.

    Raises ``ValueError`` for an empty or non-str name, non-bool flags, or an ``obs_key``
    the env does not give (or, for a Dict ``model.observation_space``, not in it).
    """

    def __init__(self, model: Any, name: str = "sb3", obs_key: str | None = "auto",
                 deterministic: bool = True, use_mask: bool = True):
        check_name(name)
        deterministic = as_bool("deterministic", deterministic)
        use_mask = as_bool("use_mask", use_mask)
        obs_key = _check_obs_key(getattr(model, "observation_space", None), obs_key)
        self.model = model
        self.name = name
        self.obs_key = obs_key
        self.deterministic = deterministic
        self.use_mask = use_mask

    @classmethod
    def load(cls, path: str | Path, algorithm: str = "PPO", **options: Any) -> SB3Policy:
        """Load a saved model (``model.save(path)``); ``algorithm`` names its SB3 class.

        SB3's ``.zip`` holds cloudpickled objects, so loading one can run code from the
        file: load only models you trust. (This project's own weights are safetensors.)
        """
        import stable_baselines3
        from stable_baselines3.common.base_class import BaseAlgorithm

        modules = [stable_baselines3]
        try:
            import sb3_contrib

            modules.append(sb3_contrib)
        except ImportError:
            pass
        known = {name: obj for module in modules for name in dir(module)
                 if isinstance(obj := getattr(module, name), type)
                 and issubclass(obj, BaseAlgorithm)}
        if algorithm not in known:
            raise ValueError(f"unknown SB3 algorithm {algorithm!r}; known: {sorted(known)}")
        file = Path(path)
        if not file.is_file() and not file.with_name(file.name + ".zip").is_file():
            raise FileNotFoundError(f"no SB3 model at {str(path)!r}")
        return cls(known[algorithm].load(str(path), device="cpu"), **options)

    def reset(self, env: Any) -> None:
        """Seeds the model's action space from numpy's global RNG (which ``compare``,
        ``record`` and ``demo`` seed per episode): SB3's ``predict`` explores with
        ``action_space.sample()`` (DQN unmasked), which has its own generator."""
        space: Any = getattr(self.model, "action_space", None)
        if not self.deterministic and hasattr(space, "seed"):
            space.seed(int(np.random.randint(2**31)))  # noqa: NPY002 - the seeded global

    def act(self, observations: Observations, infos: Infos) -> Actions:
        agents = list(observations)
        if not agents:
            return {}
        obs: dict[str, np.ndarray] | np.ndarray
        if self.obs_key is None:
            obs = {key: np.stack([observations[a][key] for a in agents])
                   for key in observations[agents[0]]}
        else:
            obs = np.stack([observations[a][self.obs_key] for a in agents])
        mask = np.stack([observations[a]["action_mask"] for a in agents]).astype(bool)
        return dict(zip(agents, (int(x) for x in self._choose(obs, mask))))

    def _choose(self, obs: Any, mask: np.ndarray) -> np.ndarray:
        model = self.model
        if not self.use_mask:
            return model.predict(obs, deterministic=self.deterministic)[0]
        if "action_masks" in inspect.signature(model.predict).parameters:  # MaskablePPO
            return model.predict(obs, deterministic=self.deterministic, action_masks=mask)[0]
        import torch

        policy = model.policy
        policy.set_training_mode(False)
        with torch.no_grad():
            obs_t, _ = policy.obs_to_tensor(obs)
            if hasattr(policy, "get_distribution"):  # actor-critic: PPO, A2C
                scores = policy.get_distribution(obs_t).distribution.logits
            else:  # value-based: DQN's Q-values
                scores = policy.q_net(obs_t)
            scores = scores.masked_fill(~torch.as_tensor(mask, device=scores.device),
                                        -torch.inf)
            if self.deterministic:
                return scores.argmax(dim=-1).cpu().numpy()
            if not hasattr(policy, "get_distribution"):  # DQN: epsilon-greedy at its
                allowed = torch.isfinite(scores)  # exploration_rate, over the allowed moves
                allowed[~allowed.any(dim=-1), 0] = True  # boxed in: stay
                explore = torch.rand(len(scores), device=scores.device) < float(
                    model.exploration_rate)
                anywhere = torch.multinomial(allowed.to(torch.float32), 1)[:, 0]
                return torch.where(explore, anywhere, scores.argmax(dim=-1)).cpu().numpy()
            return torch.distributions.Categorical(logits=scores).sample().cpu().numpy()


def _check_obs_key(space: Any, obs_key: Any) -> str | None:
    """``obs_key`` resolved (``"auto"``) and checked against what the env's observations
    hold and, for a Dict ``space``, what the model was trained on."""
    from gymnasium import spaces

    whole = isinstance(space, spaces.Dict)
    if obs_key == "auto":
        return None if whole else "observation"
    known = [k for k in OBS_KEYS if k in space.spaces] if whole else list(OBS_KEYS)
    if obs_key is None:
        if space is not None and not whole:
            raise ValueError(f"obs_key=None feeds the model the whole Dict observation, but "
                             f"its observation_space is {space}; use one of {known}")
        return None
    if not isinstance(obs_key, str) or obs_key not in known:
        whose = "the model's Dict observation_space and " if whole else ""
        raise ValueError(f"obs_key must be 'auto', None (the whole Dict) or an entry of "
                         f"{whose}the env's observations, {known}, got {obs_key!r}")
    return obs_key


class TorchRLPolicy(Policy):
    """A TorchRL policy module (``TensorDictModule``, ``ProbabilisticActor``...) as a planner.

    The module sees what ``PettingZooWrapper(env, use_mask=True)`` gives it: a TensorDict
    with ``(group, "observation", "observation")`` float ``(k, C, G, G)``,
    ``(group, "action_mask")`` bool ``(k, 9)`` and ``(group, "mask")`` bool ``(k,)`` (False
    for crashed agents, whose observation is zeros and whose action mask is all True), and
    must write ``(group, "action")``: indices ``(k,)`` or one-hot ``(k, 9)``. ``k`` is the
    number of ``possible_agents``, so modules that mix agents (``MultiAgentMLP``) work.

    Args:
        module: the policy module; called under ``torch.no_grad()``.
        group: the agent group's name (``PettingZooWrapper`` calls ``uav_0 ...`` ``"uav"``).
        agents: the group's agents in order; by default the env's ``possible_agents`` (read
            at every ``reset(env)``); given ones are kept, and must be the env's agents.
        exploration: a TorchRL ``ExplorationType`` name (any case), ``"deterministic"``
            (mode) or ``"random"``, or an ``ExplorationType``.

    Raises ``ValueError`` for an empty or non-str name or group, ``agents`` that are not a
    sequence of distinct str, or an unknown exploration type.
    """

    def __init__(self, module: Any, name: str = "torchrl", group: str = "uav",
                 agents: Sequence[str] | None = None, exploration: str = "deterministic"):
        from torchrl.envs.utils import ExplorationType

        check_name(name)
        check_name(group, "group")
        groups = _key_groups(getattr(module, "in_keys", None))
        if groups and group not in groups:
            raise ValueError(f"group {group!r} is not what the module reads: its in_keys "
                             f"are under {sorted(groups)} (PettingZooWrapper calls the "
                             f"env's agents 'uav')")
        if agents is not None:
            if (isinstance(agents, str) or not isinstance(agents, Sequence) or not agents
                    or not all(isinstance(a, str) for a in agents)
                    or len(set(agents)) < len(agents)):
                raise ValueError(f"agents must be a non-empty sequence of distinct agent "
                                 f"names (str), got {agents!r}")
            agents = list(agents)
        if isinstance(exploration, ExplorationType):
            exploration = exploration.name
        known = [m.lower() for m in ExplorationType.__members__]
        if not isinstance(exploration, str) or exploration.lower() not in known:
            raise ValueError(f"exploration must be one of TorchRL's exploration types "
                             f"{known}, got {exploration!r}")
        self.module = module
        self.name = name
        self.group = group
        self._given_agents = agents is not None
        self.agents = agents
        self.exploration = exploration.lower()

    def reset(self, env: Any) -> None:
        if not self._given_agents:
            self.agents = list(env.possible_agents)
            return
        unknown = [a for a in self.agents or () if a not in env.possible_agents]
        if unknown:
            raise ValueError(f"{self.name}: agents {unknown} are not the env's; agents are "
                             f"{list(env.possible_agents)}")

    def act(self, observations: Observations, infos: Infos) -> Actions:
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        if self.agents is None:
            raise RuntimeError(f"{self.name}: call reset(env) first, or pass agents=")
        live = [a for a in self.agents if a in observations]
        if not live:
            return {}
        first = observations[live[0]]
        k = len(self.agents)
        obs = np.zeros((k, *first["observation"].shape), np.float32)
        action_mask = np.ones((k, *first["action_mask"].shape), bool)
        alive = np.zeros(k, bool)
        for i, agent in enumerate(self.agents):
            if agent in observations:
                obs[i] = observations[agent]["observation"]
                action_mask[i] = observations[agent]["action_mask"]
                alive[i] = True
        td = TensorDict({self.group: TensorDict({
            "observation": {"observation": torch.from_numpy(obs)},
            "action_mask": torch.from_numpy(action_mask),
            "mask": torch.from_numpy(alive),
        }, batch_size=[k])}, batch_size=[])
        kind = getattr(ExplorationType, self.exploration.upper())
        with torch.no_grad(), set_exploration_type(kind):
            action = self.module(td).get((self.group, "action"))
        if action.ndim == 2:  # one-hot
            action = action.argmax(dim=-1)
        return {a: int(action[self.agents.index(a)]) for a in live}


def _key_groups(in_keys: Any) -> set[str]:
    """The first parts of a module's nested ``in_keys`` (``("uav", "observation", ...)``),
    or an empty set where any key is not nested (then nothing is checked)."""
    try:
        keys = list(in_keys or ())
    except TypeError:
        return set()
    if not keys or not all(isinstance(k, tuple) and len(k) > 1 for k in keys):
        return set()
    return {str(k[0]) for k in keys}


def as_policy(obj: Any, name: str | None = None) -> Policy:
    """A :class:`Policy` from a Policy, an SB3 model, a TorchRL module, or a callable.

    ``name`` (a non-empty str) names the new policy; a Policy keeps its own.
    """
    if name is not None:
        check_name(name)
    if isinstance(obj, Policy):
        return obj
    kind = {c.__module__.split(".")[0] for c in type(obj).__mro__}
    if "stable_baselines3" in kind or "sb3_contrib" in kind:
        return SB3Policy(obj, name=name or "sb3")
    if "tensordict" in kind or "torchrl" in kind:
        return TorchRLPolicy(obj, name=name or "torchrl")
    if callable(obj):
        return FunctionPolicy(obj, name=name)
    raise TypeError(f"cannot make a policy from {type(obj).__name__}: expected a Policy, an "
                    f"SB3 model, a TorchRL module or a callable")
