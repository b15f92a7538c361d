"""The comparison harness and ``uanet-swarm compare``: schema, errors, failing planners."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines.harness import (
    EPISODE_FIELDS,
    SCHEMA,
    SUMMARY_FIELDS,
    compare,
    format_table,
    make_planners,
    write_json,
)
from policies.base import Policy
from uanet_swarm.cli import main
from uanet_swarm.env import UanetParallelEnv

ROOT = Path(__file__).resolve().parents[1]

SMALL = {"grid_size": 12, "n_nodes": 15, "max_steps": 5, "comm_range": 3.5}


class Counting(Policy):
    """Stays put; counts resets, so tests can see whether any work started."""

    name = "counting"

    def __init__(self):
        self.resets = 0

    def reset(self, env):
        self.resets += 1

    def act(self, observations, infos):
        return {a: 0 for a in observations}


class Raising(Policy):
    name = "raising"

    def act(self, observations, infos):
        raise RuntimeError("planner exploded")


class BadAction(Policy):
    name = "bad-action"

    def act(self, observations, infos):
        return {a: 42 for a in observations}


class WrongAgent(Policy):
    name = "wrong-agent"

    def act(self, observations, infos):
        return {"uav_99": 0}


class RaisingReset(Policy):
    name = "raising-reset"

    def reset(self, env):
        raise KeyError("no map")

    def act(self, observations, infos):  # pragma: no cover - never reached
        return {a: 0 for a in observations}


class FailsOnOddSeeds(Policy):
    """Flies north; on episodes of odd seed it raises at its second decision."""

    name = "fails-on-odd-seeds"

    def reset(self, env):
        self.env, self.calls = env, 0

    def act(self, observations, infos):
        self.calls += 1
        if self.calls == 2 and self.env.episode.seed % 2:
            raise RuntimeError("odd seed")
        return {a: 1 for a in observations}


def test_json_has_the_documented_schema(tmp_path):
    out = tmp_path / "out.json"
    res = compare(["exhaustive", "greedy"], episodes=3, seed=5, env_overrides=SMALL,
                  json_path=out)
    data = json.loads(out.read_text())
    assert data["schema"] == SCHEMA
    assert {"created", "seed", "n_episodes", "split", "env", "config", "planners", "summary",
            "episodes"} <= set(data)
    assert data["seed"] == 5 and data["n_episodes"] == 3 and data["split"] == "test"
    assert data["platform"]["cpu_count"] >= 1 and "python" in data["platform"]  # the host
    assert "threads" in data  # torch's threads (null if no planner loaded torch)
    assert data["env"] == SMALL and data["config"]["grid_size"] == 12
    assert data["planners"] == ["exhaustive", "greedy"]
    assert [row["planner"] for row in data["summary"]] == ["exhaustive", "greedy"]
    for row in data["summary"]:
        assert tuple(row) == SUMMARY_FIELDS
        assert 0 <= row["success_rate"] <= 100 and row["episodes"] == 3
    assert data["summary"][0]["em_share"] == (100.0 if data["summary"][0]["successes"]
                                              else None)
    assert len(data["episodes"]) == 6
    for ep in data["episodes"]:
        assert tuple(ep) == EPISODE_FIELDS
        assert ep["outcome"] in ("success", "crash", "timeout", "error")
        assert isinstance(ep["wall_s"], float) and ep["wall_s"] >= ep["planner_s"] >= 0
        assert 0 <= ep["final_fnc"] <= 1 and ep["steps"] <= SMALL["max_steps"]
    assert "exhaustive" in format_table(res)


def test_summary_rows_recompute_from_the_episode_records():
    """Every summary number, worked out again from the per-episode records: rates over all
    of a planner's episodes, means over those that did not end in an error, and the share
    of the exhaustive method's successes on the same episodes. Seeds 5-10: EM succeeds in
    3, random in 1; crash-first crashes twice; the odd-seed planner errs in 3 and ends the
    others with a peak above the final FNC; raising errs in all (no means at all)."""
    res = compare(["exhaustive", "random", FailsOnOddSeeds(), _CrashFirst(), Raising()],
                  episodes=6, seed=5, env_overrides=SMALL)
    rows = {r["planner"]: r for r in res.summary}
    assert list(rows) == ["exhaustive", "random", "fails-on-odd-seeds", "crash-first",
                          "raising"]
    em_wins = sum(e.outcome == "success" for e in res.episodes if e.planner == "exhaustive")
    assert em_wins == 3

    def mean(values):
        return sum(values) / len(values) if values else None

    for name, row in rows.items():
        runs = [e for e in res.episodes if e.planner == name]
        assert sorted(e.index for e in runs) == list(range(6))
        outcomes = [e.outcome for e in runs]
        played = [e for e in runs if e.outcome != "error"]
        wins = outcomes.count("success")
        decisions = sum(e.decisions for e in played)
        want = {
            "planner": name, "privileged": name == "exhaustive", "episodes": 6,
            "successes": wins, "success_rate": 100 * wins / 6, "em_share": 100 * wins / em_wins,
            "mean_episode_s": mean([e.planner_s for e in played]),
            "mean_decision_ms": (1000 * sum(e.planner_s for e in played) / decisions
                                 if decisions else None),
            "mean_steps": mean([e.steps for e in played]),
            "mean_final_fnc": mean([e.final_fnc for e in played]),
            "mean_peak_fnc": mean([e.peak_fnc for e in played]),
            "crashes": outcomes.count("crash"), "timeouts": outcomes.count("timeout"),
            "errors": outcomes.count("error"),
        }
        assert tuple(row) == SUMMARY_FIELDS
        for key, value in want.items():  # approx only for numbers (pytest 9.2: not str)
            expected = value if value is None or isinstance(value, str) else pytest.approx(
                value, rel=1e-12)
            assert row[key] == expected, (name, key)
    # the records make every branch count: errors left out of the means, a peak above
    # the final FNC, crashes, a share of EM neither 0 nor 100
    assert [rows[n]["errors"] for n in rows] == [0, 0, 3, 0, 6]
    assert rows["crash-first"]["crashes"] == 2 and rows["random"]["em_share"] == (
        pytest.approx(100 / 3))
    odd = [e for e in res.episodes if e.planner == "fails-on-odd-seeds"]
    assert [e.outcome == "error" for e in odd] == [e.seed % 2 == 1 for e in odd]
    assert any(e.peak_fnc > e.final_fnc + 0.1 for e in odd if e.outcome != "error")
    assert rows["raising"]["mean_steps"] is None and rows["raising"]["mean_decision_ms"] is None


def test_episode_i_is_reset_seed_s_plus_i():
    res = compare([Counting()], episodes=3, seed=10, split="train", env_overrides=SMALL)
    env = UanetParallelEnv(**SMALL, split="train")
    for e in res.episodes:
        assert e.seed == 10 + e.index
        env.reset(seed=e.seed)
        assert e.initial_fnc == pytest.approx(env.episode.initial_fnc)


def test_failing_planners_are_recorded_and_comparison_continues():
    res = compare([Raising(), BadAction(), WrongAgent(), RaisingReset(), "greedy"],
                  episodes=2, seed=0, env_overrides=SMALL)
    for name, needle in [("raising", "planner exploded"), ("bad-action", "invalid action"),
                         ("wrong-agent", "no action for live agent(s) ['uav_0']; actions "
                          "for agent(s) not live ['uav_99']"), ("raising-reset", "no map")]:
        runs = res.by_planner(name)
        assert [e.outcome for e in runs] == ["error", "error"]
        assert all(needle in e.error and name in e.error for e in runs)
    assert all(e.outcome != "error" for e in res.by_planner("greedy"))
    rows = {r["planner"]: r for r in res.summary}
    assert rows["raising"]["errors"] == 2 and rows["raising"]["success_rate"] == 0
    assert rows["greedy"]["errors"] == 0
    table = format_table(res)  # the table says why, not only how often
    assert "raising: 2 episode(s) failed; the first (seed 0):" in table
    assert "planner exploded" in table and "greedy: " not in table


class Exits(Policy):
    name = "exits"

    def act(self, observations, infos):
        raise SystemExit(3)


class StepsTheEnv(Policy):
    """A look-ahead done wrong: it steps the env it plays in instead of a copy."""

    name = "steps-the-env"

    def reset(self, env):
        self.env = env

    def act(self, observations, infos):
        self.env.step({a: 0 for a in observations})
        return {a: 0 for a in self.env.agents}


class ResetsTheEnv(Policy):
    name = "resets-the-env"

    def reset(self, env):
        env.reset(seed=12345)

    def act(self, observations, infos):  # pragma: no cover - never reached
        return {a: 0 for a in observations}


def test_a_planner_that_exits_or_drives_the_env_is_an_error_and_the_run_goes_on():
    res = compare([Exits(), StepsTheEnv(), ResetsTheEnv(), "greedy"], episodes=2, seed=0,
                  env_overrides=SMALL)
    for name, needle in [("exits", "raised SystemExit: 3"),
                         ("steps-the-env", "stepped or reset the env it plays in act"),
                         ("resets-the-env", "stepped or reset the env it plays in reset")]:
        runs = res.by_planner(name)
        assert [e.outcome for e in runs] == ["error", "error"], name
        assert all(needle in e.error for e in runs), runs[0].error
        assert name == "exits" or "look ahead on a copy" in runs[0].error
    assert [e.outcome for e in res.by_planner("greedy")] == [
        e.outcome for e in compare(["greedy"], episodes=2, seed=0,
                                   env_overrides=SMALL).by_planner("greedy")]


class Samples(Policy):
    """Draws its moves from the global generators user code reaches for."""

    def __init__(self, source, name):
        self.source, self.name = source, name

    def act(self, observations, infos):
        if self.source == "torch":
            import torch

            return {a: int(torch.randint(0, 9, ())) for a in observations}
        if self.source == "random":
            import random

            return {a: random.randrange(9) for a in observations}
        return {a: int(np.random.randint(9)) for a in observations}  # noqa: NPY002


def test_sampling_planners_replay_each_episode_whatever_shares_the_table():
    """compare seeds Python's, numpy's and torch's global RNGs from each episode's seed."""
    import random

    import torch

    def outcomes(planners, seed=0, episodes=6):
        res = compare(planners, episodes=episodes, seed=seed, env_overrides=SMALL)
        return {p: [(e.outcome, e.steps) for e in res.by_planner(p)] for p in res.planners}

    names = ("torch", "random", "numpy")
    state = (random.getstate(), np.random.get_state()[1].copy(),  # noqa: NPY002
             torch.get_rng_state())
    alone = {n: outcomes([Samples(n, n)])[n] for n in names}
    together = outcomes([Samples("numpy", "other"), *(Samples(n, n) for n in names)])
    assert all(together[n] == alone[n] for n in names)
    assert outcomes([Samples("torch", "torch")], seed=3, episodes=3)["torch"] == alone["torch"][3:]
    assert len(set(map(tuple, alone.values()))) > 1 or len(set(alone["torch"])) > 1
    # CUDA not running: its generators are left alone (torch.manual_seed would queue a
    # seed for CUDA's start that replaces the caller's)
    queued = getattr(getattr(torch.cuda, "_lazy_seed_tracker", None), "manual_seed_all_cb",
                     "absent")
    compare([Samples("torch", "t")], episodes=1, env_overrides=SMALL)
    if not torch.cuda.is_initialized():
        assert getattr(getattr(torch.cuda, "_lazy_seed_tracker", None), "manual_seed_all_cb",
                       "absent") is queued
    # the caller's generators are as they were
    assert random.getstate() == state[0]
    assert np.array_equal(np.random.get_state()[1], state[1])  # noqa: NPY002
    assert torch.equal(torch.get_rng_state(), state[2])


class Preparing(Policy):
    """Stays put; its one-time ``prepare`` costs 100 s of a fake clock, each ``act`` 1 s."""

    name = "preparing"

    def __init__(self, clock: list[float]):
        self.clock, self.calls = clock, []

    def prepare(self, env):
        self.calls.append(("prepare", env.episode.seed))
        self.clock[0] += 100.0

    def reset(self, env):
        self.calls.append(("reset", env.episode.seed))

    def act(self, observations, infos):
        self.clock[0] += 1.0
        return {a: 0 for a in observations}


class RaisingPrepare(Preparing):
    name = "raising-prepare"

    def prepare(self, env):
        raise RuntimeError("no compiler")


class ThreadCounting(Policy):
    """Stays put; notes torch's intra-op threads at every decision."""

    name = "thread-counting"

    def __init__(self):
        import torch

        self.torch, self.seen = torch, set()

    def act(self, observations, infos):
        self.seen.add(self.torch.get_num_threads())
        return {a: 0 for a in observations}


