"""The PettingZoo environment: API conformance, dynamics and rewards, seeding, bad input."""

from __future__ import annotations

import copy
import json
import math
import pickle
import re
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

import uanet_swarm
from uanet_swarm import EnvConfig, Episode, World, network_connectivity
from uanet_swarm.core import ACTION_DELTAS
from uanet_swarm.mobility import MobilityEpisode


def test_parallel_api():
    parallel_api_test(uanet_swarm.parallel_env(), num_cycles=200)


# api_test's advice for Box observations: ours is a Dict with the action mask, the
# convention PettingZoo's own masked environments follow
@pytest.mark.filterwarnings("ignore:Observation space for each agent probably should be")
@pytest.mark.filterwarnings("ignore:Observation is not a NumPy array")
def test_aec_api():
    api_test(uanet_swarm.env(), num_cycles=200)


def test_multi_agent_api_with_all_options():
    env = uanet_swarm.parallel_env(n_agents=4, agent_collision="block", history=2,
                                   fnc_field_channel=True, lookahead=(1, 3), max_steps=15)
    parallel_api_test(env, num_cycles=200)


def test_metadata_and_spaces():
    env = uanet_swarm.parallel_env()
    assert env.metadata["name"] and env.metadata["is_parallelizable"]
    assert env.metadata["render_modes"] == ["human", "rgb_array"]
    space = env.observation_space("uav_0")
    assert space["observation"].shape == (4, 32, 32)
    assert space["observation"].dtype == np.float32
    assert space["action_mask"].dtype == np.int8
    assert env.action_space("uav_0").n == 9


def rollout(env, seed, steps, action_seed=0, start=None):
    """(obs, rewards, infos) over several episodes with seeded random legal actions; from
    ``reset(seed=seed)``, or (``start``: the running agents' observations) from where the
    env is."""
    rng = np.random.default_rng(action_seed)
    trace = []
    obs, infos = env.reset(seed=seed) if start is None else (start, None)
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            trace.append(("reset", obs, infos))
            continue
        actions = {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"])))
                   for a in env.agents}
        obs, rew, term, trunc, infos = env.step(actions)
        trace.append((obs, rew, term, trunc, infos))
    return trace


def assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("config", [{}, {"n_agents": 3, "history": 1}, {"continuous": True}])
def test_seeded_runs_are_reproducible_over_many_steps(config):
    # pettingzoo's parallel_seed_test stops after one step; this runs several episodes.
    a = rollout(uanet_swarm.parallel_env(**config), seed=7, steps=120)
    b = rollout(uanet_swarm.parallel_env(**config), seed=7, steps=120)
    assert_same(a, b)
    c = rollout(uanet_swarm.parallel_env(**config), seed=8, steps=120)
    with pytest.raises(AssertionError):
        assert_same(a, c)


def test_reset_with_same_seed_replays_the_same_episode():
    env = uanet_swarm.parallel_env()
    obs1, _ = env.reset(seed=3)
    traj1 = env.world.trajectories.copy()
    env.reset(seed=4)
    obs2, _ = env.reset(seed=3)
    assert np.array_equal(obs1["uav_0"]["observation"], obs2["uav_0"]["observation"])
    assert np.array_equal(traj1, env.world.trajectories)


def test_pickle_copy_keeps_config_and_behaviour():
    env = uanet_swarm.parallel_env(n_agents=2, grid_size=20)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.config == env.config
    assert_same(rollout(env, seed=4, steps=30), rollout(clone, seed=4, steps=30))


def test_copies_keep_a_mobility_object_of_their_own_config():
    """An env built on a Mobility object: a deepcopy shares it (config included), a
    pickled copy carries its own, and both play the same episodes."""
    from uanet_swarm.mobility import SyntheticMobility

    source = SyntheticMobility()
    env = uanet_swarm.parallel_env(mobility=source, grid_size=20)
    twin = copy.deepcopy(env)
    assert twin.mobility is source and twin.config.mobility is source
    clone = pickle.loads(pickle.dumps(env))
    assert clone.mobility is clone.config.mobility and clone.mobility is not source
    assert_same(rollout(env, seed=2, steps=25), rollout(clone, seed=2, steps=25))
    assert_same(rollout(twin, seed=2, steps=25), rollout(clone, seed=2, steps=25))


@pytest.mark.parametrize(("how", "render_mode"), [("deepcopy", None),
                                                  ("deepcopy", "rgb_array"),
                                                  ("pickle", "rgb_array")])
def test_a_copy_mid_episode_is_an_independent_copy(how, render_mode):
    """A copy (copy.deepcopy or pickle) of a running env is the same episode at the same
    step, with its own world and seed stream: the copy played to the end and on through
    seedless resets gives what the original gives afterwards (so stepping it moved
    nothing of the original), and a copy of a drawing env draws its own frames."""
    env = uanet_swarm.parallel_env(n_agents=2, grid_size=20, render_mode=render_mode)
    rollout(env, seed=4, steps=5)
    if render_mode:
        env.render()
    if how == "deepcopy":
        twin, world = copy.deepcopy((env, env.world))
        assert world is twin.world and twin.episode is twin.world.episodes[0]
        assert twin.mobility is env.mobility  # read-only: shared
    else:
        twin = pickle.loads(pickle.dumps(env))
        assert twin.mobility is env.mobility  # "paris" resolved again: the cached source
    assert twin.world is not env.world and twin.agents == env.agents
    if render_mode:
        assert twin._renderer is None
        np.testing.assert_array_equal(twin.render(), env.render())
    obs = {a: {"action_mask": env.world.action_mask()[0, env._index[a]]} for a in env.agents}
    assert_same(rollout(twin, None, 40, action_seed=1, start=obs),
                rollout(env, None, 40, action_seed=1, start=obs))
    env.close(), twin.close()


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_aec_copy_mid_episode_steps_as_the_original(how):
    """The AEC env's copy (wrappers and all) carries on the same turn order and episode."""
    aec = uanet_swarm.env(n_agents=2, grid_size=20)
    aec.reset(seed=7)
    for _ in range(3):
        aec.step(0)
    twin = copy.deepcopy(aec) if how == "deepcopy" else pickle.loads(pickle.dumps(aec))

    def play(e):
        trace = []
        for agent in e.agent_iter(max_iter=60):
            obs, reward, term, trunc, info = e.last()
            trace.append((agent, obs, reward, term, trunc, info))
            e.step(None if term or trunc else int(np.flatnonzero(obs["action_mask"])[0]))
        return trace

    assert_same(play(twin), play(aec))


def test_scenarios_are_well_formed():
    cfg = EnvConfig()
    world = World.from_seeds(cfg, range(40))
    g = cfg.grid_size
    for b in range(world.batch_size):
        traj = world.trajectories[b]
        assert traj.min() >= 0 and traj.max() < g
        used = np.zeros((g, g), bool)
        used[traj[..., 0].ravel(), traj[..., 1].ravel()] = True
        assert not np.any(world.obstacles[b] & used)  # obstacles off every replayed cell
        start = world.agent_pos[b, 0]
        assert not world.obstacles[b, start[0], start[1]]
        assert world.fnc[b] < cfg.threshold  # no trivial episodes
    assert 0.02 < world.obstacles.mean() < 0.08


def test_an_episode_no_draw_can_start_unsolved_warns():
    """threshold 0: every draw meets it, so after max_reset_tries the episode starts solved,
    says so, and its first step succeeds whatever the agent does."""
    small = {"grid_size": 12, "n_nodes": 15, "max_steps": 5, "comm_range": 3.5}
    cfg = EnvConfig(threshold=0.0, max_reset_tries=3, **small)
    with pytest.warns(uanet_swarm.StartsSolvedWarning,
                      match=r"starts solved: no draw in max_reset_tries=3 gave FNC at t = 0 "
                            r"below threshold=0.0") as caught:
        episode = uanet_swarm.generate_episode(cfg, 7)
    warning = caught[0].message
    assert (warning.seed, warning.fnc) == (7, episode.initial_fnc)  # which episode, how
    env = uanet_swarm.parallel_env(threshold=0.0, max_reset_tries=3, **small)
    env.reset(options={"episode": episode})
    _, rewards, terms, _, infos = env.step({"uav_0": 0})
    assert rewards == {"uav_0": 1.0} and terms["uav_0"] and infos["uav_0"]["outcome"] == "success"
    # with a link model of its own, the warning names it, not the unused comm_range
    from uanet_swarm.connectivity import LogDistanceLinks

    links = LogDistanceLinks(exponent=2.5)
    with pytest.warns(uanet_swarm.StartsSolvedWarning) as caught:
        uanet_swarm.generate_episode(replace(cfg, links=links), 7)
    assert f"(links={links!r}, n_nodes=15" in str(caught[0].message)
    assert "comm_range" not in str(caught[0].message)

    class Plain:  # object's repr (an address): named by its type, so one per setting
        max_range = 3.5

        def linked(self, d2):
            return d2 <= 12

    class Long(Plain):
        def __repr__(self):
            return "Long(" + ", ".join(map(str, range(20000))) + ")"

    for model, name in ((Plain(), "links=<Plain>, n_nodes"), (Long(), "...) (Long), n_nodes")):
        with pytest.warns(uanet_swarm.StartsSolvedWarning) as caught:
            uanet_swarm.generate_episode(replace(cfg, links=model), 7)
        message = str(caught[0].message)
        assert name in message and len(message) < 400


