"""Run planners on the same episodes and tabulate them as the paper's Table 1.

``compare(planners, episodes=N, seed=S)`` plays every planner on episodes ``S .. S+N-1``
(episode ``i`` is what ``env.reset(seed=S + i)`` gives; each is generated once and
replayed to every planner). A planner is anything :func:`policies.registry.as_planner`
reads (a registry name, ``"module:Class"``, a :class:`policies.base.Policy`, a callable,
an SB3 model or a TorchRL module). When a
planner raises or answers badly, or steps or resets the env it plays in
(:class:`PolicyError`), that episode is recorded as its ``"error"``, with the message,
and the comparison goes on. Each (planner, episode) starts with Python's, numpy's and
torch's global RNGs seeded from the episode's seed (:func:`policies.base.seed_global_rngs`),
so sampling planners are reproducible and paired; the caller's states are given back.

Timing: ``planner_s`` is the planner's own time in an episode (``reset`` plus every
``act``), ``wall_s`` the whole episode including the simulator. Neither counts the
planner's one-time ``prepare`` (compiling kernels), run before its first episode.
Table 1's "time per episode" is the mean ``planner_s``; "time per decision" is the
planner time over the decisions taken. Every planner of one comparison runs with the same
number of torch intra-op threads (``threads``, one by default, as ``DVINPolicy`` sets it),
so a torch planner's time does not depend on which other planners share the table.

JSON written by :func:`write_json` (``schema`` = ``"uanet-swarm/compare/1"``)::

    {
      "schema": "uanet-swarm/compare/1",
      "created": ISO-8601 time, "seed": S, "n_episodes": N, "split": "test",
      "platform": {the host: uanet_swarm.paths.platform_info(); added to schema 1 later},
      "threads": torch's intra-op threads while the planners ran (null: torch was not
                 loaded; added to schema 1 later),
      "env": {overrides given}, "config": {every EnvConfig field, JSON-able},
      "planners": [planner names, in order],
      "summary": [            # one row per planner, see SUMMARY_FIELDS
        {"planner", "privileged", "episodes", "successes", "success_rate" (%),
         "em_share" (% of the exhaustive method's successes, null without it),
         "mean_episode_s", "mean_decision_ms", "mean_steps", "mean_final_fnc",
         "mean_peak_fnc", "crashes", "timeouts", "errors",
         "mean_share_above" (% of an episode's max_steps steps that ended at/above the
         threshold, the measure of continuous mode: steps after every agent crashed, and
         error episodes, count as not; added to schema 1 later)}
      ],
      "episodes": [           # one record per (planner, episode), see EPISODE_FIELDS
        {"planner", "index", "seed", "outcome" ("success"|"crash"|"timeout"|"error"),
         "steps", "success_step" (null unless success), "final_fnc", "peak_fnc",
         "initial_fnc", "planner_s", "wall_s", "decisions", "error" (null or message),
         "crashed_agents" (a success can have some: the others connected without them;
         added to schema 1 later, absent from older files), "steps_above" (the steps that
         ended at/above the threshold: more than 1 only in continuous mode; added later)}
      ]
    }
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from policies.base import (
    Policy,
    PolicyError,
    TorchThreads,
    check_env_untouched,
    decide,
    global_rngs_kept,
    seed_global_rngs,
)
from policies.registry import as_planner, split_specs
from uanet_swarm.config import EnvConfig
from uanet_swarm.core import is_int
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.paths import folders_removed_on_error, output_file, platform_info, writable_path
from uanet_swarm.scenario import Episode, check_seed, generate_episode

__all__ = [
    "EPISODE_FIELDS",
    "SCHEMA",
    "SUMMARY_FIELDS",
    "ComparisonResults",
    "EpisodeResult",
    "compare",
    "format_paired",
    "format_table",
    "make_planners",
    "mcnemar",
    "write_json",
]

SCHEMA = "uanet-swarm/compare/1"
EM_NAME = "exhaustive"


@dataclass
class EpisodeResult:
    """One planner on one episode."""

    planner: str
    index: int
    seed: int
    outcome: str
    steps: int
    success_step: int | None
    final_fnc: float
    peak_fnc: float
    initial_fnc: float
    planner_s: float
    wall_s: float
    decisions: int
    error: str | None = None
    crashed_agents: int = 0
    steps_above: int = 0


EPISODE_FIELDS = tuple(f.name for f in fields(EpisodeResult))
SUMMARY_FIELDS = ("planner", "privileged", "episodes", "successes", "success_rate",
                  "em_share", "mean_episode_s", "mean_decision_ms", "mean_steps",
                  "mean_final_fnc", "mean_peak_fnc", "crashes", "timeouts", "errors",
                  "mean_share_above")


@dataclass
class ComparisonResults:
    """Everything :func:`compare` measured; ``summary`` rows follow ``SUMMARY_FIELDS``."""

    seed: int
    n_episodes: int
    split: str
    env: dict[str, Any]
    config: EnvConfig
    planners: list[str]
    privileged: dict[str, bool]
    episodes: list[EpisodeResult] = field(default_factory=list)
    #: torch's intra-op threads during the comparison (None: torch not loaded, or left)
    threads: int | None = None

    def by_planner(self, name: str) -> list[EpisodeResult]:
        return [e for e in self.episodes if e.planner == name]

    def _in_order(self, name: str) -> list[EpisodeResult]:
        """``name``'s records in episode order (``ValueError`` for a planner not here)."""
        if name not in self.planners:
            raise ValueError(f"no planner {name!r} in these results: {self.planners}")
        return sorted(self.by_planner(name), key=lambda e: e.index)

    def successes(self, name: str) -> np.ndarray:
        """bool per episode, in episode order: did ``name`` succeed (errors count as not)."""
        return np.array([e.outcome == "success" for e in self._in_order(name)], bool)

    def paired(self, name: str, versus: str) -> tuple[int, int, float]:
        """:func:`mcnemar` of ``name`` against ``versus`` on these episodes."""
        return mcnemar(self.successes(name), self.successes(versus))

    def steps_above(self, name: str) -> np.ndarray:
        """int per episode, in episode order: the steps ``name`` ended at/above the
        threshold (the measure of continuous mode; 0 for an episode that ended in an
        error)."""
        return np.array([0 if e.outcome == "error" else e.steps_above
                         for e in self._in_order(name)])

    def paired_steps_above(self, name: str, versus: str) -> tuple[int, int, float]:
        """Episodes where ``name`` spent more steps at/above the threshold than ``versus``,
        fewer, and the two-sided p of an exact sign test on those (1.0 when none differ)."""
        from scipy.stats import binomtest

        a, b = self.steps_above(name), self.steps_above(versus)
        more, fewer = int((a > b).sum()), int((a < b).sum())
        return more, fewer, (binomtest(more, more + fewer).pvalue if more + fewer else 1.0)

    @property
    def summary(self) -> list[dict[str, Any]]:
        counts = {p: sum(e.outcome == "success" for e in self.by_planner(p))
                  for p in self.planners}
        em = counts.get(EM_NAME)
        rows = []
        for name in self.planners:
            runs = self.by_planner(name)
            played = [e for e in runs if e.outcome != "error"]
            decisions = sum(e.decisions for e in played)
            rows.append({
                "planner": name,
                "privileged": self.privileged[name],
                "episodes": len(runs),
                "successes": counts[name],
                "success_rate": 100.0 * counts[name] / max(len(runs), 1),
                "em_share": None if em is None else (100.0 * counts[name] / em if em else
                                                     None),
                "mean_episode_s": _mean([e.planner_s for e in played]),
                "mean_decision_ms": (1e3 * sum(e.planner_s for e in played) / decisions
                                     if decisions else None),
                "mean_steps": _mean([e.steps for e in played]),
                "mean_final_fnc": _mean([e.final_fnc for e in played]),
                "mean_peak_fnc": _mean([e.peak_fnc for e in played]),
                "crashes": sum(e.outcome == "crash" for e in runs),
                "timeouts": sum(e.outcome == "timeout" for e in runs),
                "errors": sum(e.outcome == "error" for e in runs),
                # of every episode's max_steps: an episode cut short by a crash counts
                # its missing steps as not at the threshold, an error episode all of them
                "mean_share_above": (100.0 * sum(e.steps_above for e in played)
                                     / (len(runs) * self.config.max_steps) if runs else None),
            })
        return rows

    def to_json(self) -> dict[str, Any]:
        """The JSON document of the module docstring."""
        return {
            "schema": SCHEMA,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "platform": platform_info(),
            "threads": self.threads,
            "seed": self.seed,
            "n_episodes": self.n_episodes,
            "split": self.split,
            "env": _jsonable(self.env),
            "config": _jsonable({f.name: getattr(self.config, f.name)
                                 for f in fields(self.config)}),
            "planners": list(self.planners),
            "summary": _jsonable(self.summary),
            "episodes": [_jsonable(asdict(e)) for e in self.episodes],
        }


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return repr(value)