@pytest.mark.parametrize("threads", [1, 2])
def test_every_planner_runs_with_the_same_torch_threads(threads):
    """A torch planner is timed under ``threads`` whether or not a DVIN (which sets one
    thread as it is made) shares the table; the count is recorded; bad counts named."""
    import torch

    before = torch.get_num_threads()
    try:
        for planners in ([], ["dvin"]):
            torch.set_num_threads(3)
            counting = ThreadCounting()
            res = compare([counting, *planners], episodes=2, env_overrides=SMALL,
                          threads=threads)
            assert counting.seen == {threads} and res.threads == threads
            assert res.to_json()["threads"] == threads
            assert torch.get_num_threads() == 3  # the caller's count, given back
        with pytest.raises(ValueError, match="threads must be None or an int >= 1, got 0"):
            compare(["stay"], episodes=1, env_overrides=SMALL, threads=0)
    finally:
        torch.set_num_threads(before)


LAZY_TORCH = """
import json
import sys
from baselines.harness import compare
from policies.base import Policy

class LazyTorch(Policy):
    name = "lazy-torch"
    def __init__(self, where):
        self.where, self.seen = where, set()
    def _load(self, hook):
        if hook == self.where.rstrip("!") and "torch" not in sys.modules:
            import torch
            torch.set_num_threads(2)  # as a planner of its own might
            if self.where.endswith("!"):
                raise RuntimeError("a planner that fails once torch is in")
    def prepare(self, env):
        self._load("prepare")
    def reset(self, env):
        self._load("reset")
    def act(self, observations, infos):
        self._load("act")
        torch = sys.modules.get("torch")
        if torch is not None:
            self.seen.add(torch.get_num_threads())
        return {a: 0 for a in observations}

assert "torch" not in sys.modules, "the harness loaded torch"
lazy = LazyTorch(sys.argv[1])
res = compare([lazy], episodes=int(sys.argv[2]), threads=1,
              env_overrides=dict(n_nodes=16, grid_size=16, comm_range=4.0, max_steps=8))
import torch
print(json.dumps([sorted(lazy.seen), res.threads, res.to_json()["threads"],
                  torch.get_num_threads()]))
"""


@pytest.mark.parametrize(("where", "episodes", "seen"), [
    ("prepare", 2, [1]), ("reset", 2, [1]), ("act", 2, [1, 2]), ("prepare!", 1, [])])