def test_state_is_the_whole_swarm_for_a_centralised_critic():
    """state(): obstacles, replayed nodes and each live agent's cell, read back from the
    episode's own arrays; a crashed agent's channel empties."""
    env = uanet_swarm.parallel_env(n_agents=2)
    for seed in range(30):  # an episode where uav_0 can crash at once
        obs, _ = env.reset(seed=seed)
        if not obs["uav_0"]["action_mask"].all():
            break
    assert env.state_channels == ["obstacles", "replayed", "uav_0", "uav_1"]
    episode = env.episode
    for t in range(3):
        state = env.state()
        assert env.state_space.contains(state)
        np.testing.assert_array_equal(state[0], episode.obstacles)
        replayed = np.zeros_like(episode.obstacles)
        cells = episode.mobility.positions[t]
        replayed[cells[:, 0], cells[:, 1]] = True
        np.testing.assert_array_equal(state[1], replayed)
        for i, agent in enumerate(env.possible_agents):
            expected = np.zeros_like(episode.obstacles)
            if agent in env.agents:
                r, c = env.world.agent_pos[0, i]
                expected[r, c] = True
            np.testing.assert_array_equal(state[2 + i], expected)
        blunder = int(np.flatnonzero(obs["uav_0"]["action_mask"] == 0)[0]) if t == 0 else 0
        actions = {a: (blunder if a == "uav_0" else 0) for a in env.agents}
        obs, *_ = env.step(actions)
    assert "uav_0" not in env.agents and not env.state()[2].any()


def test_test_split_differs_from_train():
    train = World.from_seeds(EnvConfig(split="train"), range(20))
    test = World.from_seeds(EnvConfig(split="test"), range(20))
    for b in range(20):
        assert not np.array_equal(train.trajectories[b], test.trajectories[b])


def test_nodes_stay_in_the_map_every_step():
    env = uanet_swarm.parallel_env(n_agents=5, max_steps=40)
    rng = np.random.default_rng(0)
    for seed in range(5):
        env.reset(seed=seed)
        while env.agents:
            env.step({a: int(rng.integers(9)) for a in env.agents})
            pos = env.world.node_positions()
            assert pos.min() >= 0 and pos.max() < 32


def hand_episode(nodes_t: np.ndarray, *starts, obstacles=(), g=10, seed=0) -> Episode:
    """An episode whose replayed nodes follow ``nodes_t`` (T+1, m, 2); one agent per start."""
    obst = np.zeros((g, g), bool)
    for r, c in obstacles:
        obst[r, c] = True
    mob = MobilityEpisode(np.asarray(nodes_t, np.int16), np.zeros(nodes_t.shape[1], np.int8))
    return Episode(seed, mob, obst, np.array(starts, np.int16), 0.0)


def small_env(**config):
    base = dict(n_nodes=3, grid_size=10, comm_range=2.0, max_steps=4)
    return uanet_swarm.parallel_env(**{**base, **config})


def test_rewards_success_step_and_crash():
    # Two static nodes 4 cells apart; a relay in the middle connects them.
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env = small_env()
    env.reset(options={"episode": hand_episode(nodes, (8, 3))})
    _, rew, term, trunc, info = env.step({"uav_0": 1})  # N to (7, 3): not yet
    assert rew["uav_0"] == pytest.approx(-0.05) and not term["uav_0"]
    assert info["uav_0"]["outcome"] == "running"
    _, rew, term, trunc, info = env.step({"uav_0": 1})  # (6, 3): 2.24 from both, no link
    assert rew["uav_0"] == pytest.approx(-0.05) and not term["uav_0"] and not trunc["uav_0"]
    assert info["uav_0"]["fnc"] == 0.0
    _, rew, term, trunc, info = env.step({"uav_0": 1})  # (5, 3): links both -> FNC 1
    assert info["uav_0"]["fnc"] == 1.0
    assert rew["uav_0"] == 1.0 and term["uav_0"] and info["uav_0"]["outcome"] == "success"
    assert env.agents == []

    env.reset(options={"episode": hand_episode(nodes, (9, 3))})
    _, rew, term, _, info = env.step({"uav_0": 5})  # S: off the map
    assert rew["uav_0"] == -1.0 and term["uav_0"] and info["uav_0"]["outcome"] == "crash"
    assert env.world.agent_pos[0, 0].tolist() == [9, 3]  # a node never leaves the map

    obs, _ = env.reset(options={"episode": hand_episode(nodes, (8, 3), obstacles=[(7, 3)])})
    assert obs["uav_0"]["action_mask"][1] == 0  # the mask forbids moving onto it
    _, rew, term, _, info = env.step({"uav_0": 1})
    assert rew["uav_0"] == -1.0 and info["uav_0"]["outcome"] == "crash"


def test_each_reward_is_paid_as_configured():
    """The success, step and crash rewards come out exactly as set (0.3 was once
    0.30000000000000004: reward_step + (reward_success - reward_step))."""
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    rewards = dict(reward_success=0.3, reward_step=-0.1, reward_crash=-0.7)
    env = small_env(**rewards)
    env.reset(options={"episode": hand_episode(nodes, (7, 3))})
    assert env.step({"uav_0": 1})[1]["uav_0"] == -0.1  # to (6, 3): not yet
    assert env.step({"uav_0": 1})[1]["uav_0"] == 0.3  # to (5, 3): success
    env.reset(options={"episode": hand_episode(nodes, (9, 3))})
    assert env.step({"uav_0": 5})[1]["uav_0"] == -0.7  # off the map
    env = small_env(reward_step=0, reward_success=0.5, reward_crash=-0.5)  # an int step
    env.reset(options={"episode": hand_episode(nodes, (7, 3))})
    assert env.step({"uav_0": 1})[1]["uav_0"] == 0
    assert env.step({"uav_0": 1})[1]["uav_0"] == 0.5
    env.reset(options={"episode": hand_episode(nodes, (9, 3))})
    assert env.step({"uav_0": 5})[1]["uav_0"] == -0.5


def _reference_step(world: World, state: dict, actions: np.ndarray) -> dict:
    """One step of every world by the rules as documented, agent by agent, with
    networkx for the connectivity: the reference for ``World.step``'s kernels."""
    import networkx as nx

    cfg, g = world.config, world.config.grid_size
    b, k = actions.shape
    t = state["t"] + 1
    out = {key: np.copy(value) for key, value in state.items() if key != "t"}
    out["t"] = t
    out["rewards"] = np.zeros((b, k))
    out["terminated"] = np.zeros((b, k), bool)
    out["truncated"] = np.zeros((b, k), bool)
    for w in range(b):
        if state["done"][w]:
            continue
        live, crash = np.zeros(k, bool), np.zeros(k, bool)
        for a in range(k):
            if not state["alive"][w, a]:
                continue
            row, col = (int(v) for v in state["pos"][w, a] + ACTION_DELTAS[actions[w, a]])
            if 0 <= row < g and 0 <= col < g:
                out["pos"][w, a] = row, col
                crash[a] = world.obstacles[w, row, col]
            else:
                crash[a] = True  # off the map: the agent stays on its cell
            live[a] = not crash[a]
        out["alive"][w] &= ~crash
        nodes = [tuple(p) for p in out["pos"][w, out["alive"][w]]]
        nodes += [tuple(p) for p in world.trajectories[w, t]]
        graph = nx.Graph()
        graph.add_nodes_from(range(len(nodes)))
        graph.add_edges_from((i, j) for i in range(len(nodes)) for j in range(i)
                             if math.dist(nodes[i], nodes[j]) <= cfg.comm_range)
        n = len(nodes)
        fnc = 1.0 if n <= 1 else sum(len(nx.node_connected_component(graph, i)) - 1
                                     for i in range(n)) / (n * (n - 1))
        reached = fnc >= cfg.threshold - 1e-9 and out["alive"][w].any()
        out["fnc"][w] = fnc
        out["steps_above"][w] += reached
        out["success"][w] |= reached
        for a in range(k):
            won = live[a] and reached
            out["rewards"][w, a] = (cfg.reward_crash if crash[a] else cfg.reward_success
                                    if won else cfg.reward_step if live[a] else 0.0)
            out["terminated"][w, a] = crash[a] or (won and not cfg.continuous)
            out["truncated"][w, a] = (t == cfg.max_steps and live[a]
                                      and not out["terminated"][w, a])
        if (t == cfg.max_steps or not out["alive"][w].any()
                or (reached and not cfg.continuous)):
            out["done"][w], out["end_step"][w] = True, t
    return out


