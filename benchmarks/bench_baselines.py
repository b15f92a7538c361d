"""Success rate and time per episode of the baselines on held-out default episodes.

    python benchmarks/bench_baselines.py                      # 200 test episodes, seed 0
    python benchmarks/bench_baselines.py --episodes 50 --planners exhaustive,nsga2

Targets (issue 4): exhaustive <= 50 ms per episode, NSGA-II <= 2 s per episode at its
defaults. Times are the planner's own (``reset`` + ``act``), single process; on a shared
machine they are noisy, so the median is printed beside the mean.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from baselines.harness import compare, format_table  # noqa: E402

TARGET_MS = {"exhaustive": 50.0, "nsga2": 2000.0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--planners", default="exhaustive,nsga2,fnc-bfs,greedy,random")
    parser.add_argument("--json", type=Path, default=None, help="also write the comparison")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    results = compare(args.planners, args.episodes, args.seed, "test", json_path=args.json)
    total = time.perf_counter() - start
    print(format_table(results))
    print()
    print(f"{'planner':<12} {'success %':>9} {'mean ms/ep':>11} {'median ms/ep':>13} "
          f"{'target':>8}")
    failed = False
    for name in results.planners:
        runs = results.by_planner(name)
        ms = np.array([1e3 * e.planner_s for e in runs])
        success = 100.0 * np.mean([e.outcome == "success" for e in runs])
        target = TARGET_MS.get(name)
        verdict = "" if target is None else ("ok" if ms.mean() <= target else "MISSED")
        failed |= verdict == "MISSED"
        print(f"{name:<12} {success:9.2f} {ms.mean():11.2f} {np.median(ms):13.2f} "
              f"{'' if target is None else f'{target:.0f} ms':>8} {verdict}")
    print(f"\n{args.episodes} default test episodes, seeds {args.seed}.."
          f"{args.seed + args.episodes - 1}; total {total:.1f} s")
    if args.json:
        print(json.dumps({"total_s": total}))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