def test_a_planner_that_loads_torch_lazily_runs_with_the_same_threads(where, episodes,
                                                                      seen):
    """A planner importing torch in prepare, reset or its first act runs its decisions
    under ``threads`` (after that first one, for act), the count is recorded, and the
    count torch had when it came is given back (a fresh process: torch not loaded); so
    for one whose prepare fails once torch is in (its only episode an error)."""
    out = subprocess.run([sys.executable, "-c", LAZY_TORCH, where, str(episodes)],
                         capture_output=True,
                         text=True, check=True, cwd=ROOT).stdout
    assert json.loads(out) == [seen, 1, 1, 2]


def test_prepare_runs_once_before_the_first_episode_and_is_not_timed(monkeypatch):
    """``compare`` calls a planner's ``prepare`` once, after the first ``env.reset`` and
    before its ``reset``, outside both ``planner_s`` and ``wall_s``; one that raises
    costs that episode (an error naming it), and the comparison goes on."""
    import baselines.harness as harness

    clock = [0.0]
    monkeypatch.setattr(harness.time, "perf_counter", lambda: clock[0])
    preparing, raising = Preparing(clock), RaisingPrepare(clock)
    res = compare([preparing, raising, "fnc-bfs"], episodes=3, seed=5, env_overrides=SMALL)
    assert preparing.calls == [("prepare", 5), ("reset", 5), ("reset", 6), ("reset", 7)]
    runs = res.by_planner("preparing")
    assert [e.planner_s for e in runs] == [float(e.decisions) for e in runs] == [5.0] * 3
    assert [e.wall_s for e in runs] == [5.0] * 3  # the simulator takes no fake time
    failed = res.by_planner("raising-prepare")
    assert [e.outcome for e in failed] == ["error", "timeout", "timeout"]
    assert "'raising-prepare' raised RuntimeError in prepare: no compiler" in failed[0].error
    assert raising.calls == [("reset", 6), ("reset", 7)]
    assert all(e.outcome != "error" for e in res.by_planner("fnc-bfs"))


@pytest.mark.parametrize(("kwargs", "error", "match"), [
    ({"planners": ["greedy", "no-such-planner"]}, ValueError, "unknown planner"),
    ({"planners": ["greedy"], "episodes": 0}, ValueError, "positive"),
    ({"planners": ["greedy"], "episodes": -3}, ValueError, "positive"),
    ({"planners": ["greedy"], "seed": -1}, ValueError, "seed"),
    ({"planners": []}, ValueError, "no planners"),
    ({"planners": ["greedy", "greedy"]}, ValueError, "more than once"),
    ({"planners": ["greedy"], "env_overrides": {"grid_size": 2}}, ValueError, "grid_size"),
    ({"planners": ["greedy"], "env_overrides": {"nope": 1}}, ValueError, "unknown env"),
    ({"planners": ["greedy"], "progress": False}, ValueError, "progress must be a callable"),
])
def test_bad_input_fails_before_any_work(kwargs, error, match):
    counter = Counting()
    args = {"episodes": 2, **kwargs}
    args["planners"] = [counter, *args["planners"]] if args["planners"] else []
    with pytest.raises(error, match=match):
        compare(**args)
    assert counter.resets == 0


def test_unwritable_output_fails_before_any_work(tmp_path):
    counter = Counting()
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(NotADirectoryError, match="a_file"):
        compare([counter], 2, json_path=tmp_path / "a_file" / "out.json")
    with pytest.raises(IsADirectoryError, match=f"{re.escape(repr(str(tmp_path)))} is a dir"):
        compare([counter], 2, json_path=tmp_path)
    assert counter.resets == 0
    target = tmp_path / "new" / "folder" / "fine.json"  # missing folders are made
    compare([counter], 1, env_overrides=SMALL, json_path=target)
    assert target.exists()


@pytest.mark.parametrize(("name", "shown"), [(5, "5"), (None, "None"), ("", "''"),
                                            ("  ", "'  '")])
def test_a_planner_name_must_be_a_non_empty_str_before_any_episode(name, shown):
    counter, bad = Counting(), Counting()
    bad.name = name
    with pytest.raises(ValueError, match=r"planner \(Counting object\): its name must be "
                       r"a non-empty str .*got " + re.escape(shown)):
        compare([counter, bad], 1, env_overrides=SMALL)
    assert counter.resets == bad.resets == 0
    from policies.adapters import as_policy

    wrapped = as_policy(lambda observations: {a: 0 for a in observations})
    wrapped.name = 5
    with pytest.raises(ValueError, match="its name must be a non-empty str .*got 5"):
        make_planners([wrapped])


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"planners": 5}, r"planners must be a str of comma-separated specs or a list or "
                      r"tuple of planners, got 5 \(int\)"),
    ({"planners": {"stay", "greedy"}}, r"planners must be in order.*a set's order can "
                                       r"change between runs"),
    ({"planners": frozenset({"stay"})}, r"a frozenset's order"),
    ({"planners": iter(["stay"])}, r"got <list_iterator"),
    ({"env_overrides": "max_steps=3"}, r"env_overrides must be a dict of EnvConfig "
                                       r"settings .*got 'max_steps=3' \(str\)"),
    ({"env_overrides": [("max_steps", 3)]}, r"got \[\('max_steps', 3\)\] \(list\)"),
    ({"env_overrides": {3: 1}}, r"env_overrides keys must be EnvConfig field names "
                                r"\(str\), got 3"),
])
def test_compare_refuses_bad_planners_and_env_overrides_types(kwargs, match):
    counter = Counting()
    args = {"planners": [counter], "episodes": 1, **kwargs}
    with pytest.raises(ValueError, match=match):
        compare(**args)
    assert counter.resets == 0
    assert compare(("stay",), 1, env_overrides=SMALL).planners == ["stay"]  # a tuple is fine


def test_write_json_errors_name_the_users_path_and_write_nothing(tmp_path, monkeypatch):
    from pathlib import Path

    res = compare([Counting()], episodes=1, env_overrides=SMALL)
    (tmp_path / "folder").mkdir()
    writes = []
    real = Path.write_text
    monkeypatch.setattr(Path, "write_text", lambda self, *a, **k: (writes.append(self),
                                                                    real(self, *a, **k))[1])
    with pytest.raises(IsADirectoryError, match="folder") as err:
        write_json(res, tmp_path / "folder")
    assert ".tmp" not in str(err.value) and writes == []  # no temp file, even briefly
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder"]
    assert not any((tmp_path / "folder").iterdir())
    (tmp_path / "a_file").write_text("x")
    writes.clear()
    with pytest.raises(NotADirectoryError, match="a_file"):
        write_json(res, tmp_path / "a_file" / "out.json")
    assert writes == [] and (tmp_path / "a_file").read_text() == "x"
    with pytest.raises(ValueError, match="path must be a str or Path, got None"):
        write_json(res, None)
    made = write_json(res, tmp_path / "new" / "out.json")  # missing folders are made
    assert json.loads(made.read_text())["planners"] == ["counting"]


def test_user_planner_by_module_class():
    res = compare(["baselines.heuristics:GreedyPolicy"], episodes=1, env_overrides=SMALL)
    assert res.planners == ["greedy"]