@pytest.mark.parametrize("continuous", [False, True])
def test_world_step_follows_the_rules_agent_by_agent(continuous):
    """Random moves (masked half the time, so crashes and edges come often) in 48 small
    worlds of three agents: every position, crash, reward, end and FNC as the rules
    say, computed agent by agent with networkx (``_reference_step``)."""
    cfg = EnvConfig(n_nodes=9, n_agents=3, grid_size=8, comm_range=2.5, max_steps=12,
                    threshold=0.6, obstacle_density=0.15, mobility="synthetic",
                    continuous=continuous, reward_step=-0.1, reward_success=0.3,
                    reward_crash=-0.7)
    world = World.from_seeds(cfg, range(48))
    rng = np.random.default_rng(5)
    state = dict(t=0, pos=world.agent_pos.copy(), alive=world.alive.copy(),
                 done=world.done.copy(), success=world.success.copy(),
                 steps_above=world.steps_above.copy(), end_step=world.end_step.copy(),
                 fnc=world.fnc.copy())
    seen = set()
    for step in range(cfg.max_steps):
        draw = rng.random((48, 3, 9)) * (world.action_mask() if step % 2 else 1)
        actions = draw.argmax(axis=2)
        expected = _reference_step(world, state, actions)
        rewards, terminated, truncated = world.step(actions)
        np.testing.assert_array_equal(rewards, expected["rewards"])
        np.testing.assert_array_equal(terminated, expected["terminated"])
        np.testing.assert_array_equal(truncated, expected["truncated"])
        for key in ("alive", "done", "success", "steps_above", "end_step"):
            np.testing.assert_array_equal(getattr(world, key), expected[key], err_msg=key)
        np.testing.assert_array_equal(world.agent_pos, expected["pos"])
        np.testing.assert_allclose(world.fnc, expected["fnc"], rtol=0, atol=1e-12)
        seen |= {float(r) for r in rewards.ravel()}
        state = expected
    assert seen == {0.0, -0.1, 0.3, -0.7}  # every kind of reward was paid
    assert world.done.all() and world.success.any() and not world.alive.all()


_DIGEST_EPISODES = """
import hashlib, sys
if sys.argv[1] == "blocked":
    sys.modules["numba"] = None  # as if numba were not installed
import numpy as np, uanet_swarm
digest = hashlib.sha256()
for config in (dict(n_agents=3, history=1, fnc_field_channel=True),
               dict(grid_size=200, n_nodes=60, comm_range=30.0, max_steps=4)):
    env = uanet_swarm.parallel_env(**config)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    for _ in range(6):
        if not env.agents:
            obs, _ = env.reset()
        obs, rewards, *_ = env.step({a: int(rng.integers(9)) for a in env.agents})
        for a in sorted(obs):
            digest.update(obs[a]["observation"].tobytes())
            digest.update(np.float64(rewards[a]).tobytes())
        digest.update(env.world.nc.tobytes())
print(digest.hexdigest())
"""


def test_the_kernels_run_the_same_as_python_and_without_numba():
    """The step's and the observation's loops give the same observations, rewards and NC
    compiled, run as Python (``NUMBA_DISABLE_JIT=1``) and with numba missing; on a
    200-cell grid too, where int16 cell arithmetic in Python would wrap around."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    digests = []
    for mode, flag in (("compiled", "0"), ("python", "1"), ("blocked", "0")):
        env = {**os.environ, "NUMBA_DISABLE_JIT": flag,
               "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
        out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c",
                              _DIGEST_EPISODES, mode], env=env, cwd=root,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, (mode, out.stderr)
        digests.append(out.stdout.strip())
    assert len(set(digests)) == 1, digests


def test_truncation_at_max_steps():
    nodes = np.tile(np.array([[[0, 0], [9, 9]]]), (5, 1, 1))
    env = small_env()
    env.reset(options={"episode": hand_episode(nodes, (5, 5))})
    for _ in range(3):
        _, _, term, trunc, _ = env.step({"uav_0": 0})
        assert not term["uav_0"] and not trunc["uav_0"]
    _, rew, term, trunc, info = env.step({"uav_0": 0})
    assert trunc["uav_0"] and not term["uav_0"] and info["uav_0"]["outcome"] == "timeout"
    assert rew["uav_0"] == pytest.approx(-0.05)  # the last step pays the step reward


def test_continuous_mode_keeps_running_and_counts_steps_above():
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env = small_env(continuous=True)
    env.reset(options={"episode": hand_episode(nodes, (6, 3))})
    _, rew, term, _, info = env.step({"uav_0": 1})  # to (5, 3): connected
    assert rew["uav_0"] == 1.0 and not term["uav_0"]
    # a success is reported once the episode is over: until then it is running
    assert info["uav_0"]["outcome"] == "running" and env.world.outcome(0) == "running"
    assert env.world.outcome().tolist() == ["running"] and env.world.success[0]
    assert info["uav_0"]["steps_above"] == 1 and info["uav_0"]["fraction_above"] == 1.0
    _, rew, _, _, info = env.step({"uav_0": 0})  # stay: still connected
    _, rew, _, _, info = env.step({"uav_0": 5})  # away: disconnected
    assert rew["uav_0"] == pytest.approx(-0.05)
    _, _, _, trunc, info = env.step({"uav_0": 0})
    assert trunc["uav_0"] and info["uav_0"]["outcome"] == "success"
    assert env.world.outcome().tolist() == ["success"]
    assert info["uav_0"]["steps_above"] == 2 and info["uav_0"]["fraction_above"] == 0.5


def test_a_success_on_the_last_step_terminates_and_is_not_truncated():
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env = small_env()  # max_steps 4
    env.reset(options={"episode": hand_episode(nodes, (8, 3))})
    for action in (0, 1, 1):
        env.step({"uav_0": action})
    _, rew, term, trunc, info = env.step({"uav_0": 1})  # (5, 3) at step 4: connected
    assert rew["uav_0"] == 1.0 and term["uav_0"] and not trunc["uav_0"]
    assert info["uav_0"]["outcome"] == "success"


def test_a_world_that_has_succeeded_counts_no_more_steps_above():
    """A batch of two: world 0 succeeds at step 1 and is frozen (its FNC stays 1); the
    three steps world 1 still plays add nothing to world 0's steps above."""
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    cfg = EnvConfig(n_nodes=3, grid_size=10, comm_range=2.0, max_steps=4)
    world = World(cfg, [hand_episode(nodes, (6, 3)), hand_episode(nodes, (9, 9))])
    world.step(np.array([[1], [0]]))
    for _ in range(3):
        world.step(np.array([[0], [0]]))
    assert world.steps_above.tolist() == [1, 0] and world.fnc[0] == 1.0
    assert world.end_step.tolist() == [1, 4] and world.outcome().tolist() == ["success",
                                                                               "timeout"]


def test_crashed_agent_leaves_the_network():
    env = uanet_swarm.parallel_env(n_nodes=4, n_agents=2, grid_size=10, comm_range=2.0,
                                   max_steps=4)
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    ep = hand_episode(nodes, (9, 9), (6, 3))
    env.reset(options={"episode": ep})
    _, rew, term, _, info = env.step({"uav_0": 4, "uav_1": 1})  # uav_0 off map, uav_1 joins
    assert term["uav_0"] and rew["uav_0"] == -1.0
    # uav_1 connects the two replayed nodes: FNC over the 3 nodes left is 1.
    assert info["uav_1"]["fnc"] == 1.0 and rew["uav_1"] == 1.0
    assert info["uav_1"]["nc"][0] == 0.0
    env.reset(options={"episode": hand_episode(nodes, (9, 9), (8, 3))})
    _, _, term, _, info = env.step({"uav_0": 4, "uav_1": 0})  # uav_1 flies on, unlinked
    assert term["uav_0"] and not term["uav_1"] and env.agents == ["uav_1"]
    assert info["uav_0"]["outcome"] == "crash" and info["uav_1"]["outcome"] == "running"


