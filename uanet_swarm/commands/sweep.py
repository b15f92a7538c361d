"""``uanet-swarm sweep``: DVIN success rate against FNC threshold and communication range
(the paper's Fig. 8), on held-out test episodes, as CSV and PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

from uanet_swarm.commands._common import (
    add_env_option,
    parse_env_overrides,
    solved_note,
    solved_starts,
)


def _floats(text: str) -> list[float]:
    """Comma-separated numbers, each once (``0.8,,1`` or ``6,6`` is a typo, not a grid)."""
    items = [x.strip() for x in text.split(",")]
    if items == [""]:
        raise argparse.ArgumentTypeError("expected at least one number")
    if "" in items:
        raise argparse.ArgumentTypeError(f"an empty item in {text!r}: expected "
                                         "comma-separated numbers, e.g. 0.8,0.9,1")
    try:
        values = [float(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}") from None
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"{', '.join(map(str, twice))} given twice in "
                                         f"{text!r}")
    return values


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep", help="Fig. 8: DVIN success rate vs threshold and communication range",
        description="Evaluate the DVIN (run-time policy) on the same held-out test episodes "
                    "for every threshold x communication range; write a CSV and Fig. 8. "
                    "The defaults play 25 settings x 200 episodes (docs/dvin.md's 12 x 100 "
                    "took 0.7-4 min on a 2-core CPU).")
    p.add_argument("--weights", default=None, help="DVIN weights (default: shipped)")
    p.add_argument("--thresholds", type=_floats, default=_floats("0.6,0.7,0.8,0.9,1.0"),
                   help="comma-separated FNC thresholds (default: 0.6,0.7,0.8,0.9,1.0)")
    p.add_argument("--comm-ranges", type=_floats, default=_floats("4,5,6,7,8"),
                   help="comma-separated communication ranges in cells (default: 4,5,6,7,8)")
    p.add_argument("--episodes", type=int, default=200, help="test episodes per setting")
    p.add_argument("--first-seed", type=int, default=0,
                   help="seed of the first test episode; every setting plays the same ones")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    add_env_option(p)  # the scenario's other settings (not the swept ones, not the split)
    p.add_argument("--csv", default="figures/fig8_sweep.csv",
                   help="CSV of every setting's success rate")
    p.add_argument("--out", default="figures/fig8_sweep.png", help="PNG path")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import csv

    import torch

    from policies.dvin import DVINPolicy
    from policies.figures import figure_path, plot_sweep
    from policies.train import evaluate
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.paths import atomic_write, writable_path
    from uanet_swarm.scenario import check_seed

    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    check_seed(args.first_seed, "--first-seed")
    env = parse_env_overrides(args.env)
    swept = sorted(set(env) & {"comm_range", "threshold", "split"})
    if swept:
        raise ValueError(f"--env {swept[0]}: sweep sets it (--comm-ranges, --thresholds; "
                         "the test split), not --env")
    for comm in args.comm_ranges:  # every setting and output checked before any work
        for threshold in args.thresholds:
            EnvConfig.from_kwargs(**env, split="test", comm_range=comm, threshold=threshold)
    torch.set_num_threads(args.threads)
    policy = DVINPolicy(args.weights, threads=None)  # refused weights leave no folder
    if Path(args.csv).resolve() == Path(args.out).resolve():
        raise ValueError(f"--csv {args.csv!r} is the figure's path (--out {args.out!r}): the "
                         "figure would replace the results")
    figure_path(args.out)  # its suffix before any folder is made
    path = writable_path(args.csv)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    results = []
    for comm in args.comm_ranges:
        for threshold in args.thresholds:
            config = EnvConfig.from_kwargs(**env, split="test", comm_range=comm,
                                           threshold=threshold)
            with solved_starts() as solved:
                ev = evaluate(policy, config, seeds)
            results.append({"comm_range": comm, "threshold": threshold,
                            "success_rate": ev.success_rate, "mean_steps": ev.mean_steps,
                            "episodes": args.episodes})
            note = solved_note(solved, args.episodes)
            print(f"comm_range={comm:g} threshold={threshold:g} "
                  f"success={100 * ev.success_rate:.1f}% steps={ev.mean_steps:.1f}"
                  f"{f' ({note})' if note else ''}")
    with atomic_write(path) as tmp, tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(results[0]))
        writer.writeheader()
        writer.writerows(results)
    print(f"wrote {path} and {plot_sweep(results, args.out)}")
    return 0
