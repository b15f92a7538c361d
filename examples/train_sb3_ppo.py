"""Train PPO (Stable-Baselines3) on the swarm through SuperSuit, then play it as a planner.

The PettingZoo SB3 tutorial's recipe, on the unmodified ParallelEnv:

    UanetParallelEnv -> SB3View (Box obs, black death) -> pettingzoo_env_to_vec_env_v1
                     -> concat_vec_envs_v1(base_class="stable_baselines3") -> PPO("MlpPolicy")

Every agent becomes one slot of the vector env and all agents share one network
(parameter sharing). Two things SB3 cannot take as the env gives them, fixed by
:class:`uanet_swarm.wrappers.SB3View`:

- the observation is a Dict (map + action mask); SB3's ``MlpPolicy`` wants a Box, so the
  view keeps the ``(C, G, G)`` map. The mask is applied at play time by
  :class:`policies.adapters.SB3Policy` (for masks during training, use sb3-contrib's
  MaskablePPO with the whole Dict and ``MultiInputPolicy``);
- crashed agents leave ``env.agents``, but a vector env has a fixed number of slots. The
  view keeps a crashed agent's slot with zero observations and zero reward until the
  episode ends (SuperSuit's ``black_death_v3`` does the same but, in 3.11.0, never ends
  the episode: it ANDs terminations with truncations; fixed upstream after 3.11.0).

Run ``python examples/train_sb3_ppo.py --steps 20000``, then compare it with the
baselines through a two-line module (see docs/byop.md)::

    # my_ppo.py
    from policies.adapters import SB3Policy
    policy = SB3Policy.load("runs/ppo_uanet.zip", name="ppo")

    uanet-swarm compare --planners my_ppo:policy,greedy ...
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import uanet_swarm
from uanet_swarm.wrappers import SB3View


@dataclass
class Args:
    steps: int = 20_000
    """PPO environment steps in total (over all agents and copies)."""
    n_agents: int = 2
    """Learning UAVs; each is one slot of the vector env."""
    n_nodes: int = 16
    grid_size: int = 16
    comm_range: float = 4.0
    max_steps: int = 16
    copies: int = 2
    """Copies of the env side by side (``concat_vec_envs_v1``)."""
    n_steps: int = 256
    """PPO rollout length per slot."""
    seed: int = 0
    out: str = "runs/ppo_uanet.zip"
    """Where the trained model is saved (``SB3Policy.load`` reads it)."""

    def env_config(self) -> dict[str, Any]:
        return {"n_agents": self.n_agents, "n_nodes": self.n_nodes, "grid_size": self.grid_size,
                "comm_range": self.comm_range, "max_steps": self.max_steps}


def make_vec_env(args: Args) -> Any:
    """The SuperSuit vector env SB3 trains on, seeded: copy ``i`` plays seeds from ``seed + i``."""
    import supersuit as ss

    env = SB3View(uanet_swarm.parallel_env(**args.env_config()))
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, args.copies, num_cpus=0, base_class="stable_baselines3")
    # SB3 resets without a seed; seed the copies here (cloned unseeded, they'd draw entropy).
    venv.venv.reset(seed=args.seed)
    return venv


def train(args: Args) -> Any:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(1)  # a net this small runs faster on one thread than on a busy pool
    set_random_seed(args.seed)
    venv = make_vec_env(args)
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=128, n_epochs=4,
                learning_rate=3e-4, gamma=0.95, verbose=0, device="cpu")
    model.learn(total_timesteps=args.steps)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)
    venv.close()
    return model


def evaluate(model: Any, args: Args, episodes: int = 10) -> float:
    """Share of held-out episodes (test split, seeds ``0 .. episodes - 1``, as
    ``uanet-swarm compare``) in which the swarm reaches full connectivity."""
    from policies.adapters import SB3Policy
    from policies.base import decide

    policy = SB3Policy(model, name="ppo")
    env = uanet_swarm.parallel_env(**args.env_config(), split="test")
    wins = 0
    for seed in range(episodes):
        observations, infos = env.reset(seed=seed)
        policy.reset(env)
        while env.agents:
            actions = decide(policy, env, observations, infos)
            observations, _, _, _, infos = env.step(actions)
        wins += any(info["outcome"] == "success" for info in infos.values())
    return wins / episodes


def main(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default),
                            default=f.default)
    args = Args(**vars(parser.parse_args(argv)))
    bad = [f"--{name.replace('_', '-')} {getattr(args, name)}"
           for name in ("steps", "copies", "n_steps") if getattr(args, name) < 1]
    bad += [f"--seed {args.seed}"] if args.seed < 0 else []
    if bad:
        parser.error(f"--steps, --copies and --n-steps must be >= 1 and --seed >= 0, got "
                     f"{', '.join(bad)}")
    try:  # the env's own checks, as a usage error
        uanet_swarm.EnvConfig.from_kwargs(**args.env_config())
    except ValueError as err:
        parser.error(str(err))
    model = train(args)
    rate = evaluate(model, args)
    print(f"saved {args.out}; success rate on 10 held-out test episodes: {rate:.0%}")
    return args


if __name__ == "__main__":
    main()