def test_a_world_whose_agents_all_crashed_is_a_crash_even_if_the_rest_connects():
    """FNC counts the nodes left: after the only agent crashes, two linked replayed
    nodes have FNC 1, yet the episode is a crash, with no success and no success
    reward; with the rest disconnected, a crash too, not a timeout."""
    for nodes_at, fnc_after in (([[5, 1], [5, 2]], 1.0), ([[5, 1], [5, 8]], 0.0)):
        nodes = np.tile(np.array([nodes_at]), (5, 1, 1))
        env = small_env()
        env.reset(options={"episode": hand_episode(nodes, (9, 9))})
        _, rew, term, _, info = env.step({"uav_0": 4})  # SE: off the map
        world = env.world
        assert world.fnc[0] == fnc_after and not world.alive[0].any()
        assert rew["uav_0"] == -1.0 and term["uav_0"] and info["uav_0"]["outcome"] == "crash"
        assert world.outcome(0) == "crash" and not world.success[0] and world.done[0]
        assert env.agents == []


def test_agent_collision_block():
    env = uanet_swarm.parallel_env(n_nodes=4, n_agents=2, grid_size=10, comm_range=1.0,
                                   max_steps=4, agent_collision="block")
    nodes = np.tile(np.array([[[0, 0], [9, 9]]]), (5, 1, 1))
    ep = hand_episode(nodes, (5, 3), (5, 5))
    env.reset(options={"episode": ep})
    env.step({"uav_0": 3, "uav_1": 7})  # both into (5, 4): both stay
    assert env.world.agent_pos[0].tolist() == [[5, 3], [5, 5]]
    env.step({"uav_0": 3, "uav_1": 0})  # uav_0 into (5, 4) alone
    assert env.world.agent_pos[0].tolist() == [[5, 4], [5, 5]]


def test_blocked_agents_in_a_chain_all_stay():
    """uav_1 and uav_2 both move into (5, 4) and stay; uav_0, moving into the cell uav_1
    keeps, must stay too: no two agents ever share a cell."""
    env = uanet_swarm.parallel_env(n_nodes=5, n_agents=3, grid_size=10, comm_range=1.0,
                                   max_steps=4, agent_collision="block")
    nodes = np.tile(np.array([[[0, 0], [9, 9]]]), (5, 1, 1))
    env.reset(options={"episode": hand_episode(nodes, (5, 2), (5, 3), (5, 5))})
    env.step({"uav_0": 3, "uav_1": 3, "uav_2": 7})  # E, E, W
    assert env.world.agent_pos[0].tolist() == [[5, 2], [5, 3], [5, 5]]


def test_a_given_episode_with_two_agents_on_one_cell_is_refused_under_block():
    """generate_episode draws distinct starts under "block"; an episode passed to reset
    with two agents on one cell is refused by name, and the running episode is kept."""
    kw = dict(n_nodes=4, n_agents=2, grid_size=10, comm_range=1.0, max_steps=4)
    nodes = np.tile(np.array([[[0, 0], [9, 9]]]), (5, 1, 1))
    shared = hand_episode(nodes, (5, 5), (5, 5))
    uanet_swarm.parallel_env(**kw).reset(options={"episode": shared})  # "allow": fine
    env = uanet_swarm.parallel_env(**kw, agent_collision="block")
    env.reset(options={"episode": hand_episode(nodes, (5, 3), (5, 5))})
    with pytest.raises(ValueError, match=re.escape(
            "agent_start [[5, 5], [5, 5]] puts two agents on one cell")):
        env.reset(options={"episode": shared})
    assert env.world.agent_pos[0].tolist() == [[5, 3], [5, 5]]


def test_blocking_agents_never_share_a_cell():
    """Ten agents on a 6x6 grid moving at random: chains of blocked moves happen."""
    cfg = EnvConfig(n_nodes=16, n_agents=10, grid_size=6, comm_range=2.0, max_steps=15,
                    agent_collision="block", mobility="synthetic")
    world = World.from_seeds(cfg, range(32))
    rng = np.random.default_rng(0)
    while not world.done.all():
        world.step(rng.integers(0, 9, (32, 10)))
        for b in range(32):
            cells = [tuple(c) for c in world.agent_pos[b][world.alive[b]]]
            assert len(cells) == len(set(cells)), (b, world.t, cells)


def test_action_mask_of_a_batch_is_each_worlds_own():
    """Every world of a batch masks moves off the map and onto its own obstacles (brute
    force over the nine moves), over a whole episode."""
    from uanet_swarm.core import ACTION_DELTAS

    cfg = EnvConfig(n_agents=3, grid_size=16, n_nodes=20, max_steps=12, mobility="synthetic")
    world = World.from_seeds(cfg, range(8))
    assert any(not np.array_equal(world.obstacles[0], world.obstacles[b]) for b in range(8))
    rng = np.random.default_rng(1)
    while not world.done.all():
        mask = world.action_mask()
        for b in range(8):
            for a in range(3):
                for m, (dr, dc) in enumerate(ACTION_DELTAS):
                    r, c = world.agent_pos[b, a] + (dr, dc)
                    free = 0 <= r < 16 and 0 <= c < 16 and not world.obstacles[b, r, c]
                    assert mask[b, a, m] == free, (b, a, m)
        world.step(np.array([[rng.choice(np.flatnonzero(mask[b, a])) for a in range(3)]
                             for b in range(8)]))


def test_nodes_channel_shows_every_other_node_left_and_no_crashed_agent():
    env = uanet_swarm.parallel_env(n_nodes=5, n_agents=2, grid_size=10, comm_range=2.0,
                                   max_steps=4)
    nodes = np.tile(np.array([[[0, 0], [3, 7], [8, 2]]]), (5, 1, 1))
    env.reset(options={"episode": hand_episode(nodes, (9, 9), (4, 4))})
    obs, _, _, _, _ = env.step({"uav_0": 4, "uav_1": 0})  # uav_0 crashes off the map
    assert not env.world.alive[0, 0]
    expected = np.zeros((10, 10), np.float32)
    for r, c in [[0, 0], [3, 7], [8, 2]]:  # the replayed nodes; not uav_0, not itself
        expected[r, c] = 1
    assert np.array_equal(obs["uav_1"]["observation"][1], expected)


def test_goal_map_marks_the_agents_component():
    import networkx as nx

    env = uanet_swarm.parallel_env(n_agents=2)
    obs, _ = env.reset(seed=11)
    pos = env.world.node_positions()[0]
    graph = nx.Graph()  # the disk links of range 6, independently of the env's labels
    graph.add_nodes_from(range(len(pos)))
    graph.add_edges_from((i, j) for i in range(len(pos)) for j in range(i + 1, len(pos))
                         if np.hypot(*(pos[i] - pos[j]).astype(float)) <= 6.0)
    for a in range(2):
        goal = obs[f"uav_{a}"]["observation"][2]
        expected = np.zeros((32, 32), np.float32)
        for j in nx.node_connected_component(graph, a) - {a}:
            expected[pos[j, 0], pos[j, 1]] = 1
        assert np.array_equal(goal, expected)
        own = obs[f"uav_{a}"]["observation"][3]
        assert own[pos[a, 0], pos[a, 1]] == 1 and own.sum() == 1


def test_history_channel_shows_previous_positions():
    env = uanet_swarm.parallel_env(history=1)
    obs0, _ = env.reset(seed=2)
    obs1, *_ = env.step({"uav_0": 0})
    prev = obs1["uav_0"]["observation"][4]
    now0 = obs0["uav_0"]["observation"][1]
    # t-1 channel at step 1 shows all nodes at t = 0 (the agent's own cell included).
    own = obs0["uav_0"]["observation"][3]
    assert np.array_equal(prev, np.maximum(now0, own))


def test_a_crashed_agent_leaves_the_history_channels_too():
    """Crashed agents have left the network: a teammate's ``nodes_t-1`` channel does not
    show the cell the crashed agent flew from, only the nodes still in the network."""
    env = uanet_swarm.parallel_env(n_nodes=4, n_agents=2, grid_size=10, comm_range=2.0,
                                   max_steps=4, history=1)
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env.reset(options={"episode": hand_episode(nodes, (9, 9), (8, 3))})
    obs, *_ = env.step({"uav_0": 4, "uav_1": 0})  # uav_0 leaves the map from (9, 9)
    past = obs["uav_1"]["observation"][4]
    assert past[9, 9] == 0 and past[8, 3] == 1 and past[5, 1] == past[5, 5] == 1
    assert past.sum() == 3


def test_fnc_field_channel_is_the_fnc_with_the_agent_moved_there():
    env = uanet_swarm.parallel_env(fnc_field_channel=True)
    obs, info = env.reset(seed=5)
    field = obs["uav_0"]["observation"][-1]
    pos = env.world.node_positions()[0]
    assert field[pos[0, 0], pos[0, 1]] == pytest.approx(info["uav_0"]["fnc"], abs=1e-6)
    rng = np.random.default_rng(0)
    for r, c in rng.integers(0, 32, (40, 2)):  # Eqs. 6-7 with the agent on cell (r, c)
        moved = pos.copy()
        moved[0] = (r, c)
        assert field[r, c] == pytest.approx(network_connectivity(moved, 6.0)[1], abs=1e-6)


