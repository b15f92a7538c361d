"""``uanet-swarm plot loss | reward | value-map``: the paper's Figs. 6, 7 and 3."""

from __future__ import annotations

import argparse
from pathlib import Path

from uanet_swarm.config import SPLITS

#: The shipped DVIN's training log, in the clone's docs/ (not in an installed wheel).
SHIPPED_LOG = Path(__file__).resolve().parents[2] / "docs" / "results" / "dvin_default_log.csv"


def register(subparsers: argparse._SubParsersAction) -> None:
    for name, column, eval_column, fig in (("loss", "loss", None, "Fig. 6"),
                                           ("reward", "mean_reward", "eval_mean_reward",
                                            "Fig. 7")):
        p = subparsers.add_parser(name, help=f"{fig}: DVIN training {name} per epoch",
                                  description=f"{fig}: {column} per epoch from a run's log.csv.")
        p.add_argument("--log", default="runs/dvin/log.csv", help="training log.csv")
        p.add_argument("--out", default=f"figures/fig{fig[-1]}_{name}.png", help="PNG path")
        p.set_defaults(func=_plot_curve, column=column, eval_column=eval_column, fig=fig)

    p = subparsers.add_parser("value-map", help="Fig. 3: DVIN value map of an episode",
                              description="Fig. 3: the value map V as the shipped (or "
                                          "given) DVIN sees it at a step of the episode "
                                          "(--step; the start, step 0, unless given) as a "
                                          "heat map, with the nodes at that step and the "
                                          "agent's path.")
    p.add_argument("--weights", default=None, help="DVIN weights (default: shipped)")
    p.add_argument("--time-expanded", action="store_true",
                   help="the time-expanded dvin-te planner instead (V_1: the value of each "
                        "cell one step ahead)")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--split", default="test", choices=SPLITS)
    p.add_argument("--step", type=int, default=0,
                   help="show V as seen at this step (0: the start; in an episode that "
                        "ends sooner, its last step)")
    p.add_argument("--out", default="figures/fig3_value_map.png", help="PNG path")
    p.set_defaults(func=_plot_value_map)


def _plot_curve(args: argparse.Namespace) -> int:
    from policies.figures import plot_training_curve
    from policies.train import read_log

    try:
        rows = read_log(args.log)
    except FileNotFoundError as err:
        shipped = SHIPPED_LOG if SHIPPED_LOG.exists() else \
            "docs/results/dvin_default_log.csv of a clone"
        raise FileNotFoundError(f"{err}: train first (uanet-swarm train --out runs/dvin) "
                                f"or plot the shipped model's run: --log {shipped}") from None
    ylabel = "average loss (Eq. 10)" if args.column == "loss" else "average episode reward"
    out = plot_training_curve(rows, args.column, ylabel,
                              f"{args.fig}: DVIN training {args.plot}", args.out,
                              eval_column=args.eval_column)
    print(f"wrote {out}")
    return 0


def _plot_value_map(args: argparse.Namespace) -> int:
    import numpy as np

    from policies.dvin import DVINPolicy, TimeExpandedDVINPolicy, observe_for
    from policies.figures import figure_path, plot_value_map
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.scenario import check_seed
    from uanet_swarm.world import World

    check_seed(args.seed, "--seed")
    if not 0 <= args.step <= EnvConfig().max_steps:
        raise ValueError(f"--step must be in 0..{EnvConfig().max_steps} (the episode's steps), "
                         f"got {args.step}")
    if args.time_expanded and args.weights:
        raise ValueError("--time-expanded plays the dvin-te prior; it takes no --weights")
    figure_path(args.out)  # before the episode is played
    policy = TimeExpandedDVINPolicy() if args.time_expanded else DVINPolicy(args.weights)
    world = World.from_seeds(EnvConfig(split=args.split), [args.seed])
    snapshot = None
    while True:
        if world.t == args.step or (snapshot is None and world.done.all()):
            obs = observe_for(world, policy.config)[0, :1]
            left = np.array([world.config.max_steps - world.t])
            snapshot = (policy.value_maps(obs, world.config.threshold, left)[0],
                        world.trajectories[0, world.t].copy())
        if world.done.all():
            break
        world.step(policy.act_world(world))
    assert snapshot is not None  # taken at args.step or, at the latest, at the end
    value, nodes = snapshot
    path = world.agent_path[0, :world.t + 1, 0]
    step = min(args.step, world.t)
    what = "dvin-te: V_1" if args.time_expanded else "V"
    title = (f"Fig. 3: {what} at step {step}, {args.split} seed {args.seed}: "
             f"{world.outcome()[0]} in {world.t} steps, FNC {world.fnc[0]:.2f}")
    label = "value V_1 (one step ahead)" if args.time_expanded else "state value V"
    out = plot_value_map(value, world.obstacles[0], nodes, path, args.out, title,
                         value_label=label, step=step)
    print(f"wrote {out} ({world.outcome()[0]}, {world.t} steps)")
    return 0