# --- validation before any work (and writable_path: uanet_swarm.paths) -----------------
def make_planners(specs: Sequence[Any]) -> list[Policy]:
    """Policies from registry names, ``module:Class`` specs, Policy objects, or what
    :func:`policies.adapters.as_policy` takes (a callable, an SB3 model, a TorchRL module).

    Raises ``ValueError`` for an unknown name, a class (pass an instance), anything else
    that is not a planner, ``specs`` neither a str nor a list or tuple, an empty list, a
    planner whose name is not a non-empty str, or two planners of one name.
    """
    if isinstance(specs, str):
        specs = split_specs(specs)
    elif isinstance(specs, (set, frozenset)):
        raise ValueError(f"planners must be in order, a list or tuple (the table's rows "
                         f"follow it; a {type(specs).__name__}'s order can change between "
                         f"runs), got {specs!r}")
    elif not isinstance(specs, (list, tuple)):
        raise ValueError(f"planners must be a str of comma-separated specs or a list or "
                         f"tuple of planners, got {specs!r} ({type(specs).__name__})")
    if not specs:
        raise ValueError("no planners given")
    planners = [as_planner(spec) for spec in specs]
    names = [p.name for p in planners]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"planner name(s) {twice} given more than once")
    return planners


# --- the comparison ---------------------------------------------------------------------
def compare(planners: Sequence[Any] | str, episodes: int, seed: int = 0,
            split: str = "test", env_overrides: dict[str, Any] | None = None,
            progress: Callable[[int], None] | None = None,
            json_path: str | Path | None = None,
            threads: int | None = 1) -> ComparisonResults:
    """Play every planner on episodes ``seed .. seed + episodes - 1`` of ``split``.

    Args:
        planners: names / specs / Policy objects / callables, SB3 models or TorchRL
            modules (:func:`policies.adapters.as_policy`), or one comma-separated string.
        episodes: how many episodes (> 0).
        seed: seed of the first episode (>= 0).
        split: "train" or "test".
        env_overrides: EnvConfig fields to change (``{"max_steps": 4}``).
        progress: called with 1 after each (planner, episode) run (a tqdm ``update``).
        json_path: if given, checked writable before any work and written at the end.
        threads: torch's intra-op threads for every planner: set once the planners are
            made if torch is loaded by then, else as soon as a planner loads it (in its
            ``prepare``, ``reset`` or after its first ``act``; a planner without torch
            never loads it), and given back at the end as torch had them before (when
            ``compare`` was called, or when it was loaded); None leaves torch as the
            planners set it. One by default: a decision is small,
            and two threads contending with the simulator on a 2-core machine made a torch
            planner's decisions several times slower (docs/performance.md).

    Everything is validated before the first episode runs.
    """
    if not is_int(episodes) or episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    check_seed(seed)
    if threads is not None and (not is_int(threads) or threads < 1):
        raise ValueError(f"threads must be None or an int >= 1, got {threads!r}")
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be a callable (e.g. a tqdm bar's update) or None, "
                         f"got {progress!r}")
    if env_overrides is not None and not isinstance(env_overrides, dict):
        raise ValueError(f"env_overrides must be a dict of EnvConfig settings (e.g. "
                         f"{{'max_steps': 4}}) or None, got {env_overrides!r} "
                         f"({type(env_overrides).__name__})")
    bad_keys = [k for k in env_overrides or {} if not isinstance(k, str)]
    if bad_keys:
        raise ValueError(f"env_overrides keys must be EnvConfig field names (str), got "
                         f"{bad_keys[0]!r}")
    overrides = dict(env_overrides or {})
    if "split" in overrides and overrides["split"] != split:
        raise ValueError(f"split given twice: {split!r} and env split={overrides['split']!r}")
    overrides["split"] = split
    env = UanetParallelEnv(**overrides)  # validates every setting
    torch_threads = TorchThreads(None if threads is None else int(threads))
    torch_threads.take()  # a process with torch gets its thread count back
    try:
        policies = make_planners(planners)
        torch_threads.take(again=True)  # planners made: the same count for every one
        with global_rngs_kept():  # each episode seeds them (seed_global_rngs)
            return _compare(env, policies, int(episodes), int(seed), split, overrides,
                            progress, json_path, torch_threads)
    finally:
        torch_threads.take()  # torch loaded by a planner that stopped the comparison
        torch_threads.give_back()