@pytest.mark.parametrize("source", ["forecast", "replay"])
def test_lookahead_channels_are_the_field_of_the_nodes_ahead(source):
    """Channel ``fnc_field_t+h``: the relay field with the replayed nodes h steps ahead,
    forecast from their past or (privileged) read from the replay; other agents now."""
    from uanet_swarm.connectivity import fnc_field
    from uanet_swarm.mobility.forecast import forecast
    from uanet_swarm.observation import channel_names, observe

    cfg = EnvConfig(n_agents=2, fnc_field_channel=True, lookahead=(2, 30), split="test",
                    lookahead_source=source)
    world = World.from_seeds(cfg, [3, 4])
    for _ in range(3):
        world.step(np.zeros((2, 2), np.int64))
    assert channel_names(cfg)[-2:] == ["fnc_field_t+2", "fnc_field_t+30"]
    obs = observe(world)
    for b in range(2):
        for i, h in enumerate(cfg.lookahead):
            if source == "replay":
                ahead = world.trajectories[b, min(world.t + h, cfg.max_steps)]
            else:  # no further than the episode's last step, like the replay
                steps = min(h, cfg.max_steps - world.t)
                ahead = forecast(world.trajectories[b, :world.t + 1], steps, cfg.grid_size)[-1]
            others = np.concatenate([world.agent_pos[b, 1:], ahead])  # agent 0's view
            want = fnc_field(others, cfg.link_model, cfg.grid_size)
            np.testing.assert_allclose(obs[b, 0, -2 + i], want, atol=1e-6)


@pytest.mark.parametrize("bad, match", [
    ({"uav_9": 0}, "unknown agent 'uav_9'"),
    ({"uav_0": 9}, "action 9"),
    ({"uav_0": -1}, "action -1"),
    ({"uav_0": 1.0}, "must be an int"),
    ({"uav_0": True}, "must be an int"),
    ({"uav_0": "N"}, "must be an int"),
    ({}, "no action for live agent 'uav_0'"),
])
def test_bad_actions_rejected_before_any_state_change(bad, match):
    env = uanet_swarm.parallel_env()
    env.reset(seed=0)
    w = env.world
    before = (w.t, w.agent_path.copy(), w.fnc.copy(), w.alive.copy(), w.done.copy(),
              w.steps_above.copy(), list(env.agents))
    with pytest.raises(ValueError, match=match):
        env.step(bad)
    after = (w.t, w.agent_path, w.fnc, w.alive, w.done, w.steps_above, env.agents)
    assert_same(before, after)
    env.step({"uav_0": np.int64(0)})  # still usable, numpy ints accepted


@pytest.mark.parametrize("config, name", [
    ({"n_agents": 51}, "n_agents"),
    ({"n_agents": 0}, "n_agents"),
    ({"comm_range": 0}, "comm_range"),
    ({"comm_range": -2.0}, "comm_range"),
    ({"threshold": 1.5}, "threshold"),
    ({"threshold": -0.1}, "threshold"),
    ({"grid_size": 2}, "grid_size"),
    ({"max_steps": 0}, "max_steps"),
    ({"obstacle_density": 1.0}, "obstacle_density"),
    ({"split": "valid"}, "split"),
    ({"render_mode": "ascii"}, "render_mode"),
    ({"mobility": "nowhere"}, "mobility"),
    ({"n_nodes": "50"}, "n_nodes"),
    ({"colour": "red"}, "colour"),
    ({"lookahead": (0,)}, "lookahead"),
    ({"lookahead": (2, 2)}, "lookahead"),
    ({"lookahead": 2.0}, "lookahead"),
    ({"lookahead_source": "oracle"}, "lookahead_source"),
    ({"mobility": "nowhere.npz"}, "mobility.*no such file"),
    ({"continuous": "no"}, "continuous='no'"),
    ({"continuous": 1}, "continuous"),
    ({"fnc_field_channel": "x"}, "fnc_field_channel"),
    ({"max_steps": 10**8}, "max_steps=100000000: must be <= 10000"),  # not a 18 GiB array
    ({"grid_size": 10**5}, "grid_size=100000: must be <= 1024"),
    ({"n_nodes": 10**7}, "n_nodes=10000000: must be <= 2000"),
    ({"lookahead": (4, 10**6)}, "lookahead"),
])
def test_invalid_config_named(config, name):
    with pytest.raises(ValueError, match=name):
        uanet_swarm.parallel_env(**config)


def _env_state(env) -> tuple:
    w = env.world
    return (env.episode.seed, list(env.agents), w.t, w.agent_pos.tobytes(), w.fnc.tobytes(),
            w.alive.tobytes(), str(env._seed_stream.bit_generator.state))


def test_bad_seed_or_episode_is_refused_and_the_running_episode_goes_on():
    env = small_env(n_nodes=6)
    env.reset()  # the unseeded stream
    env.reset(seed=3)
    env.step({"uav_0": 0})
    before = _env_state(env)
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (3, 1, 1))  # 2 steps, config has 4
    good = hand_episode(np.tile(np.array([[[5, 1], [5, 5], [0, 0], [0, 9], [9, 0]]]),
                                (5, 1, 1)), (6, 3))
    env.reset(options={"episode": good})  # it fits
    env.reset(seed=3)
    env.step({"uav_0": 0})
    assert _env_state(env) == before
    mob = good.mobility
    bad_episodes = [  # (episode, the field the error names)
        (hand_episode(nodes, (6, 3)), "episode positions"),
        (replace(good, obstacles=good.obstacles.astype(int)), "obstacles must be a bool"),
        (replace(good, obstacles=good.obstacles.astype(float)), "obstacles must be a bool"),
        (replace(good, obstacles=good.obstacles.tolist()), "obstacles must be a bool"),
        (replace(good, agent_start=good.agent_start.astype(float)), "agent_start must be an int"),
        (replace(good, mobility=replace(mob, positions=mob.positions.astype(float))),
         "positions must be an integer"),
        (replace(good, mobility=replace(mob, handover=np.zeros((2, 2), bool))),
         r"handover \(2, 2\) != \(5, 5\)"),
        (replace(good, mobility=replace(mob, handover=mob.handover.astype(int))),
         "handover must be a bool"),
        (replace(good, mobility=replace(mob, patterns=np.full(5, 7, np.int8))), "patterns"),
        (replace(good, seed="abc"), "seed must be a non-negative int, got 'abc'"),
        (replace(good, seed=-2), "seed must be a non-negative int, got -2"),
        (replace(good, seed=True), "seed must be a non-negative int, got True"),
        (replace(good, initial_fnc="0"), "initial_fnc"),
    ]
    cases = [({"seed": -1}, "seed"), ({"seed": True}, "seed"), ({"seed": 1.5}, "seed"),
             ({"seed": -1, "options": {"episode": good}}, "seed"),
             ({"options": {"episode": "x"}}, "Episode"),
             ({"options": 5}, "options must be a dict.*got 5"),
             ({"options": [("episode", good)]}, "options must be a dict"),
             ({"options": {"epsiode": good}}, r"unknown reset option.*'epsiode'.*\['episode'\]"),
             ] + [({"options": {"episode": ep}}, match) for ep, match in bad_episodes]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            env.reset(**kwargs)
        assert _env_state(env) == before, kwargs
    env.step({"uav_0": 0})  # the episode runs on
    assert env.world.t == 2


def test_a_failed_unseeded_reset_does_not_use_up_a_seed_of_the_stream():
    """``reset()`` draws the next episode seed of the stream; if building the episode
    then fails, the stream is put back, so the next ``reset()`` plays the seed the failed
    one would have (a fresh env seeded alike shows which)."""
    from uanet_swarm.mobility.synthetic import SyntheticMobility

    class Flaky(SyntheticMobility):
        fail = False

        def episode(self, *args, **kwargs):
            if self.fail:
                raise RuntimeError("mobility down")
            return super().episode(*args, **kwargs)

    config = dict(n_nodes=6, grid_size=10, max_steps=4)
    flaky = Flaky()
    env = uanet_swarm.parallel_env(mobility=flaky, **config)
    env.reset(seed=1)
    env.step({"uav_0": 0})
    flaky.fail = True
    with pytest.raises(RuntimeError, match="mobility down"):
        env.reset()
    assert env.world.t == 1 and env.episode.seed == 1  # the running episode is kept
    flaky.fail = False
    reference = uanet_swarm.parallel_env(mobility=Flaky(), **config)
    reference.reset(seed=1)
    expected = reference.reset()[1]["uav_0"]["seed"]
    assert env.reset()[1]["uav_0"]["seed"] == expected != 1