def test_planner_options_in_brackets():
    """``NAME[key=value,...]`` builds NAME with those keywords and is named by the spec, so
    two settings of one planner stand side by side; the commas inside the brackets do not
    split the planner list."""
    from baselines.nsga2 import NSGA2Policy

    res = compare("nsga2-rh,nsga2-rh[pop_size=4,n_gen=2],random[seed=7]", episodes=2,
                  env_overrides=SMALL)
    assert res.planners == ["nsga2-rh", "nsga2-rh[pop_size=4,n_gen=2]", "random[seed=7]"]
    small, = make_planners(["nsga2-rh[pop_size=4, n_gen=2]"])
    assert isinstance(small, NSGA2Policy) and small.receding
    assert (small.pop_size, small.n_gen) == (4, 2)
    assert make_planners(["random[seed=7]"])[0].seed == 7
    assert make_planners(["random[]"])[0].name == "random[]"  # named as written
    rh, = make_planners(["nsga2-rh[pop_size=4]"])
    assert rh.receding and rh.pop_size == 4


def test_planner_options_with_weights_and_keywords():
    from policies.dvin import DEFAULT_WEIGHTS
    from policies.registry import make_policy

    spec = f"dvin@{DEFAULT_WEIGHTS}[respect_action_mask=false]"
    policy = make_policy(spec)
    assert policy.name == spec and policy.config.respect_action_mask is False
    assert make_policy("nsga2[pop_size=4]", n_gen=3).n_gen == 3  # both sources merge
    with pytest.raises(ValueError, match=r"\['pop_size'\] given twice"):
        make_policy("nsga2[pop_size=4]", pop_size=5)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['pop'\]"):
        make_policy(f"dvin@{DEFAULT_WEIGHTS}[pop=1]")


def test_a_ready_policy_object_takes_no_options(monkeypatch):
    import baselines.heuristics
    from baselines.heuristics import StayPolicy

    ready = StayPolicy()
    monkeypatch.setattr(baselines.heuristics, "READY", ready, raising=False)
    for spec in ("baselines.heuristics:READY[]", "baselines.heuristics:READY[x=1]"):
        with pytest.raises(ValueError, match="ready Policy object; it takes no options"):
            make_planners([spec])
    assert make_planners(["baselines.heuristics:READY"])[0] is ready
    assert ready.name == "stay"  # not renamed by the refused specs


def test_a_planner_missing_a_required_argument_is_a_named_error(monkeypatch, tmp_path):
    """A user class that needs constructor arguments: a ValueError naming the spec and the
    argument (the CLI prints it as an error), fine once the argument is in brackets; a
    module in the working directory but not on sys.path gets a hint."""
    import baselines.heuristics
    from baselines.heuristics import StayPolicy

    class NeedsArg(StayPolicy):
        def __init__(self, model_path: str):
            super().__init__()
            self.model_path = model_path

    monkeypatch.setattr(baselines.heuristics, "NeedsArg", NeedsArg, raising=False)
    with pytest.raises(ValueError, match=r"planner 'baselines.heuristics:NeedsArg': cannot "
                       r"build it: missing a required argument: 'model_path'"):
        make_planners(["baselines.heuristics:NeedsArg"])
    built, = make_planners(["baselines.heuristics:NeedsArg[model_path=m.zip]"])
    assert built.model_path == "m.zip"

    (tmp_path / "not_on_path_mod.py").write_text("X = 1\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.path", [p for p in __import__("sys").path if p not in ("", ".")])
    with pytest.raises(ValueError, match=r"not on sys.path: run with PYTHONPATH=\."):
        make_planners(["not_on_path_mod:X"])
    with pytest.raises(ValueError, match=r"No module named 'elsewhere_mod'$"):
        make_planners(["elsewhere_mod:X"])


@pytest.mark.parametrize("spec,message", [
    ("nsga2[pop=3]", r"planner 'nsga2\[pop=3\]': unknown option\(s\) \['pop'\]; it takes"),
    ("nsga2[pop_size]", r"bad planner 'nsga2\[pop_size\]' option item 'pop_size'"),
    ("random[seed=1,seed=2]", r"'seed' given twice"),
    ("nsga2[pop_size=1]", r"NSGA2Policy pop_size must be >= 2, got 1"),
    ("stay[x=1]", r"unknown option\(s\) \['x'\]; it takes no options"),
    ("fnc-bfs@w.safetensors", r"takes no weights file"),
    ("nsga2-rh[pop=3]", r"unknown option\(s\) \['pop'\]"),  # a subclass's own signature
    ("random[seed=none]", r"planner 'random\[seed=none\]': options \{'seed': None\}"),
    ("random[seed=1.5]", r"RandomPolicy seed must be an int, got 1.5"),
    ("nsga2[n_gen=2.5]", r"NSGA2Policy n_gen must be an int, got 2.5"),
    ("nsga2[discount=nan]", r"NSGA2Policy discount must be in \[0, 1\], got nan"),
    ("nsga2[receding=1]", r"receding must be a bool, got 1"),
    ("dvin-te[lookahead=-1]", r"lookahead must be >= 0, got -1"),
    ("nsga2[pop_size=4][n_gen=2]", r"one pair of brackets at the end"),
    ("dvin[pop=1]@w.safetensors", r"one pair of brackets at the end"),
    ("nsga2[pop_size=4,random", r"a '\[' is not closed"),
    ("nsga2]x,random", r"unbalanced or nested brackets"),
    (":Foo", r"planner ':Foo': expected 'module:attribute', with both parts"),
    ("baselines.heuristics:", r"with both parts"),
])
def test_bad_planner_options_are_refused_by_name(spec, message):
    with pytest.raises(ValueError, match=message):
        make_planners(spec)  # as --planners gives it: one string


def test_write_json_roundtrip(tmp_path):
    res = compare([Counting()], episodes=2, env_overrides=SMALL)
    data = json.loads(write_json(res, tmp_path / "r.json").read_text())
    assert data["summary"][0]["em_share"] is None  # no exhaustive planner in the run
    assert (data["seed"], data["n_episodes"], data["split"], data["planners"]) == (
        res.seed, 2, res.split, ["counting"])
    assert data["env"]["grid_size"] == SMALL["grid_size"]
    assert data["summary"][0]["success_rate"] == pytest.approx(res.summary[0]["success_rate"])
    assert len(data["episodes"]) == 2
    for row, episode in zip(data["episodes"], res.episodes):  # every field, every episode
        assert row == {f: getattr(episode, f) for f in row}
        assert set(row) == {f.name for f in dataclasses.fields(episode)}