def _compare(env: UanetParallelEnv, policies: list[Policy], episodes: int, seed: int,
             split: str, overrides: dict[str, Any], progress: Callable[[int], None] | None,
             json_path: str | Path | None, threads: TorchThreads) -> ComparisonResults:
    """:func:`compare`'s episodes, its arguments checked."""
    with folders_removed_on_error():  # stopped or failed: no empty JSON folder is left
        if json_path is not None:
            writable_path(json_path)
        results = ComparisonResults(seed, episodes, split,
                                    {k: v for k, v in overrides.items() if k != "split"},
                                    env.config, [p.name for p in policies],
                                    {p.name: bool(getattr(p, "privileged", False))
                                     for p in policies}, threads=threads.count)
        for index in range(episodes):
            episode = generate_episode(env.config, seed + index, env.mobility)
            for policy in policies:
                results.episodes.append(_play(env, policy, episode, index, threads,
                                              prepare=index == 0))
                if progress is not None:
                    progress(1)
        results.threads = threads.count
        if json_path is not None:
            write_json(results, json_path)
    return results


def _play(env: UanetParallelEnv, policy: Policy, episode: Episode, index: int,
          threads: TorchThreads, prepare: bool = False) -> EpisodeResult:
    start = time.perf_counter()
    observations, infos = env.reset(options={"episode": episode})
    world = env.world
    assert world is not None  # set by reset
    planner_s, decisions, peak, first = 0.0, 0, -math.inf, None
    error = None
    try:
        if prepare:  # one-time set-up (compiling kernels): neither planner_s nor wall_s
            tic = time.perf_counter()
            _call_hook(policy, "prepare", policy.prepare, env)
            threads.take()  # a planner that loads torch lazily runs with the same count
            start += time.perf_counter() - tic
        seed_global_rngs(episode.seed)  # after prepare: its draws do not shift the episode's
        tic = time.perf_counter()
        _call_hook(policy, "reset", policy.reset, env)
        planner_s += time.perf_counter() - tic
        threads.take()
        while env.agents:
            tic = time.perf_counter()
            actions = decide(policy, env, observations, infos)
            planner_s += time.perf_counter() - tic
            threads.take()
            decisions += 1
            observations, _, _, _, infos = env.step(actions)
            if world.alive[0].any():
                peak = max(peak, float(world.fnc[0]))
            if first is None and world.success[0]:
                first = world.t
    except PolicyError as err:
        error = str(err)
        threads.take()  # a planner that loaded torch, then failed
    outcome = "error" if error else str(world.outcome()[0])
    return EpisodeResult(
        planner=policy.name, index=index, seed=int(episode.seed), outcome=outcome,
        steps=int(world.t), success_step=first, final_fnc=float(world.fnc[0]),
        peak_fnc=peak if math.isfinite(peak) else float(episode.initial_fnc),
        initial_fnc=float(episode.initial_fnc), planner_s=planner_s,
        wall_s=time.perf_counter() - start, decisions=decisions, error=error,
        crashed_agents=int((~world.alive[0]).sum()), steps_above=int(world.steps_above[0]))