def test_step_after_the_end_is_refused():
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env = small_env()
    env.reset(options={"episode": hand_episode(nodes, (6, 3))})
    env.step({"uav_0": 1})  # success
    assert env.agents == []
    fnc = env.world.fnc.copy()
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    assert np.array_equal(env.world.fnc, fnc) and env.world.t == 1


def test_episode_that_does_not_fit_the_config_is_refused():
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (3, 1, 1))  # 2 steps, config has 4
    env = small_env()
    with pytest.raises(ValueError, match="episode positions"):
        env.reset(options={"episode": hand_episode(nodes, (6, 3))})
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    with pytest.raises(ValueError, match="obstacle"):
        env.reset(options={"episode": hand_episode(nodes, (6, 3), obstacles=[(6, 3)])})
    with pytest.raises(ValueError, match="obstacles"):
        env.reset(options={"episode": hand_episode(nodes, (6, 3), g=12)})


def test_crashed_agents_do_not_block_cells():
    env = uanet_swarm.parallel_env(n_nodes=4, n_agents=2, grid_size=10, comm_range=1.0,
                                   max_steps=4, agent_collision="block")
    nodes = np.tile(np.array([[[0, 9], [9, 9]]]), (5, 1, 1))
    ep = hand_episode(nodes, (5, 0), (5, 1))
    env.reset(options={"episode": ep})
    env.step({"uav_0": 7, "uav_1": 0})  # uav_0 flies off the west edge, stays on (5, 0)
    assert not env.world.alive[0, 0]
    env.step({"uav_1": 7})  # into (5, 0), where only the crashed uav_0 lies
    assert env.world.agent_pos[0, 1].tolist() == [5, 0]


def test_the_look_ahead_of_an_ended_world_counts_from_its_last_step():
    """World 0 of a batch crashes at step 1 and world 1 runs on; at step 2 the replay's
    next step is row 2 for world 0 (it stays at its last step, 1) and row 3 for world 1.
    Positions asked for beyond now are those of now."""
    moving = np.stack([[[t, 1], [t, 5]] for t in range(5)])  # replayed nodes go south
    cfg = EnvConfig(n_nodes=3, grid_size=10, comm_range=2.0, max_steps=4,
                    lookahead=(1,), lookahead_source="replay")
    world = World(cfg, [hand_episode(moving, (9, 9)), hand_episode(moving, (0, 3))])
    np.testing.assert_array_equal(world.node_positions(ago=3), world.node_positions())
    world.step(np.array([[4], [0]]))  # world 0: off the map
    world.step(np.array([[0], [0]]))
    assert world.end_step.tolist() == [1, 4] and world.t == 2
    ahead = world.replayed_at([1])[0]
    assert ahead[0].tolist() == [[2, 1], [2, 5]] and ahead[1].tolist() == [[3, 1], [3, 5]]


def test_ended_worlds_are_frozen():
    cfg = EnvConfig(max_steps=12)
    world = World.from_seeds(cfg, range(16))
    actions = np.full((16, 1), 5)  # south, until each agent leaves the map or times out
    final = {}
    for _ in range(cfg.max_steps):
        running = ~world.done
        world.step(actions)
        for b in np.flatnonzero(running & world.done):
            final[b] = (world.fnc[b], world.node_positions()[b].copy(), world.labels[b].copy())
    assert len(final) == 16
    early = [b for b in final if world.end_step[b] < cfg.max_steps]
    assert early  # some episodes ended before the last step
    for b, (fnc, pos, labels) in final.items():
        assert world.fnc[b] == fnc
        assert np.array_equal(world.node_positions()[b], pos)
        assert np.array_equal(world.labels[b], labels)


def test_an_ended_worlds_observation_is_frozen_in_every_channel():
    """History and look-ahead channels included: they count back and ahead from the ended
    world's last step, not from the batch's step (history 2 shows its steps 0 and 1 below,
    not 2 and 3 as the running world's would)."""
    from uanet_swarm.observation import channel_names, observe
    from uanet_swarm.scenario import generate_episode

    cfg = EnvConfig(max_steps=8, history=2, fnc_field_channel=True, lookahead=(1, 3),
                    mobility="synthetic")
    episodes = [generate_episode(cfg, s) for s in range(8)]
    row = int(np.flatnonzero(~episodes[0].obstacles[:, 0])[0])  # a free cell on the west edge
    episodes[0] = replace(episodes[0], agent_start=np.array([[row, 0]], np.int16))
    world = World(cfg, episodes)
    world.step(np.zeros((8, 1), np.int64))
    actions = np.zeros((8, 1), np.int64)
    actions[0] = 7  # west, off the map at step 2
    world.step(actions)
    assert world.done[0] and world.end_step[0] == 2 and not world.done[1:].all()
    at_end = observe(world)[0, 0]
    for _ in range(2):
        world.step(np.zeros((8, 1), np.int64))
        np.testing.assert_array_equal(observe(world)[0, 0], at_end)
    names = channel_names(cfg)
    for j in (1, 2):
        cells = world.node_positions(ago=j)[0][world.active[0]]
        expected = np.zeros((cfg.grid_size,) * 2, np.float32)
        expected[cells[:, 0], cells[:, 1]] = 1.0
        np.testing.assert_array_equal(at_end[names.index(f"nodes_t-{j}")], expected)
        step = 2 - j
        rows = np.concatenate([world.agent_path[0, step], world.trajectories[0, step]])
        np.testing.assert_array_equal(world.node_positions(ago=j)[0], rows)


def test_too_few_open_cells_for_blocking_agents_is_named():
    env = uanet_swarm.parallel_env(n_nodes=34, n_agents=32, grid_size=8,
                                   obstacle_density=0.95, agent_collision="block")
    with pytest.raises(ValueError, match="open cells for n_agents=32"):
        env.reset(seed=0)


def _five_node_episode():
    return hand_episode(np.tile(np.array([[[5, 1], [5, 5], [0, 0], [0, 9], [9, 0]]]),
                                (5, 1, 1)), (6, 3))


def test_seed_with_an_episode_reseeds_the_stream_in_both_views():
    """reset(seed=5, options={"episode": ep}) replays ep and reseeds the stream: the next
    seedless reset plays what follows reset(seed=5), in the ParallelEnv and the Gym view;
    a seedless replay draws nothing from the stream."""
    from uanet_swarm.gym_env import UanetGymEnv

    ep = _five_node_episode()
    want = small_env(n_nodes=6)
    want.reset(seed=5)
    _, infos = want.reset()
    follows = infos["uav_0"]["seed"]
    assert follows != 5
    env = small_env(n_nodes=6)
    env.reset(seed=1)
    env.reset(seed=5, options={"episode": ep})
    assert env.episode is ep
    assert env.reset()[1]["uav_0"]["seed"] == follows
    env.reset(seed=5)
    env.reset(options={"episode": ep})
    assert env.reset()[1]["uav_0"]["seed"] == follows

    gym = UanetGymEnv(n_nodes=6, grid_size=10, comm_range=2.0, max_steps=4)
    gym.reset(seed=1)
    gym.reset(seed=5, options={"episode": ep})
    assert gym.swarm.episode is ep
    assert gym.reset()[1]["seed"] == follows
    gym.reset(seed=5)
    gym.reset(options={"episode": ep})
    assert gym.reset()[1]["seed"] == follows


def test_a_refused_gym_reset_changes_nothing():
    from uanet_swarm.gym_env import UanetGymEnv

    gym = UanetGymEnv(n_nodes=6, grid_size=10, comm_range=2.0, max_steps=4)
    gym.reset(seed=3)
    gym.step(0)
    state = str(gym.np_random.bit_generator.state)
    bad = replace(_five_node_episode(), obstacles=np.zeros((10, 10), int))
    for kwargs, match in (({"seed": True}, "seed"), ({"seed": -1}, "seed"),
                          ({"options": 5}, "options"), ({"options": {"epsiode": 1}}, "epsiode"),
                          ({"options": {"episode": bad}}, "obstacles")):
        with pytest.raises(ValueError, match=match):
            gym.reset(**kwargs)
        assert str(gym.np_random.bit_generator.state) == state, kwargs
        assert gym.swarm.world.t == 1 and gym.swarm.episode.seed == 3
    want = small_env(n_nodes=6)
    want.reset(seed=3)
    assert gym.reset()[1]["seed"] == want.reset()[1]["uav_0"]["seed"]  # the stream goes on


