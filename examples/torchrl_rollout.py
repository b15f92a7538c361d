"""Roll out a TorchRL policy on the swarm through ``torchrl.envs.PettingZooWrapper``.

    UanetParallelEnv -> NumericInfos -> PettingZooWrapper(use_mask=True, done_on_any=False)

What the wrapper needs told:

- ``use_mask=True``: crashed agents leave ``env.agents``; the wrapper keeps their slot and
  reports ``("uav", "mask")`` False for them;
- ``done_on_any=False``: for a ParallelEnv the default ends the episode when *any* agent
  is done, i.e. at the first crash; here an episode ends when every agent is done;
- grouping: agents ``uav_0 ...`` form one group ``"uav"`` (the wrapper's default), so each
  entry is stacked over agents: ``("uav", "observation", "observation")`` is ``(k, C, G, G)``;
  the Dict's ``action_mask`` becomes ``("uav", "action_mask")`` bool ``(k, 9)``;
- fixed, numeric info keys: the wrapper turns every info entry into a tensor whose spec it
  fixes at construction. :class:`uanet_swarm.wrappers.NumericInfos` replaces the
  ``outcome`` string by its index in :data:`uanet_swarm.core.OUTCOMES`; the other infos
  (``fnc``, ``nc``, ``step`` ...) are numbers already and are present at every step.

The policy is a shared-parameter ``MultiAgentMLP`` with a ``MaskedCategorical`` head, so it
never picks a masked move. Run ``python examples/torchrl_rollout.py --steps 50``.
"""

from __future__ import annotations

import argparse
from typing import Any

import uanet_swarm
from uanet_swarm.wrappers import NumericInfos

GROUP = "uav"


def make_env(seed: int = 0, **config: Any) -> Any:
    """The swarm as a TorchRL env (``torchrl.envs.PettingZooWrapper``)."""
    from torchrl.envs import PettingZooWrapper

    return PettingZooWrapper(NumericInfos(uanet_swarm.parallel_env(**config)), use_mask=True,
                             done_on_any=False, categorical_actions=True, seed=seed)


def make_actor(env: Any, hidden: int = 64) -> Any:
    """A masked categorical policy over the group ``"uav"``, one network shared by all agents."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torch import nn
    from torchrl.modules import MaskedCategorical, MultiAgentMLP, ProbabilisticActor

    obs_shape = env.observation_spec[GROUP, "observation", "observation"].shape  # (k, C, G, G)
    n_agents, n_inputs = obs_shape[0], obs_shape[1:].numel()
    n_actions = env.full_action_spec[GROUP, "action"].space.n
    flatten = TensorDictModule(nn.Flatten(start_dim=-3), in_keys=[(GROUP, "observation",
                               "observation")], out_keys=[(GROUP, "flat_observation")])
    net = TensorDictModule(
        MultiAgentMLP(n_agent_inputs=n_inputs, n_agent_outputs=n_actions, n_agents=n_agents,
                      centralized=False, share_params=True, depth=2, num_cells=hidden),
        in_keys=[(GROUP, "flat_observation")], out_keys=[(GROUP, "logits")])
    return ProbabilisticActor(
        TensorDictSequential(flatten, net),
        in_keys={"logits": (GROUP, "logits"), "mask": (GROUP, "action_mask")},
        out_keys=[(GROUP, "action")], distribution_class=MaskedCategorical,
        spec=env.full_action_spec[GROUP, "action"])


def rollout(steps: int = 50, seed: int = 0, **config: Any) -> tuple[Any, Any]:
    """``steps`` steps of the (untrained) actor, resetting between episodes."""
    import torch

    torch.manual_seed(seed)
    env = make_env(seed=seed, **config)
    actor = make_actor(env)
    with torch.no_grad():
        data = env.rollout(steps, policy=actor, break_when_any_done=False)
    env.close()
    return data, actor


def main(argv: list[str] | None = None) -> Any:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--n-nodes", type=int, default=16)
    parser.add_argument("--grid-size", type=int, default=16)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.seed < 0:
        parser.error(f"--steps must be >= 1 and --seed >= 0, got --steps {args.steps} "
                     f"--seed {args.seed}")
    try:  # the env's own checks, as a usage error
        uanet_swarm.EnvConfig.from_kwargs(n_agents=args.n_agents, n_nodes=args.n_nodes,
                                          grid_size=args.grid_size)
    except ValueError as err:
        parser.error(str(err))
    data, _ = rollout(args.steps, args.seed, n_agents=args.n_agents, n_nodes=args.n_nodes,
                      grid_size=args.grid_size)
    print(data)
    episodes = int(data["next", "done"].sum())
    print(f"{args.steps} steps, {episodes} episodes ended, mean reward per agent-step "
          f"{data['next', GROUP, 'reward'][data[GROUP, 'mask']].mean().item():.3f}")
    return data


if __name__ == "__main__":
    main()