def _call_hook(policy: Policy, hook: str, call: Callable[[UanetParallelEnv], None],
               env: UanetParallelEnv) -> None:
    """``call(env)``; what it raises becomes a :class:`PolicyError` naming the policy and
    the hook (a user's planner may raise anything)."""
    world = env.world
    t = None if world is None else world.t
    try:
        call(env)
    except (Exception, SystemExit) as err:
        raise PolicyError(f"policy {policy.name!r} raised {type(err).__name__} in "
                          f"{hook}: {err}") from err
    check_env_untouched(policy, env, world, t, hook)


def mcnemar(a: Sequence[bool] | np.ndarray, b: Sequence[bool] | np.ndarray
            ) -> tuple[int, int, float]:
    """Exact McNemar test of two planners' successes on the same episodes: the episodes
    ``a`` wins and ``b`` loses, the reverse, and the two-sided p of a binomial test
    (p = 1/2) on those discordant episodes (1.0 when there are none)."""
    from scipy.stats import binomtest

    a, b = np.asarray(a), np.asarray(b)
    if a.ndim != 1 or b.ndim != 1:  # two counts would read as two single successes
        raise ValueError(f"mcnemar takes one success flag per episode, got arrays of shape "
                         f"{a.shape} and {b.shape}")
    for side, flags in (("a", a), ("b", b)):  # "crash", 2 or nan would read as True
        if flags.size and flags.dtype != np.bool_:
            bad = next((v for v in flags.tolist() if not isinstance(v, bool)), flags[0])
            raise ValueError(f"mcnemar's {side} must be bools (one success flag per "
                             f"episode), got {bad!r} (dtype {flags.dtype})")
    a, b = a.astype(bool), b.astype(bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes need the same episodes: {a.shape} vs {b.shape}")
    won, lost = int((a & ~b).sum()), int((b & ~a).sum())
    return won, lost, (binomtest(won, won + lost).pvalue if won + lost else 1.0)


def format_paired(results: ComparisonResults, versus: str) -> str:
    """One line per other planner: episodes won and lost against ``versus``, exact p; in
    continuous mode also the episodes with more and fewer steps at the threshold (exact
    sign test)."""
    lines = [f"paired against {versus} on the same episodes (won : lost, exact McNemar p):"]
    for name in results.planners:
        if name != versus:
            won, lost, p = results.paired(name, versus)
            lines.append(f"  {name}: {won} : {lost}, p = {p:.2g}")
    if results.config.continuous:
        lines.append(f"steps at threshold against {versus} (episodes with more : fewer, "
                     "exact sign test p):")
        for name in results.planners:
            if name != versus:
                more, fewer, p = results.paired_steps_above(name, versus)
                lines.append(f"  {name}: {more} : {fewer}, p = {p:.2g}")
    return "\n".join(lines)


# --- output -----------------------------------------------------------------------------
def write_json(results: ComparisonResults, path: str | Path) -> Path:
    """Write the documented JSON (module docstring) to ``path`` (checked first by
    :func:`uanet_swarm.paths.writable_path`: its errors name ``path``)."""
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or Path, got {path!r}")
    text = json.dumps(results.to_json(), indent=2) + "\n"
    with output_file(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def format_table(results: ComparisonResults) -> str:
    """The Table 1 columns as aligned text, one row per planner; in continuous mode also
    the share of steps at/above the threshold (success is then "reached it once")."""
    continuous = bool(results.config.continuous)
    head = ("planner", "success %", "s/episode", "ms/decision", "steps", "final FNC",
            "% of EM", "errors") + (("steps at threshold %",) if continuous else ())
    rows = [head]
    for r in results.summary:
        rows.append((
            r["planner"] + (" *" if r["privileged"] else ""),
            f"{r['success_rate']:.2f}",
            _fmt(r["mean_episode_s"], "{:.4f}"),
            _fmt(r["mean_decision_ms"], "{:.3f}"),
            _fmt(r["mean_steps"], "{:.2f}"),
            _fmt(r["mean_final_fnc"], "{:.3f}"),
            _fmt(r["em_share"], "{:.1f}"),
            str(r["errors"]),
        ) + ((_fmt(r["mean_share_above"], "{:.1f}"),) if continuous else ()))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w)
                       for i, (cell, w) in enumerate(zip(row, widths))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    n = results.n_episodes
    seeds = (f"seed {results.seed}" if n == 1
             else f"seeds {results.seed}..{results.seed + n - 1}")
    starred = any(row["privileged"] for row in results.summary)
    lines.append(f"{n} episode{'s' if n != 1 else ''}, {seeds} ({results.split} split)"
                 + ("; continuous mode: success = at the threshold at least once"
                    if continuous else "")
                 + ("; * = privileged (knows the replay's future)" if starred else ""))
    if any(name.split("[")[0] == "exhaustive" for name in results.planners):
        from baselines.exhaustive import why_not_exact

        why = why_not_exact(results.config)
        if why is not None:
            lines.append(f"exhaustive plans by best-response rounds here ({why}), not the "
                         "joint optimum: '% of EM' is relative to it (docs/baselines.md)")
    for name in results.planners:  # why a planner failed, not only how often
        failed = [e for e in results.by_planner(name) if e.outcome == "error"]
        if failed:
            lines.append(f"{name}: {len(failed)} episode(s) failed; the first (seed "
                         f"{failed[0].seed}): {failed[0].error}")
    return "\n".join(lines)


def _fmt(value: float | None, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)