@pytest.mark.parametrize("make", [uanet_swarm.env, uanet_swarm.raw_env])
@pytest.mark.parametrize("bad", [True, 42, -1, 1.5, "x", None])
def test_a_bad_aec_action_is_refused_on_its_own_turn(make, bad):
    aec = make(n_agents=2)
    aec.reset(seed=1)
    for agent in ("uav_0", "uav_1"):
        with pytest.raises(ValueError, match=rf"'{agent}'.*{re.escape(repr(bad))}"):
            aec.step(bad)
        assert aec.agent_selection == agent and aec.unwrapped.world.t == 0
        aec.step(np.int64(0))  # a valid action goes on
    assert aec.unwrapped.world.t == 1 and aec.agent_selection == "uav_0"


def test_an_ended_aec_agent_takes_none():
    aec = uanet_swarm.env(n_nodes=4, n_agents=2, grid_size=10, comm_range=1.0, max_steps=4)
    aec.reset(options={"episode": hand_episode(np.tile(np.array([[[0, 0], [9, 9]]]),
                                                       (5, 1, 1)), (5, 9), (5, 5))})
    aec.step(3)  # uav_0 flies off the east edge
    aec.step(0)
    assert aec.agent_selection == "uav_0" and aec.terminations["uav_0"]
    with pytest.raises(ValueError, match=r"'uav_0' \(it has ended: its turn takes None\): got 0"):
        aec.step(0)
    aec.step(None)
    assert aec.agent_selection == "uav_1"


def test_a_custom_mobility_may_label_patterns_with_floats_and_give_empty_airports():
    """The stricter episode checks keep user Mobility sources working: patterns are labels
    (whole numbers of any dtype), and any empty airports array means none."""
    class Still:
        max_speed = 1

        def __init__(self, airports: np.ndarray):
            self.airports = airports

        def episode(self, rng, n_nodes, n_steps, grid_size, split):
            cells = rng.integers(0, grid_size, (1, n_nodes, 2)).repeat(n_steps + 1, 0)
            return MobilityEpisode(cells.astype(np.int16), np.zeros(n_nodes, float),
                                   airports=self.airports)

    for airports in (np.empty((0, 2)), np.zeros((0,), int)):
        env = uanet_swarm.parallel_env(mobility=Still(airports), n_nodes=20, grid_size=16)
        env.reset(seed=0)
        env.step({"uav_0": 0})
    bad = Still(np.zeros((0, 2), np.int16))
    bad.episode = lambda *a: MobilityEpisode(np.zeros((21, 19, 2), np.int16),
                                             np.full(19, 0.5))
    with pytest.raises(ValueError, match="patterns must index PATTERNS"):
        uanet_swarm.parallel_env(mobility=bad, n_nodes=20, grid_size=16).reset(seed=0)


@pytest.mark.parametrize("speed", [None, -1, 1.5, "2", True])
def test_a_custom_mobility_without_a_whole_max_speed_is_refused_by_name(speed):
    """``max_speed`` bounds the episode check and the forecasts: the config refuses a
    missing, negative or non-int speed before any episode is drawn, and so does
    ``World.from_seeds`` given the source directly."""
    class Jumpy:
        def episode(self, rng, n_nodes, n_steps, grid_size, split):
            raise AssertionError("no episode may be drawn")

    source = Jumpy()
    if speed is not None:
        source.max_speed = speed
    with pytest.raises(ValueError, match=rf"invalid mobility=.*max_speed must be an int >= 0"
                                         rf".*got {re.escape(repr(speed))} from Jumpy"):
        uanet_swarm.parallel_env(mobility=source, n_nodes=20, grid_size=16)
    with pytest.raises(ValueError, match=rf"got {re.escape(repr(speed))} from Jumpy"):
        World.from_seeds(EnvConfig(n_nodes=20, grid_size=16), [0], mobility=source)


def test_a_custom_mobility_s_max_speed_bounds_its_episodes_and_reaches_the_world():
    """A source of speed 2 may move nodes 2 cells a step, and the world's forecasts use
    2; with speed 0 the same motion is refused as a jump."""
    class Hop:
        def __init__(self, speed):
            self.max_speed = speed

        def episode(self, rng, n_nodes, n_steps, grid_size, split):
            cells = np.zeros((n_steps + 1, n_nodes, 2), np.int16)
            cells[:, :, 0] = np.arange(n_nodes) % grid_size
            cells[:, :, 1] = (2 * np.arange(n_steps + 1) % grid_size)[:, None]
            return MobilityEpisode(cells, np.zeros(n_nodes, np.int8))

    env = uanet_swarm.parallel_env(mobility=Hop(2), n_nodes=8, grid_size=16, max_steps=6)
    env.reset(seed=0)
    assert env.world.max_speed == 2
    with pytest.raises(ValueError, match="moves more than max_speed=0"):
        uanet_swarm.parallel_env(mobility=Hop(0), n_nodes=8, grid_size=16,
                                 max_steps=6).reset(seed=0)


def test_a_mobility_file_without_a_suffix_is_read_and_a_folder_is_named(tmp_path):
    """A replay dataset saved without ``.npz`` is read by its zip header (it used to be
    "expected one of ('paris', 'synthetic'), a file path ..." although it was one); a
    folder is refused as a folder."""
    import shutil

    from uanet_swarm.mobility.replay import SHIPPED

    plain = tmp_path / "tracks"
    shutil.copy(SHIPPED, plain)
    env = uanet_swarm.parallel_env(mobility=str(plain), split="test")
    obs, _ = env.reset(seed=3)
    shipped = uanet_swarm.parallel_env(split="test")
    assert np.array_equal(obs["uav_0"]["observation"],
                          shipped.reset(seed=3)[0]["uav_0"]["observation"])
    with pytest.raises(ValueError, match="is a directory, not a file of tracks"):
        uanet_swarm.parallel_env(mobility=str(tmp_path))


def test_aec_to_parallel_of_the_raw_env_is_the_native_parallel_env():
    """The action check lives in a parallel_to_aec subclass, so PettingZoo's round trip
    still unwraps to the ParallelEnv itself (no slower AEC-to-parallel shim)."""
    from pettingzoo.utils.conversions import aec_to_parallel

    assert type(aec_to_parallel(uanet_swarm.raw_env(n_agents=2))) is uanet_swarm.UanetParallelEnv


@pytest.mark.parametrize("bad", [99, -1, "x", 1.5, True])
def test_actions_for_ended_agents_are_checked_then_ignored(bad):
    env = uanet_swarm.parallel_env(n_nodes=4, n_agents=2, grid_size=10, comm_range=1.0,
                                   max_steps=4)
    nodes = np.tile(np.array([[[0, 0], [9, 9]]]), (5, 1, 1))
    env.reset(options={"episode": hand_episode(nodes, (5, 9), (5, 5))})
    env.step({"uav_0": 3, "uav_1": 0})  # uav_0 flies off the east edge
    assert env.agents == ["uav_1"]
    w = env.world
    before = (w.t, w.agent_path.copy(), w.alive.copy())
    with pytest.raises(ValueError, match=rf"'uav_0'.*{re.escape(repr(bad))}"):
        env.step({"uav_0": bad, "uav_1": 0})
    assert_same(before, (w.t, w.agent_path, w.alive))
    env.step({"uav_0": None, "uav_1": 0})  # None: ignored
    env.step({"uav_0": 1, "uav_1": 0})  # a valid action: ignored
    assert w.t == 3 and w.agent_pos[0].tolist() == [[5, 9], [5, 5]]


@pytest.mark.parametrize("grid_size", [4, 5, 6])
def test_synthetic_mobility_on_small_grids(grid_size):
    from uanet_swarm.mobility import SyntheticMobility, check_episode

    fly_in = SyntheticMobility(pattern_weights=(0, 1, 0, 0))  # the holding circuits
    for seed in range(50):
        ep = fly_in.episode(np.random.default_rng(seed), 10, 30, grid_size, "train")
        check_episode(ep, 10, 30, grid_size, 1)
    env = uanet_swarm.parallel_env(mobility="synthetic", grid_size=grid_size, n_nodes=6)
    for seed in range(10):
        env.reset(seed=seed)
        while env.agents:
            env.step({a: 0 for a in env.agents})


def test_synthetic_episodes_on_larger_grids_are_unchanged():
    import hashlib

    from uanet_swarm.mobility import SyntheticMobility

    fly_in = SyntheticMobility(pattern_weights=(0, 1, 0, 0))
    for g, digest in ((7, "c43ac26f6587af87"), (32, "e5f2a53666bcd6cb")):
        h = hashlib.sha256()
        for seed in range(3):
            ep = fly_in.episode(np.random.default_rng(seed), 20, 40, g, "train")
            h.update(ep.positions.tobytes())
            h.update(ep.handover.tobytes())
        assert h.hexdigest()[:16] == digest, g


