"""Fine-tune ``dvin-te`` on rollout-evaluated action values (docs/dvin.md, experiment).

    python benchmarks/rollout_targets.py [--lr 1e-5] [--epochs 4] [--episodes 256]
                                         [--absolute] [--train-vi] [--threads 1]

Approximate policy iteration, the low-variance version of the paper's Monte-Carlo
returns: at one random step ``t`` per batch of training episodes (reached by the
policy's epsilon-greedy training branch), each of the 9 actions is played and then the current
run-time policy to the episode's end, in copies of the same episode (the replay's future,
training only), giving ``Q^pi(s_t, a)`` for all 9 actions with common random numbers. The
model's ``Q(s_t, .)`` is regressed on it, by default centred over the legal actions (only
the ranking of the moves is fitted, not the luck of the episode); the VI kernels stay the
grid's moves unless ``--train-vi``. Prints held-out success (test seeds 100000-100199,
as ``uanet-swarm train`` logs) of the prior and after every epoch.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from policies.dvin import (
    N_ACTIONS,
    DVINPolicy,
    agent_cells,
    model_input,
    observe_for,
    time_expanded_prior,
)
from policies.train import EVAL_SEED_OFFSET, evaluate, explore
from uanet_swarm.config import EnvConfig
from uanet_swarm.world import World


@torch.no_grad()
def rollout_targets(policy: DVINPolicy, cfg: EnvConfig, seeds: np.ndarray, epsilon: float,
                    gamma: float, rng: np.random.Generator
                    ) -> tuple[torch.Tensor, ...] | None:
    """Model inputs, cells, steps left, legal moves and ``Q^pi(s_t, a)`` ``(N, 9)`` at one
    random step ``t`` of the episodes ``seeds`` (those still running then)."""
    model = policy.model
    t_s = int(rng.integers(0, cfg.max_steps))
    world = World.from_seeds(cfg, seeds)
    prefix = []
    every = np.ones((world.batch_size, 1), bool)  # finished worlds too: the rng stream
    while world.t < t_s and not world.done.all():
        actions = explore(model, world, epsilon, rng, acting=every).actions[:, 0]
        prefix.append(actions)
        world.step(actions[:, None])
    live = np.flatnonzero(~world.done)
    if live.size == 0:
        return None
    obs = observe_for(world, model.config)[live, 0]
    legal = torch.as_tensor(world.action_mask()[live, 0] > 0)
    # every running episode 9 times, replayed to step t, then action a, then the policy
    copies = World.from_seeds(cfg, np.repeat(np.asarray(seeds)[live], N_ACTIONS))
    for actions in prefix:
        copies.step(np.repeat(actions[live], N_ACTIONS)[:, None])
    rewards, _, _ = copies.step(np.tile(np.arange(N_ACTIONS), live.size)[:, None])
    returns, discount = rewards[:, 0].astype(np.float64), 1.0
    while not copies.done.all():
        discount *= gamma
        rewards, _, _ = copies.step(policy.act_world(copies))
        returns += discount * rewards[:, 0]
    return (model_input(obs, model.config, cfg.threshold), agent_cells(obs),
            torch.full((live.size,), cfg.max_steps - world.t), legal,
            torch.as_tensor(returns.reshape(live.size, N_ACTIONS), dtype=torch.float32))


def loss_of(q: torch.Tensor, target: torch.Tensor, legal: torch.Tensor,
            centred: bool) -> torch.Tensor:
    """Squared error over the actions; centred: of ``Q - mean over legal actions``."""
    if not centred:
        return ((target - q) ** 2).sum()
    w = legal.float()
    def centre(v: torch.Tensor) -> torch.Tensor:
        return v - (v * w).sum(1, keepdim=True) / w.sum(1, keepdim=True)
    return ((centre(target) - centre(q)) ** 2 * w).sum()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lr", type=float, default=1e-5)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=256, help="training episodes per epoch")
    parser.add_argument("--batch", type=int, default=16, help="episodes per Adam step")
    parser.add_argument("--absolute", action="store_true",
                        help="regress the values themselves, not centred over the moves")
    parser.add_argument("--train-vi", action="store_true", help="train the VI kernels too")
    parser.add_argument("--epsilon", type=float, default=0.2)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    policy = DVINPolicy(model=time_expanded_prior(), threads=None)
    model = policy.model
    model.vi.weight.requires_grad_(args.train_vi)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad],
                                 lr=args.lr)
    cfg = EnvConfig(split="train", **model.config.env_settings())
    held_out = EnvConfig(split="test", **model.config.env_settings())
    val = range(EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + args.eval_episodes)
    print(f"prior: held-out success {100 * evaluate(policy, held_out, val).success_rate:.1f} %",
          flush=True)
    for epoch in range(args.epochs):
        rng = np.random.default_rng([args.seed, epoch])
        start, losses = time.perf_counter(), []
        for first in range(0, args.episodes, args.batch):
            seeds = np.arange(first, first + args.batch) + epoch * args.episodes
            data = rollout_targets(policy, cfg, seeds, args.epsilon, args.gamma, rng)
            if data is None:
                continue
            x, cells, left, legal, target = data
            loss = loss_of(model.q_values(x, cells, left), target, legal,
                           not args.absolute) / args.batch
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            losses.append(loss.item())
        model.eval()
        rate = evaluate(policy, held_out, val).success_rate
        print(f"epoch {epoch + 1}: loss {np.mean(losses):.4f}, held-out success "
              f"{100 * rate:.1f} % ({time.perf_counter() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