def test_cli_compare(tmp_path, capsys):
    out = tmp_path / "c.json"
    code = main(["compare", "--planners", "exhaustive,fnc-bfs", "--episodes", "2",
                 "--seed", "3", "--json", str(out), "--no-progress",
                 "--env", "max_steps=4", "--env", "grid_size=12", "--env", "n_nodes=15"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "success %" in printed and "fnc-bfs" in printed
    data = json.loads(out.read_text())
    assert data["config"]["max_steps"] == 4 and data["env"]["grid_size"] == 12


def test_cli_compare_counts_episodes_that_start_solved(capsys):
    """One line with their count instead of a warning per episode (threshold 0: all)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # none may escape
        assert main(["compare", "--no-progress", "--planners", "stay", "--episodes", "3",
                     "--env", "threshold=0", *sum((["--env", f"{k}={v}"] for k, v in
                                                   SMALL.items()), [])]) == 0
    assert "3 of 3 episodes start solved" in capsys.readouterr().out


def test_cli_compare_takes_planner_options(capsys):
    assert main(["compare", "--no-progress", "--planners", "random,random[seed=3]",
                 "--episodes", "4", "--versus", "random",
                 *sum((["--env", f"{k}={v}"] for k, v in SMALL.items()), [])]) == 0
    out = capsys.readouterr().out
    assert "random[seed=3]" in out and "paired against random" in out


@pytest.mark.parametrize("argv", [
    ["--planners", "exhaustive,bogus"],
    ["--episodes", "0"],
    ["--json", f"{__file__}/x.json"],  # a file where a folder should be
    ["--env", "bogus=1"],
    ["--env", "max_steps"],
    ["--split", "train", "--env", "split=test"],
])
def test_cli_bad_input_exit_code_2(argv, capsys):
    assert main(["compare", "--no-progress", "--episodes", "1", *argv]) == 2
    assert "error" in capsys.readouterr().err


class _CrashFirst(Policy):
    """uav_0 flies north until it leaves the map; the others stay. Answers only for the
    agents it is asked about, which must be the live ones."""

    name = "crash-first"

    def reset(self, env):
        self.env = env

    def act(self, observations, infos):
        assert set(observations) == set(self.env.agents)
        return {a: (1 if a == "uav_0" else 0) for a in observations}


def test_policies_are_asked_only_about_live_agents():
    from baselines.harness import compare

    results = compare([_CrashFirst(), "stay"], episodes=3, env_overrides={"n_agents": 2})
    assert all(e.error is None for e in results.episodes)
    assert all(e.outcome != "error" for e in results.episodes)
    # each record counts the agents that crashed, whatever the world's outcome (all three
    # time out): uav_0 leaves the map in episodes 0 and 1, not within 20 steps in 2
    assert [e.crashed_agents for e in results.episodes if e.planner == "crash-first"] == [1, 1, 0]
    assert [e.crashed_agents for e in results.episodes if e.planner == "stay"] == [0, 0, 0]


@pytest.mark.parametrize("argv, needle", [
    (["record", "--hold", "-3"], "--hold must be >= 0, got -3"),
    (["demo", "--fps", "0"], "--fps must be >= 1, got 0"),
    (["demo", "--out", f"{__file__}/x.mp4"], "a file stands where its folder should be"),
    (["plot", "value-map", "--step", "-1"], "--step must be in 0..20"),
    (["plot", "mobility", "--grid-size", "0"], "--grid-size must be >= 4, got 0"),
    (["data", "stats", "--n-steps", "-3"], "--n-steps must be >= 1, got -3"),
    (["data", "build", "--from", __file__, "--out", "tracks"], "--out 'tracks' must end in"),
    (["compare", "--threads", "0", "--episodes", "1"], "--threads must be >= 1, got 0"),
    (["data", "stats", "--solvable", "-5"], "--solvable must be >= 0, got -5"),
    (["plot", "mobility", "--tracks", __file__], "not a replay dataset"),
    (["plot", "loss", "--log", __file__], "not a training log.csv"),
    # no run yet: says where the shipped one is, a path that works from any folder
    (["plot", "loss"], f"--log {ROOT / 'docs' / 'results' / 'dvin_default_log.csv'}"),
    (["plot", "value-map", "--out", "v.txt"], "figure path 'v.txt' must end in"),
    (["plot", "mobility", "--out", "m.txt"], "figure path 'm.txt' must end in"),
    (["sweep", "--out", "s.txt", "--episodes", "1"], "figure path 's.txt' must end in"),
    (["sweep", "--threads", "0", "--episodes", "1"], "--threads must be >= 1, got 0"),
    (["train-forecast", "--seed", "-1", "--out", "f.safetensors"],
     "--seed must be in 0..18446744073709551615, got -1"),
    (["train", "--seed", str(2**64), "--out", "big"], "seed (--seed)=18446744073709551616"),
    (["sweep", "--thresholds", "0.9,1.5", "--episodes", "1"], "threshold=1.5"),
    (["compare", "--env", "continuous=no"], "continuous='no': must be True or False (true or "
                                            "false in --env)"),
    (["compare", "--env", "comm_range=5,5"], "comm_range=(5, 5): must be a finite number, not "
                                             "a tuple (in --env a comma separates"),
    (["compare", "--env", "mobility=nowhere.npz"], "no such file"),
    (["sweep", "--weights", __file__, "--csv", "sw/x.csv", "--out", "sw/x.png",
      "--episodes", "1"], "test_harness.py"),
    # the episode-seed commands word a bad --seed alike
    (["record", "--policy", "stay", "--seed", "-1", "--out", "sub/x.gif"],
     "--seed must be a non-negative int, got -1"),
    (["demo", "--seed", "-1", "--out", "sub/x.gif"], "--seed must be a non-negative int, got -1"),
    (["compare", "--planners", "stay", "--seed", "-1", "--json", "sub/x.json"],
     "--seed must be a non-negative int, got -1"),
    (["plot", "value-map", "--seed", "-1", "--out", "sub/v.png"],
     "--seed must be a non-negative int, got -1"),
])
def test_cli_errors_name_the_bad_value_before_any_work(argv, needle, capsys, tmp_path,
                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)  # default outputs would land here
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    command = " ".join(argv[:2]) if argv[0] == "plot" else argv[0]  # "plot loss", "train"
    assert err.startswith(f"uanet-swarm {command}: error: ")
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_data_build_never_replaces_the_shipped_replay_unasked(capsys):
    from uanet_swarm.mobility.replay import SHIPPED

    before = SHIPPED.stat().st_mtime_ns
    with pytest.raises(SystemExit) as stop:
        main(["data", "build", "--from", __file__])
    assert stop.value.code == 2
    assert "the following arguments are required: --out" in capsys.readouterr().err
    assert SHIPPED.stat().st_mtime_ns == before


def test_writable_path_leaves_nothing_behind(tmp_path):
    from uanet_swarm.paths import writable_path

    kept = tmp_path / "kept.json"
    kept.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(tmp_path / "target.json")  # dangling until the real write
    assert writable_path(kept) == kept and kept.read_text() == "old"
    assert writable_path(link) == link and link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json", "link.json"]
    assert writable_path(tmp_path / "a" / "b" / "c.png").parent.is_dir()  # folders made
    with pytest.raises(NotADirectoryError, match="a file stands"):
        writable_path(kept / "x.png")
    with pytest.raises(IsADirectoryError, match=re.escape(f"{str(tmp_path / 'a')!r} is a dir")):
        writable_path(tmp_path / "a")


def test_atomic_write_keeps_the_old_file_on_error_and_follows_symlinks(tmp_path):
    from uanet_swarm.paths import atomic_write

    kept = tmp_path / "kept.json"
    kept.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(kept) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert kept.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["kept.json"]
    with atomic_write(kept) as tmp:
        tmp.write_text("new")
    assert kept.read_text() == "new"
    link = tmp_path / "link.json"
    link.symlink_to(kept)
    with atomic_write(link) as tmp:
        tmp.write_text("through the link")
    assert link.is_symlink() and kept.read_text() == "through the link"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.json", "link.json"]


def test_mcnemar_is_the_exact_two_sided_binomial_test_on_discordant_episodes():
    from math import comb

    from baselines.harness import mcnemar

    a = [True] * 9 + [False] * 22 + [True] * 5 + [False] * 64
    b = [False] * 9 + [True] * 22 + [True] * 5 + [False] * 64
    won, lost, p = mcnemar(a, b)
    n, k = won + lost, min(won, lost)
    assert (won, lost) == (9, 22)
    assert p == pytest.approx(min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n))
    assert mcnemar([True, False], [True, False]) == (0, 0, 1.0)
    with pytest.raises(ValueError, match="same episodes"):
        mcnemar([True], [True, False])
    with pytest.raises(ValueError, match="one success flag per episode"):
        mcnemar(37, 58)  # counts, not per-episode outcomes


@pytest.mark.parametrize(("a", "needle"), [
    (["crash"], "'crash' (dtype <U5)"),  # an outcome string is not a success flag
    ([2], "2 (dtype int64)"),
    ([1], "1 (dtype int64)"),
    ([0.5], "0.5 (dtype float64)"),
    ([float("nan")], "nan (dtype float64)"),
    ([True, None], "None (dtype object)"),
])
def test_mcnemar_takes_bools_only(a, needle):
    from baselines.harness import mcnemar

    with pytest.raises(ValueError, match=r"mcnemar's a must be bools .*got " +
                       re.escape(needle)):
        mcnemar(a, [True] * len(a))
    with pytest.raises(ValueError, match="mcnemar's b must be bools"):
        mcnemar([False] * len(a), a)
    assert mcnemar([], []) == (0, 0, 1.0)  # no episodes: nothing to be wrong


def test_cli_compare_versus_prints_the_paired_test(capsys):
    assert main(["compare", "--no-progress", "--planners", "greedy,random,stay",
                 "--episodes", "6", "--versus", "stay", *sum((["--env", f"{k}={v}"]
                                                              for k, v in SMALL.items()), [])]) == 0
    out = capsys.readouterr().out
    assert "paired against stay" in out and "  greedy: " in out and "  stay:" not in out


def test_cli_compare_versus_takes_a_planners_spec_as_well_as_its_name(capsys):
    """A ``module:Class`` row is named by the class (``counting``); ``--versus`` also takes
    the spec as ``--planners`` wrote it, and names what it cannot find."""
    env = sum((["--env", f"{k}={v}"] for k, v in SMALL.items()), [])
    for versus in ("tests.test_harness:Counting", "counting"):
        assert main(["compare", "--no-progress", "--planners",
                     "greedy, tests.test_harness:Counting", "--episodes", "3",
                     "--versus", versus, *env]) == 0
        out = capsys.readouterr().out
        assert "paired against counting" in out and "  greedy: " in out
    assert main(["compare", "--no-progress", "--planners", "greedy,stay", "--episodes", "3",
                 "--versus", "tests.test_harness:Counting", *env]) == 2
    assert ("--versus 'tests.test_harness:Counting' is not among the --planners "
            "['greedy', 'stay']") in capsys.readouterr().err


def test_cli_ctrl_c_and_os_errors_are_one_line(tmp_path, monkeypatch, capsys):
    """Ctrl-C: exit 130 and one line, no traceback, no JSON left; an OS error as the
    system words it reads 'PATH': reason."""
    import baselines.harness

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(baselines.harness, "compare", interrupted)
    out = tmp_path / "table.json"
    assert main(["compare", "--no-progress", "--planners", "stay", "--episodes", "2",
                 "--json", str(out)]) == 130
    assert capsys.readouterr().err == "uanet-swarm compare: interrupted\n"
    assert not out.exists()
    missing = tmp_path / "absent.json.gz"
    assert main(["data", "build", "--from", str(missing), "--out", str(tmp_path / "t.npz")]) == 2
    assert capsys.readouterr().err == (f"uanet-swarm data: error: {str(missing)!r}: "
                                       "No such file or directory\n")


def test_cli_refused_or_interrupted_commands_leave_no_empty_folder(tmp_path, monkeypatch,
                                                                   capsys):
    """Outputs are checked (their folders made) before any work; when a later check fails
    or Ctrl-C stops the run, the folders still empty are removed again."""
    import baselines.harness

    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    assert main(["compare", "--no-progress", "--planners", "greedy", "--episodes", "1",
                 "--json", str(tmp_path / "nd" / "a" / "x.json"),
                 "--env", f"mobility={bad}"]) == 2
    assert "not a replay dataset" in capsys.readouterr().err
    assert not (tmp_path / "nd").exists()
    assert main(["sweep", "--thresholds", "1.0", "--comm-ranges", "6", "--episodes", "1",
                 "--csv", str(bad / "a.csv"), "--out", str(tmp_path / "q" / "a.png")]) == 2
    assert "a file stands where its folder should be" in capsys.readouterr().err
    assert not (tmp_path / "q").exists()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(baselines.harness, "compare", interrupted)
    (tmp_path / "kept").mkdir()
    assert main(["compare", "--no-progress", "--planners", "stay", "--episodes", "2",
                 "--json", str(tmp_path / "kept" / "new" / "x.json")]) == 130
    assert (tmp_path / "kept").is_dir() and not (tmp_path / "kept" / "new").exists()


def test_compare_stopped_mid_run_leaves_no_empty_json_folder(tmp_path):
    def stop(n):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        compare("stay", 2, env_overrides=SMALL, progress=stop,
                json_path=tmp_path / "new" / "a" / "x.json")
    assert list(tmp_path.iterdir()) == []
    compare("stay", 1, env_overrides=SMALL, json_path=tmp_path / "new" / "a" / "x.json")
    assert (tmp_path / "new" / "a" / "x.json").is_file()  # the control


def test_cli_a_closed_output_pipe_ends_quietly(monkeypatch, capsys):
    """``uanet-swarm ... | head``: the reader going away is exit 141 (as SIGPIPE), with no
    error line and no traceback."""
    import uanet_swarm.commands.compare as compare_command

    def closed(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(compare_command, "run", closed)
    assert main(["compare", "--planners", "stay", "--episodes", "1"]) == 141
    assert capsys.readouterr().err == ""


def test_cli_compare_exits_1_when_a_run_ended_in_an_error(tmp_path, monkeypatch, capsys):
    """The table and JSON are still written; the exit status tells a CI job."""
    (tmp_path / "failing_planner.py").write_text(
        "from policies import Policy\n"
        "class Raises(Policy):\n"
        "    def act(self, observations, infos):\n"
        "        raise RuntimeError('planner exploded')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "c.json"
    assert main(["compare", "--no-progress", "--planners", "failing_planner:Raises,stay",
                 "--episodes", "2", "--json", str(out),
                 *sum((["--env", f"{k}={v}"] for k, v in SMALL.items()), [])]) == 1
    captured = capsys.readouterr()
    assert "planner exploded" in captured.out
    assert "2 of 4 runs ended in an error" in captured.err
    assert [e["outcome"] for e in json.loads(out.read_text())["episodes"]].count("error") == 2


def test_compare_takes_functions_and_names_a_class_or_a_non_planner():
    def stays(observations):
        return {a: 0 for a in observations}

    res = compare([stays, "stay"], episodes=2, env_overrides=SMALL)
    rows = {r["planner"]: r for r in res.summary}
    assert rows["stays"]["success_rate"] == rows["stay"]["success_rate"]
    assert rows["stays"]["errors"] == 0
    with pytest.raises(ValueError, match=r"planner Counting is a class: pass an instance "
                                         r"\(Counting\(\)\)"):
        compare([Counting, "stay"], episodes=1, env_overrides=SMALL)
    with pytest.raises(ValueError, match="planner 42: cannot make a policy from int"):
        compare([42], episodes=1, env_overrides=SMALL)


@pytest.mark.parametrize(("name", "target", "match"), [
    ("greedy", "tests.test_harness:Counting", "'greedy' is a built-in planner"),
    ("exhaustive", "tests.test_harness:Counting", "'exhaustive' is a built-in planner"),
    ("a,b", "tests.test_harness:Counting", "got 'a,b'"),
    ("x[1]", "tests.test_harness:Counting", r"got 'x\[1\]'"),
    ("", "tests.test_harness:Counting", "got ''"),
    ("my planner", "tests.test_harness:Counting", "got 'my planner'"),
    ("mine", Counting, "must be a 'module:attribute' string, got <class"),
    ("mine", "tests.test_harness:", "got 'tests.test_harness:'"),
])
def test_register_policy_refuses_built_in_and_unreadable_names(name, target, match):
    from policies.registry import available_policies, register_policy

    before = available_policies()
    with pytest.raises(ValueError, match=match):
        register_policy(name, target)
    assert available_policies() == before


def test_a_registered_name_is_a_planner():
    from policies.registry import _BUILTINS, register_policy

    try:
        register_policy("counting-mine", "tests.test_harness:Counting")
        register_policy("counting-mine", "tests.test_harness:Counting")  # yours: replaced
        # the table, --versus and successes() know it by the name it was registered as
        assert [p.name for p in make_planners("counting-mine,stay")] == ["counting-mine",
                                                                          "stay"]
        assert [p.name for p in make_planners("counting-mine,tests.test_harness:Counting")
                ] == ["counting-mine", "counting"]
    finally:
        _BUILTINS.pop("counting-mine", None)


def test_a_spec_that_gives_no_planner_names_its_type(tmp_path, monkeypatch):
    (tmp_path / "not_a_planner.py").write_text("class Thing:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ValueError, match="planner 'not_a_planner:Thing' gave a Thing, which "
                                         "is neither a Policy"):
        make_planners("not_a_planner:Thing")


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--thresholds", "0.8,,1", "an empty item in '0.8,,1'"),
    ("--thresholds", "0.9,", "an empty item in '0.9,'"),
    ("--comm-ranges", "6,6", "6.0 given twice in '6,6'"),
    ("--comm-ranges", "", "expected at least one number"),
    ("--thresholds", "0.8,x", "expected comma-separated numbers, got '0.8,x'")])
def test_sweep_refuses_a_typo_in_its_lists(flag, value, message, capsys):
    """A stray comma or a repeated value in sweep's grid is a typo, refused by name."""
    with pytest.raises(SystemExit) as stop:
        main(["sweep", flag, value, "--episodes", "1"])
    assert stop.value.code == 2 and message in capsys.readouterr().err


def test_the_table_footer_counts_in_words_and_stars_only_a_privileged_row():
    one = format_table(compare(["greedy"], episodes=1, seed=5, env_overrides=SMALL))
    assert one.splitlines()[-1] == "1 episode, seed 5 (test split)"
    two = format_table(compare(["greedy", "exhaustive"], episodes=2, seed=5,
                               env_overrides=SMALL)).splitlines()
    assert two[-1] == ("2 episodes, seeds 5..6 (test split); * = privileged (knows the "
                       "replay's future)")
    assert any(line.startswith("exhaustive *") for line in two)


@pytest.mark.parametrize(("overrides", "exact"), [
    ({}, True), ({"n_agents": 2}, True), ({"n_agents": 3}, False),
    ({"n_agents": 2, "agent_collision": "block"}, False)])
def test_the_table_says_when_exhaustive_is_no_joint_optimum(overrides, exact):
    """With 3+ agents or under "block" the exhaustive row is best-response rounds, and
    the table says '% of EM' is relative to it; its plans then say exact=False."""
    from baselines.exhaustive import is_exact, optimal_plans
    from uanet_swarm import EnvConfig, World

    env = {**SMALL, "max_steps": 4, **overrides}
    table = format_table(compare(["stay", "exhaustive"], episodes=1, env_overrides=env))
    assert ("plans by best-response rounds here" in table) is not exact
    config = EnvConfig(**env, split="test")
    assert is_exact(config) is exact
    assert all(p.exact is exact for p in optimal_plans(World.from_seeds(config, range(3)))
               if len(p.actions))


class CrashAtOnce(Policy):
    """Takes a move the action mask forbids (off the map or onto an obstacle) at once."""

    name = "crash-at-once"

    def act(self, observations, infos):
        out = {}
        for agent, obs in observations.items():
            forbidden = [a for a, ok in enumerate(obs["action_mask"]) if not ok]
            out[agent] = forbidden[0] if forbidden else 1
        return out


def test_episode_records_success_step_and_the_peak_of_steps_with_an_agent_alive():
    """``success_step`` is the step the threshold was reached (the last one, without
    continuous mode); an episode whose only agent crashed on its first step had no step
    with an agent alive, so its peak FNC is the initial one."""
    res = compare(["exhaustive", "stay"], 10, seed=0)
    won = [e for e in res.episodes if e.outcome == "success"]
    assert len(won) >= 3 and all(e.success_step == e.steps for e in won)
    assert all(e.success_step is None for e in res.episodes if e.outcome != "success")
    res = compare([CrashAtOnce()], 40, seed=0)
    at_once = [e for e in res.episodes if e.outcome == "crash" and e.steps == 1]
    assert len(at_once) >= 5
    assert all(e.peak_fnc == e.initial_fnc for e in at_once)


def test_em_share_is_none_when_the_oracle_never_succeeds():
    res = compare(["exhaustive", "stay"], 2, seed=1, env_overrides={**SMALL, "max_steps": 1})
    assert res.summary[0]["successes"] == 0
    assert [row["em_share"] for row in res.summary] == [None, None]


def test_json_records_write_non_finite_numbers_as_null():
    """The JSON file is strict JSON (no NaN or Infinity tokens): a value that is not a
    finite number is written as null, numpy scalars as plain numbers."""
    import math

    import numpy as np

    from baselines.harness import _jsonable

    record = {"fnc": math.nan, "ms": np.float32(np.inf), "steps": np.int64(3),
              "peak": [0.5, -math.inf], 7: "seven"}
    text = json.dumps(_jsonable(record), allow_nan=False)
    assert json.loads(text) == {"fnc": None, "ms": None, "steps": 3, "peak": [0.5, None],
                                "7": "seven"}


def test_cli_sweep_refuses_no_episodes_before_any_work(tmp_path, capsys):
    assert main(["sweep", "--episodes", "0", "--thresholds", "1.0", "--comm-ranges", "6",
                 "--csv", str(tmp_path / "s.csv"), "--out", str(tmp_path / "s.png")]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    same = str(tmp_path / "out" / "s.png")  # the figure would replace the CSV
    assert main(["sweep", "--episodes", "1", "--thresholds", "1.0", "--comm-ranges", "6",
                 "--csv", same, "--out", str(tmp_path / "out" / "." / "s.png")]) == 2
    assert "is the figure's path" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_cli_defaults_are_the_documented_ones():
    """compare plays 100 episodes; sweep's grid is thresholds 0.6-1.0 by ranges 4-8;
    plot reward draws mean_reward with the held-out eval_mean_reward; record plays random;
    train's prior discount is 0.7, or 0.99 for the time-expanded module."""
    from uanet_swarm.cli import build_parser
    from uanet_swarm.commands.train import _config

    parser = build_parser()
    assert parser.parse_args(["compare"]).episodes == 100
    sweep = parser.parse_args(["sweep"])
    assert sweep.comm_ranges == [4.0, 5.0, 6.0, 7.0, 8.0]
    assert sweep.thresholds == [0.6, 0.7, 0.8, 0.9, 1.0]
    reward = parser.parse_args(["plot", "reward"])
    assert (reward.column, reward.eval_column, reward.out) == (
        "mean_reward", "eval_mean_reward", "figures/fig7_reward.png")
    assert parser.parse_args(["record"]).policy == "random"
    assert _config(parser.parse_args(["train"])).dvin.prior_discount == 0.7
    assert _config(parser.parse_args(["train", "--fnc-field", "--time-expanded",
                                      "--lookahead", "1-4"])).dvin.prior_discount == 0.99


def test_cli_sweep_plays_the_seeds_from_first_seed(tmp_path, monkeypatch):
    import policies.train as train_module

    seen = []

    def evaluation(policy, config, seeds, batch_worlds=100):
        seen.append(list(seeds))
        return train_module.Evaluation(0.5, -0.5, 3.0, {"timeout": 3}, [False] * 3)

    monkeypatch.setattr(train_module, "evaluate", evaluation)
    assert main(["sweep", "--first-seed", "7", "--episodes", "3", "--thresholds", "0.9",
                 "--comm-ranges", "5", "--csv", str(tmp_path / "s.csv"),
                 "--out", str(tmp_path / "s.png")]) == 0
    assert seen == [[7, 8, 9]]


def test_cli_demo_and_record_pass_their_video_options(tmp_path, monkeypatch):
    """demo plays the test split and holds its last frame for --fps frames; record
    --no-field leaves the FNC field out of the frames."""
    import uanet_swarm.video as video

    calls = []

    class Stop(Exception):
        pass

    def record_episode(env, policy, out, seed=0, fps=4, hold_last=0, show_field=True):
        calls.append(dict(split=dict(env)["split"], fps=fps, hold=hold_last, field=show_field))
        raise Stop

    monkeypatch.setattr(video, "record_episode", record_episode)
    out = str(tmp_path / "x.gif")
    for argv in (["demo", "--policy", "random", "--fps", "5", "--out", out],
                 ["record", "--no-field", "--out", out], ["record", "--out", out]):
        with pytest.raises(Stop):
            main(argv)
    demo, no_field, with_field = calls
    assert demo == dict(split="test", fps=5, hold=5, field=True)
    assert no_field["field"] is False and with_field["field"] is True


def test_episode_summary_counts_the_steps_at_threshold(capsys):
    from uanet_swarm.commands.record import print_summary

    print_summary(dict(
        policy="p", seed=0, split="test", threshold=0.9, outcome="success", steps=5,
        initial_fnc=0.5, fnc=0.9, fnc_per_step=[0.5, 0.6, 0.7, 0.8, 0.85, 0.9], steps_above=2,
        decision_time_s=0.01, decision_time_per_step_s=0.002, decision_time_first_s=0.005,
        decision_time_median_s=0.001, path="x.mp4", frames=6))
    out = capsys.readouterr().out
    assert "at threshold:  2 of 5 steps (FNC >= 0.90)\n" in out
    assert "FNC by step:   start 0.500, then 0.600 0.700 0.800 0.850 0.900" in out


def test_cli_train_forecast_takes_a_whole_episode_of_steps(tmp_path, monkeypatch):
    import policies.train as train_module

    class Reached(Exception):
        pass

    def train_relay_forecast(*args, **kwargs):
        assert (kwargs["progress"], kwargs["echo"]) == (False, True)  # no bar, the lines
        raise Reached

    monkeypatch.setattr(train_module, "train_relay_forecast", train_relay_forecast)
    with pytest.raises(Reached):
        main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--steps", "20",
              "--no-progress"])
    assert main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--steps",
                 "21", "--no-progress"]) == 2
    # the episode's steps, not a fixed 20: a longer episode takes more
    with pytest.raises(Reached):
        main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--steps", "30",
              "--env", "max_steps=40", "--no-progress"])
    assert main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--steps", "6",
                 "--env", "max_steps=5", "--no-progress"]) == 2
    assert main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--steps", "0",
                 "--no-progress"]) == 2