def test_config_takes_numpy_scalars_as_python_numbers():
    cfg = EnvConfig(n_nodes=np.int64(20), grid_size=np.int32(16), max_steps=np.int16(9),
                    comm_range=np.float32(4.5), threshold=np.float64(0.9),
                    reward_step=np.int64(0), lookahead=(np.int64(2),))
    assert cfg == EnvConfig(n_nodes=20, grid_size=16, max_steps=9, comm_range=4.5,
                            threshold=0.9, reward_step=0, lookahead=(2,))
    assert type(cfg.n_nodes) is int and type(cfg.comm_range) is float
    assert type(cfg.lookahead[0]) is int and hash(cfg) == hash(cfg.replace())
    json.dumps({k: v for k, v in asdict(cfg).items() if k != "links"})
    with pytest.raises(ValueError, match="n_nodes"):
        EnvConfig(n_nodes=np.bool_(True))
    with pytest.raises(ValueError, match=r"mobility=.*Path\('paris'\).*no such file"):
        EnvConfig(mobility=Path("paris"))


def test_each_agent_has_its_own_observation_space():
    env = uanet_swarm.parallel_env(n_agents=2, grid_size=8, n_nodes=6)
    s0, s1 = env.observation_space("uav_0"), env.observation_space("uav_1")
    assert s0 is not s1 and s0["observation"] is not s1["observation"] and s0 == s1
    s0.seed(0)
    s1.seed(0)
    a = s0.sample()
    b = s1.sample()  # s0's draw did not advance s1
    assert_same(a, b)


def test_env_items_take_a_tuple_as_comma_separated_ints():
    from uanet_swarm.config import parse_key_values

    values = parse_key_values(["lookahead=2,4", "grid_size=12", "mobility=a,b"], "--env")
    assert values == {"lookahead": (2, 4), "grid_size": 12, "mobility": "a,b"}
    assert EnvConfig.from_kwargs(lookahead=values["lookahead"]).lookahead == (2, 4)
    with pytest.raises(ValueError, match="invalid lookahead=.*must be a tuple of ints in 1..10000"):
        EnvConfig.from_kwargs(**parse_key_values(["lookahead=2,-1"], "--env"))


def test_space_dicts_are_the_per_agent_spaces():
    env = uanet_swarm.parallel_env(n_agents=3)
    assert list(env.observation_spaces) == list(env.action_spaces) == env.possible_agents
    for agent in env.possible_agents:
        assert env.observation_spaces[agent] is env.observation_space(agent)
        assert env.action_spaces[agent] is env.action_space(agent)


def test_train_and_test_episodes_of_a_seed_come_from_separate_streams():
    """Episode seed 0 of the test split is not seed 0 of the training split (the split
    is part of the seed), for the synthetic generator as for the replay."""
    from uanet_swarm.scenario import generate_episode

    for mobility in ("synthetic", "paris"):
        train, test = (generate_episode(EnvConfig(mobility=mobility, split=split), 0)
                       for split in ("train", "test"))
        assert not np.array_equal(train.mobility.positions, test.mobility.positions)
        assert not np.array_equal(train.obstacles, test.obstacles)


def test_a_start_that_already_reaches_the_threshold_is_drawn_again():
    """At threshold 0.3 many first draws start connected enough: each is redrawn, so no
    episode starts solved and nothing warns."""
    import warnings

    from uanet_swarm.scenario import StartsSolvedWarning, generate_episode

    cfg = EnvConfig(mobility="synthetic", threshold=0.3, n_nodes=20)
    with warnings.catch_warnings():
        warnings.simplefilter("error", StartsSolvedWarning)
        starts = [generate_episode(cfg, seed).initial_fnc for seed in range(40)]
    assert max(starts) < 0.3


def test_obstacles_keep_off_the_airports_even_when_dense():
    from uanet_swarm.scenario import generate_episode

    cfg = EnvConfig(mobility="synthetic", obstacle_density=0.9, n_nodes=3, max_steps=2)
    for seed in range(30):
        episode = generate_episode(cfg, seed)
        airports = episode.mobility.airports
        assert len(airports) and not episode.obstacles[airports[:, 0], airports[:, 1]].any()
        assert episode.obstacles.mean() > 0.5


def test_boundary_values_are_refused_by_name():
    """Values one past the edge: an agent start on row G, an initial FNC above 1, a
    pattern label len(PATTERNS), a hold probability of 1, more agents than a grid takes."""
    from uanet_swarm.mobility import resolve_mobility
    from uanet_swarm.mobility.base import check_episode
    from uanet_swarm.mobility.synthetic import SyntheticMobility
    from uanet_swarm.scenario import check_episode_fits, generate_episode

    cfg = EnvConfig(mobility="synthetic")
    mobility = resolve_mobility("synthetic")
    episode = generate_episode(cfg, 0)
    check_episode_fits(episode, cfg, mobility)
    with pytest.raises(ValueError, match=r"agent_start \[\[32, 0\]\] is not 1 cells"):
        check_episode_fits(replace(episode, agent_start=np.array([[32, 0]], np.int16)), cfg,
                           mobility)
    with pytest.raises(ValueError, match="initial_fnc must be a number in"):
        check_episode_fits(replace(episode, initial_fnc=1.5), cfg, mobility)
    with pytest.raises(ValueError, match=re.escape("patterns must index PATTERNS (0..3)")):
        check_episode(MobilityEpisode(np.zeros((3, 2, 2), np.int16),
                                      np.array([0, 4], np.int8)), 2, 2, 8, 1)
    with pytest.raises(ValueError, match=re.escape("p_hold must be in [0, 1), got 1.0")):
        SyntheticMobility(p_hold=1.0)
    assert EnvConfig(grid_size=4, n_nodes=20, n_agents=8).n_agents == 8
    with pytest.raises(ValueError, match="n_agents=9: too many agents for a 4x4 grid"):
        EnvConfig(grid_size=4, n_nodes=20, n_agents=9)


def test_env_values_read_as_the_docs_say():
    """``--env`` values: true/false in any case are bools; a single look-ahead step is a
    tuple of one; commands play the test split unless told otherwise."""
    from uanet_swarm.commands._common import split_of
    from uanet_swarm.config import parse_key_values

    values = parse_key_values(["continuous=True", "fnc_field_channel=FALSE"], "--env")
    assert values == {"continuous": True, "fnc_field_channel": False}
    assert EnvConfig.from_kwargs(**parse_key_values(["lookahead=4"], "--env")).lookahead == (4,)
    assert split_of(None, {}) == "test" and split_of("train", {}) == "train"


def test_synthetic_patterns_label_their_flights_and_straight_flies_north():
    """Each pattern weight alone labels every slot with it; "straight" flights enter at
    the south edge and fly north (rows never grow between handovers)."""
    from uanet_swarm.mobility.synthetic import SyntheticMobility

    for label in range(4):
        weights = tuple(float(i == label) for i in range(4))
        ep = SyntheticMobility(pattern_weights=weights).episode(
            np.random.default_rng(0), 10, 20, 32, "train")
        assert ep.patterns.tolist() == [label] * 10
    ep = SyntheticMobility(pattern_weights=(1, 0, 0, 0), p_hold=0.0).episode(
        np.random.default_rng(1), 10, 40, 32, "train")
    moves = np.diff(ep.positions[:, :, 0].astype(int), axis=0)[~ep.handover[1:]]
    assert (moves <= 0).all() and moves.sum() < -50


def test_thresholds_are_met_with_fnc_eps_of_slack_and_actions_may_be_numpy_scalars():
    """FNC is a mean of fractions, so a value a rounding error below the threshold meets
    it (and one 1e-8 below does not), for floats, numpy arrays and torch tensors; an
    action may come as a one-element integer array (what a batched policy hands back);
    bools are not numbers."""
    import torch

    from uanet_swarm.core import as_action, is_finite_real, reaches_threshold

    assert 1 - 0.9 < 0.1 and reaches_threshold(1 - 0.9, 0.1)
    assert not reaches_threshold(0.1 - 1e-8, 0.1)
    assert reaches_threshold(np.array([1 - 0.9, 0.05]), 0.1).tolist() == [True, False]
    assert reaches_threshold(torch.tensor([1.0, 0.5], dtype=torch.float64),
                             1.0).tolist() == [True, False]
    assert as_action(np.array([3])) == 3 and as_action(np.array([[7]], np.uint8)) == 7
    with pytest.raises(ValueError, match="must be an int"):
        as_action(np.array([3.0]))
    env = small_env()
    nodes = np.tile(np.array([[[5, 1], [5, 5]]]), (5, 1, 1))
    env.reset(options={"episode": hand_episode(nodes, (6, 3))})
    env.step({"uav_0": np.array([1])})  # N, as the int 1
    assert env.world.agent_pos[0, 0].tolist() == [5, 3]
    assert [is_finite_real(v) for v in (1.5, 2, np.float32(0.5), True, np.bool_(True),
                                        math.nan, math.inf)] == [True] * 3 + [False] * 4
