"""``uanet-swarm compare``: every planner on the same episodes, as the paper's Table 1."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uanet_swarm.commands._common import (
    add_env_option,
    parse_env_overrides,
    solved_note,
    solved_starts,
    split_of,
)
from uanet_swarm.config import SPLITS

DEFAULT_PLANNERS = "exhaustive,nsga2,fnc-bfs,greedy,random"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "compare", help="run planners on the same episodes and print Table 1 "
                        "(success rate, time per episode and decision, steps, FNC)",
        description="The paper's Table 1 for any planners: each plays the same held-out "
                    "episodes (episode i is reset(seed=--seed + i) of the test split), "
                    "and the table gives its success rate, time per episode and per "
                    "decision, steps and FNC; --versus adds paired (McNemar) tests "
                    "against one planner, --json every episode. Planners that know the "
                    "future (exhaustive, nsga2) are marked *.")
    parser.add_argument("--planners", default=DEFAULT_PLANNERS,
                        help="comma-separated registry names (exhaustive, nsga2, fnc-bfs, "
                             "greedy, random, dvin, dvin-te, dvin-tf, ...), module:Class, "
                             "or dvin@WEIGHTS / dvin-tf@WEIGHTS for weights you trained; "
                             "options in brackets: 'nsga2[pop_size=96,n_gen=60]' "
                             f"(default: {DEFAULT_PLANNERS})")
    parser.add_argument("--episodes", type=int, default=100,
                        help="episodes per planner (default: 100)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the first episode; episode i is reset(seed=S+i) "
                             "(default: 0)")
    parser.add_argument("--split", choices=SPLITS, default=None,
                        help="episode split (default: test, or --env split=...)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="also write every episode and the summary as JSON "
                             "(schema in baselines/harness.py)")
    parser.add_argument("--versus", metavar="PLANNER", default=None,
                        help="also print, for every other planner, the episodes it wins and "
                             "loses against PLANNER (its name in the table, or its spec as "
                             "given to --planners) and an exact McNemar p")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads, the same for every planner "
                             "(default: 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_env_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from baselines.harness import (
        compare,
        format_paired,
        format_table,
        make_planners,
    )
    from policies.registry import split_specs
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.paths import writable_path
    from uanet_swarm.scenario import check_seed

    env_settings = parse_env_overrides(args.env)
    split = split_of(args.split, env_settings)
    if args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    check_seed(args.seed, "--seed")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    EnvConfig.from_kwargs(**env_settings, split=split)  # bad settings fail before any work
    planners = make_planners(args.planners)  # so do unknown planner names
    versus = args.versus
    if versus is not None:  # a planner's table name, or its spec as --planners wrote it
        names, specs = [p.name for p in planners], split_specs(args.planners)
        if versus not in names and versus.strip() in specs:
            versus = names[specs.index(versus.strip())]
        if versus not in names:
            raise ValueError(f"--versus {versus!r} is not among the --planners {names}")
    if args.json is not None:
        writable_path(args.json)
    # the bar shows after a second: a mobility file that fails to load says only that
    with tqdm(total=args.episodes * len(planners), desc="compare", unit="run",
              disable=args.no_progress, delay=1.0) as bar, solved_starts() as solved:
        results = compare(planners, args.episodes, args.seed, split, env_settings,
                          progress=bar.update, json_path=args.json, threads=args.threads)
    print(format_table(results))
    if solved:
        print(solved_note(solved, args.episodes))
    if versus is not None:
        print(format_paired(results, versus))
    if args.json is not None:
        print(f"wrote {args.json}")
    failed = [e for e in results.episodes if e.outcome == "error"]
    if failed:  # a CI job running a user's planner must notice
        print(f"error: {len(failed)} of {len(results.episodes)} runs ended in an error "
              f"(above); exit status 1", file=sys.stderr)
        return 1
    return 0