class _QuitsAfterThreeSteps(Policy):
    """Stays three steps, then flies north until it leaves the map."""

    name = "quits-after-three-steps"

    def act(self, observations, infos):
        return {a: (0 if infos[a]["step"] < 3 else 1) for a in observations}


def test_continuous_mode_reports_the_share_of_steps_at_threshold():
    """In continuous mode success only says "at the threshold once"; each record counts
    the steps that ended at/above it (here counted again by hand from the env's FNC), the
    summary averages their share of the episode's max_steps (an episode cut short by a
    crash counts its missing steps as not at the threshold: ending early is no gain), and
    the table shows it. Without continuous mode the count is 0 or 1 and the table has no
    such column."""
    settings = {**SMALL, "continuous": True, "threshold": 0.6, "max_steps": 8}
    res = compare(["stay", "greedy", _QuitsAfterThreeSteps()], 6, seed=0,
                  env_overrides=settings)
    env = UanetParallelEnv(**settings, split="test")
    for record in res.episodes:
        if record.planner != "stay":
            continue
        env.reset(seed=record.seed)
        above = 0
        while env.agents:
            _, _, _, _, infos = env.step({a: 0 for a in env.agents})
            above += infos["uav_0"]["fnc"] >= 0.6 - 1e-9
        assert record.steps_above == above
    counts = [e.steps_above for e in res.by_planner("stay")]
    assert 0 < sum(counts) and max(counts) > 1  # more than one step counts here
    share = np.mean([100 * e.steps_above / 8 for e in res.by_planner("stay")])
    assert res.summary[0]["mean_share_above"] == pytest.approx(share)
    crashing = res.by_planner("quits-after-three-steps")
    assert any(e.crashed_agents and 0 < e.steps_above < e.steps < 8 for e in crashing)
    assert res.summary[2]["mean_share_above"] == pytest.approx(
        np.mean([100 * e.steps_above / 8 for e in crashing]))
    table = format_table(res)
    assert "steps at threshold %" in table.splitlines()[0]
    assert f"{share:.1f}" in table.splitlines()[2]
    assert "continuous mode: success = at the threshold at least once" in table
    plain = compare(["stay"], 6, seed=0, env_overrides={**SMALL, "threshold": 0.6})
    assert all(e.steps_above == (e.outcome == "success") for e in plain.episodes)
    assert "steps at threshold" not in format_table(plain)


