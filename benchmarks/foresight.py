"""How much foresight does the oracle's success need? (docs/dvin.md, "foresight")

    python benchmarks/foresight.py [--episodes 200] [--lookahead 0 1 2 4 8 20]
                                   [--current-flights] [--sampled-handovers K]
                                   [--mobility synthetic]

A receding-horizon version of the exhaustive search that knows the true future for only
the next ``L`` steps: each step it plans on the replay's real positions for steps
``t+1..t+L`` and holds every node at its step-``t+L`` cell after that (no forecast), plays
the first move and re-plans. ``L = 0`` sees only the present (like ``fnc-bfs``); ``L`` at
the episode length is the exhaustive method itself. Prints success rate per ``L`` on the
same held-out test episodes, beside the present-only ``fnc-predict`` (a constant-velocity
forecast instead of the truth). ``--current-flights`` adds a planner that knows the true
future of every slot's current flight to the episode's end, but holds a slot handed over
to a new flight where its old flight was (which flight comes next, and where, is not in
the present). Each row is a strong planner with that knowledge, not an upper bound on
what any planner with it can do (docs/dvin.md).
``--sampled-handovers K`` adds the same with the new flights drawn instead of held: each
step, ``K`` futures in which every handed-over slot flies a random *training-split* track
from its start (what a planner could learn of where flights appear); the first move
maximises the mean over the futures of ``0.9 ** (steps to the first success)``, and
without a reachable success in any of them it is the held plan's first move.
``--agents 2`` asks what coordination is worth at each ``L``: two agents planned
*independently* (each the exact one-agent search, the other agent held where it is now,
as the shared DVIN policies see it) against the exact *joint* search of both
(``baselines.exhaustive``'s two-agent plan), both re-planned every step on the same
``L`` steps of true future.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from baselines.exhaustive import fnc_fields, optimal_plans
from baselines.harness import mcnemar
from baselines.predictive import first_move
from uanet_swarm import EnvConfig, World
from uanet_swarm.core import ACTION_DELTAS, king_max, reaches_threshold
from uanet_swarm.mobility.forecast import forecast
from uanet_swarm.mobility.replay import ReplayMobility


def current_flights(world: World, t: int) -> np.ndarray:
    """``(H, m, 2)``: the true cells of every slot's flight after step ``t``, each slot held
    at its last cell before its next handover (world 0)."""
    seen = world.trajectories[0, t:].copy()  # row 0: now
    handed = np.cumsum(world.episodes[0].mobility.handover[t + 1:], axis=0) > 0
    for h in range(1, len(seen)):
        seen[h] = np.where(handed[h - 1][:, None], seen[h - 1], seen[h])
    return seen[1:]


def merged_flights(world: World, t: int) -> np.ndarray:
    """:func:`current_flights` with each handed-over slot put, from its handover on, on
    the cell of the nearest slot still on its known flight (as if no new flight came:
    another guess with the same knowledge)."""
    held = current_flights(world, t)
    handed = np.cumsum(world.episodes[0].mobility.handover[t + 1:], axis=0) > 0
    out = held.copy()
    for h in range(len(out)):
        known = np.flatnonzero(~handed[h])
        if known.size == 0:
            continue
        for slot in np.flatnonzero(handed[h]):
            gap = np.abs(held[h, known].astype(int) - held[h, slot]).max(axis=1)
            out[h, slot] = held[h, known[np.argmin(gap)]]
    return out


def sampled_flights(world: World, t: int, held: np.ndarray, tracks: list[np.ndarray],
                    samples: int, rng: np.random.Generator) -> np.ndarray:
    """``(K, H, m, 2)``: ``held`` (:func:`current_flights`), with each slot from its next
    handover on flying a random one of ``tracks`` from its start (held at its end)."""
    handover = world.episodes[0].mobility.handover[t + 1:]
    first = np.where(handover.any(axis=0), handover.argmax(axis=0), len(held))
    out = np.repeat(held[None], samples, axis=0)
    for k in range(samples):
        for slot in np.flatnonzero(first < len(held)):
            track = tracks[int(rng.integers(len(tracks)))]
            steps = np.minimum(np.arange(len(held) - first[slot]), len(track) - 1)
            out[k, first[slot]:, slot] = track[steps]
    return out


def vote_move(futures: np.ndarray, world: World, threshold: float) -> int | None:
    """The legal move of highest mean ``0.9 ** (steps to success)`` over ``futures``;
    None when no future has a reachable success."""
    free = ~world.obstacles[0]
    g = free.shape[0]
    success = reaches_threshold(fnc_fields(futures, world.links, g), threshold) & free
    value = success[:, -1].astype(float)
    for h in range(success.shape[1] - 2, -1, -1):
        value = np.where(success[:, h], 1.0, 0.9 * king_max(value)) * free
    targets = np.clip(world.agent_pos[0, 0] + ACTION_DELTAS, 0, g - 1)
    scores = np.where(world.action_mask()[0, 0] == 1,
                      value.mean(axis=0)[targets[:, 0], targets[:, 1]], -1.0)
    return int(np.argmax(scores)) if scores.max() > 0 else None


def known_future(world: World, lookahead: int) -> np.ndarray:
    """``(H, m, 2)``: the replay's true cells for the next ``lookahead`` steps, then held
    at the last of them (world 0)."""
    t, horizon = world.t, world.config.max_steps - world.t
    seen = world.trajectories[0, t + 1:t + 1 + lookahead]
    last = seen[-1:] if len(seen) else world.trajectories[0, t:t + 1]
    return np.concatenate([seen, np.repeat(last, horizon - len(seen), axis=0)])


def two_agent_success(cfg: EnvConfig, seeds: range, lookahead: int, joint: bool) -> np.ndarray:
    """Bool per episode: two agents re-planned every step on ``lookahead`` steps of true
    future, jointly (the exact two-agent search) or each alone (the other held now)."""
    wins = []
    for seed in seeds:
        world = World.from_seeds(cfg, [seed])
        free = ~world.obstacles[0]
        while not world.done[0]:
            future = known_future(world, lookahead)
            if joint:
                sim = world.clone()
                sim.trajectories[0, world.t + 1:] = future
                plan = optimal_plans(sim)[0]
                row = plan.actions[0] if len(plan.actions) else np.zeros(2, np.int64)
            else:
                row = np.zeros(2, np.int64)
                for i in np.flatnonzero(world.alive[0]):
                    other = 1 - i  # held where it is now, unless it has crashed
                    others = world.agent_pos[0, [other] if world.alive[0, other] else []]
                    nodes = np.concatenate(
                        [future, np.repeat(others[None], len(future), axis=0)], axis=1)
                    row[i] = first_move(nodes, free, world.agent_pos[0, i], world.links,
                                        cfg.threshold)
            world.step(np.asarray(row, np.int64)[None])
        wins.append(bool(world.success[0]))
    return np.array(wins)


def success_rate(cfg: EnvConfig, seeds: range, lookahead: int | str | None,
                 samples: int = 0) -> np.ndarray:
    """``lookahead=None``: the constant-velocity forecast of ``fnc-predict`` (window 4);
    ``"flights"``: :func:`current_flights`; ``"merged"``: :func:`merged_flights`;
    ``"sampled"``: :func:`sampled_flights`, ``samples`` futures, :func:`vote_move`. Bool
    per episode: did it succeed."""
    wins = []
    rng = np.random.default_rng(0)
    tracks = (ReplayMobility.paris()._pool("train", cfg.grid_size).cells  # training tracks
              if lookahead == "sampled" else [])
    for seed in seeds:
        world = World.from_seeds(cfg, [seed])
        free = ~world.obstacles[0]
        while not world.done[0]:
            t = world.t
            horizon = cfg.max_steps - t
            if lookahead is None:
                future = forecast(world.trajectories[0, :t + 1], min(horizon, 12),
                                  cfg.grid_size, world.max_speed)
            elif lookahead in ("flights", "sampled"):
                future = current_flights(world, t)
            elif lookahead == "merged":
                future = merged_flights(world, t)
            else:
                assert isinstance(lookahead, int)
                future = known_future(world, lookahead)
            action = None
            if lookahead == "sampled":
                action = vote_move(sampled_flights(world, t, future, tracks, samples, rng),
                                   world, cfg.threshold)
            if action is None:
                action = first_move(future, free, world.agent_pos[0, 0], world.links,
                                    cfg.threshold)
            world.step(np.array([[action]]))
        wins.append(bool(world.success[0]))
    return np.array(wins)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="first test-split seed")
    parser.add_argument("--lookahead", type=int, nargs="+", default=[0, 1, 2, 4, 8, 20])
    parser.add_argument("--current-flights", action="store_true",
                        help="add the row: true future of the current flights, no handovers")
    parser.add_argument("--merged-handovers", action="store_true",
                        help="add the row: current flights, a handed-over slot put on the "
                             "nearest node still on its known flight")
    parser.add_argument("--sampled-handovers", type=int, default=0, metavar="K",
                        help="add the row: current flights, new flights sampled K times from "
                             "the training tracks (paris mobility only)")
    parser.add_argument("--mobility", default="paris",
                        help="EnvConfig.mobility: paris (default), paris-v2, synthetic or a file")
    parser.add_argument("--agents", type=int, default=1, choices=(1, 2),
                        help="2: independent against joint planning of two agents at each "
                             "--lookahead (about 1 s per joint episode)")
    args = parser.parse_args()
    if args.sampled_handovers and args.mobility != "paris":
        parser.error("--sampled-handovers samples the Paris training tracks: paris mobility only")
    cfg = EnvConfig(split="test", mobility=args.mobility)
    seeds = range(args.seed, args.seed + args.episodes)
    print(f"{args.episodes} test episodes (seeds {seeds.start}..{seeds.stop - 1}), "
          f"mobility {args.mobility}" + (", two agents" if args.agents == 2 else ""))
    if args.agents == 2:
        if args.current_flights or args.merged_handovers or args.sampled_handovers:
            parser.error("--agents 2 takes --lookahead rows only")
        cfg = EnvConfig(split="test", mobility=args.mobility, n_agents=2)
        for lookahead in args.lookahead:
            found = {}
            for joint in (False, True):
                start = time.perf_counter()
                found[joint] = two_agent_success(cfg, seeds, lookahead, joint)
                name = f"L={lookahead}, {'joint' if joint else 'independent'}"
                print(f"{name:28s} success {100 * found[joint].mean():5.1f} %   "
                      f"({time.perf_counter() - start:.0f} s)")
            won, lost, p = mcnemar(found[True], found[False])
            print(f"  joint against independent: {won} won, {lost} lost, exact McNemar "
                  f"p = {p:.3g}")
        return
    rows = [None, *args.lookahead] + (["flights"] if args.current_flights else []) + \
        (["merged"] if args.merged_handovers else []) + \
        (["sampled"] if args.sampled_handovers else [])
    wins: dict[int | str | None, np.ndarray] = {}
    for lookahead in rows:
        start = time.perf_counter()
        wins[lookahead] = success_rate(cfg, seeds, lookahead, args.sampled_handovers)
        rate = wins[lookahead].mean()
        name = {None: "cv forecast (fnc-predict)",
                "flights": "current flights, no handover",
                "merged": "current flights, merged",
                "sampled": f"current flights, {args.sampled_handovers} sampled"
                }.get(lookahead, f"true future, L={lookahead}")
        print(f"{name:28s} success {100 * rate:5.1f} %   ({time.perf_counter() - start:.0f} s)")
    for other in ("merged", "sampled"):
        if other in wins and "flights" in wins:
            won, lost, p = mcnemar(wins[other], wins["flights"])
            print(f"{other} against held new flights: {won} episodes won, {lost} lost, "
                  f"exact McNemar p = {p:.3g}")


if __name__ == "__main__":
    main()