def test_paired_steps_at_threshold_are_a_sign_test_printed_in_continuous_mode_only():
    """``paired_steps_above``: the episodes where one planner spent more steps at the
    threshold than the other, fewer, and the exact two-sided sign test on them, counted
    here again by hand; ``format_paired`` prints it in continuous mode only."""
    from scipy.stats import binomtest

    from baselines.harness import format_paired

    settings = {**SMALL, "continuous": True, "threshold": 0.6, "max_steps": 8}
    res = compare(["stay", "greedy"], 12, seed=0, env_overrides=settings)
    stay = [e.steps_above for e in sorted(res.by_planner("stay"), key=lambda e: e.index)]
    greedy = [e.steps_above for e in sorted(res.by_planner("greedy"), key=lambda e: e.index)]
    assert res.steps_above("stay").tolist() == stay
    more = sum(g > s for g, s in zip(greedy, stay))
    fewer = sum(g < s for g, s in zip(greedy, stay))
    assert more + fewer > 0
    assert res.paired_steps_above("greedy", "stay") == (
        more, fewer, pytest.approx(binomtest(more, more + fewer).pvalue))
    text = format_paired(res, "stay")
    assert f"  greedy: {more} : {fewer}, p = " in text.split("steps at threshold")[1]
    with pytest.raises(ValueError, match="no planner 'nope'"):
        res.steps_above("nope")
    plain = compare(["stay", "greedy"], 3, seed=0, env_overrides=SMALL)
    assert "steps at threshold" not in format_paired(plain, "stay")
