"""The baselines: EM equals brute force and is never beaten; NSGA-II is reproducible."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from baselines.exhaustive import (
    ExhaustivePolicy,
    Plan,
    brute_force_plan,
    optimal_action_values,
    optimal_plan,
    optimal_plans,
)
from baselines.harness import compare
from baselines.heuristics import FncBfsPolicy, GreedyPolicy, RandomPolicy, grid_distances
from baselines.nsga2 import (
    NSGA2Policy,
    best_member,
    nsga2_plan,
    nsga2_population,
    rollout,
)
from policies.base import checked_actions
from tests.test_env import hand_episode
from uanet_swarm.config import EnvConfig
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.scenario import generate_episode
from uanet_swarm.world import World

SMALL = [  # (n_nodes, grid_size, max_steps, comm_range, seeds)
    (12, 8, 3, 3.0, range(0, 14)),
    (15, 10, 3, 3.0, range(100, 114)),
    (10, 8, 4, 2.5, range(200, 206)),
    (14, 9, 4, 3.0, range(300, 306)),
]


def _small_cases():
    for n, g, t, r, seeds in SMALL:
        cfg = EnvConfig(n_nodes=n, grid_size=g, max_steps=t, comm_range=r, split="test",
                        obstacle_density=0.1)
        for s in seeds:
            yield pytest.param(cfg, s, id=f"n{n}-g{g}-T{t}-s{s}")


def _play(cfg: EnvConfig, episode, actions: np.ndarray) -> Plan:
    """What ``actions`` achieve in the real environment."""
    env = UanetParallelEnv(**{f: getattr(cfg, f) for f in ("n_nodes", "n_agents",
                                                           "grid_size", "max_steps",
                                                           "comm_range", "split",
                                                           "obstacle_density")})
    env.reset(options={"episode": episode})
    peak, final, success = -np.inf, np.nan, None
    for h, row in enumerate(actions):
        if not env.agents:
            break
        env.step({a: int(row[int(a.split("_")[1])]) for a in env.agents})
        if env.world.alive[0].any():
            peak, final = max(peak, float(env.world.fnc[0])), float(env.world.fnc[0])
        if success is None and env.world.success[0]:
            success = h + 1
    return Plan(actions, success, peak, final)


@pytest.mark.parametrize(("cfg", "seed"), list(_small_cases()))
def test_exhaustive_equals_brute_force(cfg, seed):
    episode = generate_episode(cfg, seed)
    plan = optimal_plan(cfg, episode)
    brute = brute_force_plan(cfg, episode)
    assert plan.key() == brute.key()
    assert plan.exact
    # ... and the plan really achieves what it claims, played in the env.
    assert _play(cfg, episode, plan.actions).key() == plan.key()


def _brute_force_returns(cfg: EnvConfig, episode, prefix: list[int], gamma: float):
    """Q*(s_t, a) by enumeration: after the moves ``prefix``, the best discounted return
    (Eq. 12) of each action ``a`` over every continuation, simulated in a batched World."""
    import itertools

    t = len(prefix)
    rest = list(itertools.product(range(9), repeat=cfg.max_steps - t - 1))
    best = np.zeros(9)
    for a in range(9):
        seqs = np.array([[*prefix, a, *tail] for tail in rest], np.int64)[:, :, None]
        sim = World(cfg, [episode] * len(seqs))
        total = np.zeros(len(seqs))
        for h in range(cfg.max_steps):
            running = ~sim.done
            r, _, _ = sim.step(seqs[:, h])
            if h >= t:
                total += np.where(running, gamma ** (h - t) * r[:, 0], 0.0)
        best[a] = total.max()
    return best


@pytest.mark.parametrize("continuous", [False, True], ids=["episodic", "continuous"])
@pytest.mark.parametrize(("cfg", "seed"), list(_small_cases())[::3])
def test_optimal_action_values_equal_brute_force_returns(cfg, seed, continuous):
    """Q*_0(start, a) and Q*_1 after a first move: the best return over all sequences."""
    gamma = 0.9
    cfg = cfg.replace(continuous=continuous)
    episode = generate_episode(cfg, seed)
    world = World(cfg, [episode])
    q = optimal_action_values(world, gamma)
    assert q.shape == (1, cfg.max_steps, 9, cfg.grid_size, cfg.grid_size)
    r, c = world.agent_pos[0, 0]
    np.testing.assert_allclose(q[0, 0, :, r, c], _brute_force_returns(cfg, episode, [], gamma),
                               atol=1e-6)
    first = int(np.flatnonzero(world.action_mask()[0, 0])[-1])
    world.step(np.array([[first]]))
    if world.done[0]:
        return
    r, c = world.agent_pos[0, 0]
    later = optimal_action_values(world, gamma)
    np.testing.assert_allclose(later[0, 0], q[0, 1], atol=1e-6)  # the same table, shifted
    np.testing.assert_allclose(q[0, 1, :, r, c],
                               _brute_force_returns(cfg, episode, [first], gamma), atol=1e-6)


def test_optimal_action_values_agree_with_the_em_plan():
    cfg = EnvConfig(split="test")
    world = World.from_seeds(cfg, range(40))
    q = optimal_action_values(world, 0.99)
    pos = world.agent_pos[:, 0]
    best = q[np.arange(40), 0, :, pos[:, 0], pos[:, 1]].max(axis=1)
    never = sum(cfg.reward_step * 0.99 ** i for i in range(cfg.max_steps))
    for plan, value in zip([optimal_plan(cfg, e) for e in world.episodes], best):
        if plan.success_step is None:
            assert value == pytest.approx(never, abs=1e-5)
        else:
            h = plan.success_step
            want = sum(cfg.reward_step * 0.99 ** i for i in range(h - 1)) + 0.99 ** (h - 1)
            assert value == pytest.approx(want, abs=1e-5)
    with pytest.raises(ValueError, match="n_agents=1"):
        optimal_action_values(World.from_seeds(EnvConfig(n_agents=2), [0]), 0.99)


@pytest.mark.parametrize(("gamma", "message"), [
    (float("nan"), r"must be in \[0, 1\], got nan"),  # gave NaN Q values
    (5, r"must be in \[0, 1\], got 5"),
    (-0.1, r"must be in \[0, 1\], got -0.1"),
    ("0.9", r"must be a number, got '0.9'"),
    (True, r"must be a number, got True"),
])
def test_optimal_action_values_bad_gamma_is_named(gamma, message):
    world = World.from_seeds(EnvConfig(split="test"), [0])
    with pytest.raises(ValueError, match=f"optimal_action_values gamma {message}"):
        optimal_action_values(world, gamma)
    assert world.t == 0
    for edge in (0, 1.0):  # both ends are discounts: myopic, and undiscounted
        assert np.isfinite(optimal_action_values(world, edge)).all()


# 87, 105, 236: the best plan sacrifices an agent (the search's crash branch)
@pytest.mark.parametrize("seed", [*range(12), 87, 105, 236])
def test_two_agent_joint_search_equals_brute_force(seed):
    cfg = EnvConfig(n_nodes=10, n_agents=2, grid_size=8, max_steps=2, comm_range=2.5,
                    obstacle_density=0.1, split="test")
    episode = generate_episode(cfg, seed)
    plan, brute = optimal_plan(cfg, episode), brute_force_plan(cfg, episode)
    assert plan.exact
    assert plan.key()[:3] == brute.key()[:3]  # success step, or peak FNC
    assert _play(cfg, episode, plan.actions).key()[:3] == plan.key()[:3]


def test_many_agents_best_response_plays_as_planned():
    cfg = EnvConfig(n_nodes=20, n_agents=3, grid_size=12, max_steps=6, comm_range=3.0,
                    split="test")
    for seed in range(3):
        episode = generate_episode(cfg, seed)
        plan = optimal_plan(cfg, episode)
        assert not plan.exact
        assert _play(cfg, episode, plan.actions).key() == plan.key()


@pytest.mark.parametrize("seed", [81, 101])
def test_three_agent_best_response_finds_the_brute_force_optimum(seed):
    """Three agents, two steps: staying fails, and the best-response search finds a
    success at step 2 in which every agent moves, as good as all 9 ** 6 sequences."""
    cfg = EnvConfig(n_nodes=12, n_agents=3, grid_size=8, max_steps=2, comm_range=2.5,
                    obstacle_density=0.1, split="test")
    episode = generate_episode(cfg, seed)
    plan, brute = optimal_plan(cfg, episode), brute_force_plan(cfg, episode)
    stay = _play(cfg, episode, np.zeros((cfg.max_steps, 3), np.int64))
    assert not plan.exact and stay.success_step is None
    assert plan.key()[:3] == brute.key()[:3] == (0, 2, 0.0)
    assert (plan.actions != 0).any(axis=0).all()
    assert _play(cfg, episode, plan.actions).key() == plan.key()


@pytest.mark.parametrize("chunk", [1, 4])
def test_exhaustive_batched_equals_single(monkeypatch, chunk):
    """Planning six worlds at once gives each its own plan, with the FNC fields computed a
    world at a time (the default) or four at a time."""
    from baselines import exhaustive
    from baselines.exhaustive import optimal_plans

    cfg = EnvConfig(split="test")
    episodes = [generate_episode(cfg, s) for s in range(6)]
    single = [optimal_plan(cfg, e) for e in episodes]
    monkeypatch.setattr(exhaustive, "_CHUNK", chunk)
    batched = optimal_plans(World(cfg, episodes))
    assert [p.key() for p in batched] == [p.key() for p in single]
    assert [p.actions.tolist() for p in batched] == [p.actions.tolist() for p in single]
    assert len({p.key() for p in single}) > 1  # the episodes differ


def test_exhaustive_never_beaten():
    planners = ["exhaustive", NSGA2Policy(pop_size=16, n_gen=6), "fnc-bfs", "greedy",
                "random", NSGA2Policy(receding=True, pop_size=8, n_gen=3, horizon=3)]
    res = compare(planners, episodes=12, seed=7,
                  env_overrides={"grid_size": 14, "n_nodes": 20, "max_steps": 8,
                                 "comm_range": 4.0})
    em = {e.index: e for e in res.by_planner("exhaustive")}
    assert all(e.outcome != "crash" for e in em.values())
    for name in res.planners[1:]:
        for e in res.by_planner(name):
            best = em[e.index]
            assert e.outcome != "error", e.error
            if e.outcome == "success":
                assert best.outcome == "success" and best.steps <= e.steps, (name, e)
            elif best.outcome != "success":
                assert e.peak_fnc <= best.peak_fnc + 1e-9, (name, e)


def test_exhaustive_policy_plays_its_plan():
    env = UanetParallelEnv(split="test")
    policy = ExhaustivePolicy()
    obs, infos = env.reset(seed=3)
    policy.reset(env)
    played = []
    while env.agents:
        actions = checked_actions(policy, obs, infos)
        played.append(actions["uav_0"])
        obs, _, _, _, infos = env.step(actions)
    plan = policy.plan
    assert plan.success_step is not None  # episode 3 is solvable: the plan is played out
    assert env.world.outcome()[0] == "success" and env.world.t == plan.success_step
    assert played == plan.actions[:, 0].tolist()
    assert infos["uav_0"]["fnc"] == pytest.approx(plan.final_fnc, abs=1e-9)


# --- NSGA-II ----------------------------------------------------------------------------
NSGA_CFG = EnvConfig(n_nodes=20, grid_size=14, max_steps=8, comm_range=4.0, split="test")


def test_nsga2_reproducible_with_fixed_seed():
    episode = generate_episode(NSGA_CFG, 5)
    a = nsga2_plan(NSGA_CFG, episode, pop_size=12, n_gen=5, seed=11)
    b = nsga2_plan(NSGA_CFG, episode, pop_size=12, n_gen=5, seed=11)
    assert a.shape == (NSGA_CFG.max_steps, 1) and a.dtype.kind == "i"
    np.testing.assert_array_equal(a, b)
    assert ((a >= 0) & (a < 9)).all()


def test_nsga2_policy_reproducible_and_crash_free():
    kwargs = {k: getattr(NSGA_CFG, k) for k in ("n_nodes", "grid_size", "max_steps",
                                                "comm_range", "split")}
    runs = []
    for _ in range(2):
        env = UanetParallelEnv(**kwargs)
        policy = NSGA2Policy(pop_size=12, n_gen=4, seed=2)
        actions = []
        for seed in (1, 2):
            obs, infos = env.reset(seed=seed)
            policy.reset(env)
            while env.agents:
                act = checked_actions(policy, obs, infos)
                actions.append(act["uav_0"])
                obs, _, _, _, infos = env.step(act)
            assert env.world.outcome()[0] != "crash"
        runs.append(actions)
    assert runs[0] == runs[1]


def test_nsga2_receding_mode_is_not_privileged_and_runs():
    policy = NSGA2Policy(receding=True, pop_size=6, n_gen=2, horizon=3)
    assert not policy.privileged and policy.name == "nsga2-rh"
    assert NSGA2Policy().privileged
    res = compare([policy], episodes=2, seed=0,
                  env_overrides={"grid_size": 12, "n_nodes": 15, "max_steps": 5})
    assert all(e.outcome in ("success", "timeout") for e in res.episodes)


def test_rollout_counts_crashes_and_success():
    for seed in range(100):  # an episode whose agent starts beside an obstacle or the edge
        episode = generate_episode(NSGA_CFG, seed)
        bad = np.flatnonzero(World(NSGA_CFG, [episode]).action_mask()[0, 0] == 0)
        if bad.size:
            break
    assert bad.size, "no episode with a forbidden first move in seeds 0-99"
    plan = optimal_plan(NSGA_CFG, episode)
    acts = np.zeros((2, NSGA_CFG.max_steps, 1), np.int64)
    acts[0, :len(plan.actions)] = plan.actions
    acts[1, 0] = bad[0]  # row 1 crashes on its first move
    out = rollout(NSGA_CFG, episode, acts)
    assert out.crashes[0] == 0
    assert out.steps[0] == (plan.success_step or NSGA_CFG.max_steps + 1)
    assert out.crashes[1] == 1 and out.steps[1] == NSGA_CFG.max_steps + 1  # never succeeded


# SMALL's episodes cut to two steps (9 ** 2 = 81 sequences): the optimum succeeds after
# one step (4, 13, 102), after two (10, 203) or only lifts the peak FNC (105, 107, 200,
# 300, 305) over staying put; in 0, 101, 201 and 302 staying is as good as anything.
TINY_SEEDS = (0, 4, 10, 13, 101, 102, 105, 107, 200, 201, 203, 300, 302, 305)


def _tiny_cases():
    for n, g, _, r, seeds in SMALL:
        cfg = EnvConfig(n_nodes=n, grid_size=g, max_steps=2, comm_range=r, split="test",
                        obstacle_density=0.1)
        for s in seeds:
            if s in TINY_SEEDS:
                yield pytest.param(cfg, s, id=f"n{n}-g{g}-T2-s{s}")


@pytest.mark.parametrize(("cfg", "seed"), list(_tiny_cases()))
def test_nsga2_plan_is_the_brute_force_optimum_on_tiny_episodes(cfg, seed):
    """With 81 sequences, 24 x 8 generations find the best: the plan it returns, played in
    the env, has the brute-force optimum's success step, or its peak FNC (NSGA-II's two
    objectives) and then its final FNC, and so never loses to staying put. (These cases
    do not need the final-FNC tie-break; test_nsga2_breaks_ties_... tests it.)"""
    episode = generate_episode(cfg, seed)
    brute = brute_force_plan(cfg, episode)
    stay = _play(cfg, episode, np.zeros((cfg.max_steps, 1), np.int64))
    assert brute.key() <= stay.key()
    assert (brute.key()[:3] < stay.key()[:3]) == (seed not in (0, 101, 201, 302))
    plan = nsga2_plan(cfg, episode, pop_size=24, n_gen=8, seed=3)
    assert plan.shape == (cfg.max_steps, 1)
    assert _play(cfg, episode, plan).key() == brute.key()


def test_best_member_order():
    """Crash-free first, then the timing objective, then the peak, then the final FNC."""
    f = np.array([[-0.9, 2.0], [-0.5, 1.0], [-0.9, 1.0], [-0.9, 1.0], [-1.0, 1.0]])
    crashes = np.array([0, 0, 0, 0, 1])
    assert best_member(f, crashes, np.array([0.0, 0.0, 0.2, 0.7, 1.0])) == 3
    assert best_member(f, crashes, np.array([0.0, 0.0, 0.7, 0.2, 1.0])) == 2
    assert best_member(f[:2], crashes[:2], np.array([1.0, 0.0])) == 1  # timing before peak


TIE_CFG = EnvConfig(n_nodes=12, grid_size=10, max_steps=4, comm_range=2.5, split="test",
                    obstacle_density=0.1)


@pytest.mark.parametrize("seed", [6, 7, 38])
def test_nsga2_breaks_ties_of_its_objectives_by_the_final_fnc(seed):
    """Among the final population's crash-free members with the best objectives, the plan
    NSGA-II returns ends, played in the env, at the highest FNC; in these episodes some
    tied member ends lower (so the tie-break decides)."""
    episode = generate_episode(TIE_CFG, seed)
    plans, f, crashes, _ = nsga2_population(TIE_CFG, episode, pop_size=24, n_gen=8, seed=3)
    played = [_play(TIE_CFG, episode, p) for p in plans]
    best = min(tuple(f[i][::-1]) for i in range(len(plans)) if crashes[i] == 0)
    tied = [i for i in range(len(plans)) if crashes[i] == 0 and tuple(f[i][::-1]) == best]
    finals = [played[i].final_fnc for i in tied]
    chosen = _play(TIE_CFG, episode, nsga2_plan(TIE_CFG, episode, pop_size=24, n_gen=8, seed=3))
    assert chosen.final_fnc == max(finals) > min(finals)


@pytest.mark.parametrize("seed", [7, 11, 12, 17, 19])
def test_nsga2_in_continuous_mode_maximises_the_steps_at_the_threshold(seed):
    """Continuous mode is judged by the steps that end at the threshold: NSGA-II's plan,
    played in the env, has as many as the exact method's (tested against brute force).
    In these episodes the first-success objective of the other mode gets one step fewer."""
    cfg = TIE_CFG.replace(continuous=True, threshold=0.6)
    episode = generate_episode(cfg, seed)

    def steps_above(actions):
        env = UanetParallelEnv(**{f: getattr(cfg, f) for f in (
            "n_nodes", "grid_size", "max_steps", "comm_range", "split", "obstacle_density",
            "continuous", "threshold")})
        env.reset(options={"episode": episode})
        for row in actions:
            if not env.agents:
                break
            env.step({"uav_0": int(row[0])})
        assert env.world.alive[0].all()
        return int(env.world.steps_above[0])

    em = optimal_plan(cfg, episode)
    plan = nsga2_plan(cfg, episode, pop_size=24, n_gen=8, seed=3)
    assert steps_above(plan) == steps_above(em.actions) >= 2


@pytest.mark.parametrize("kwargs, message", [
    ({"pop_size": 1}, "pop_size must be >= 2, got 1"),
    ({"n_gen": 0}, "n_gen must be >= 1, got 0"),
    ({"horizon": 2.5}, "horizon must be an int, got 2.5"),
    ({"seed": -1}, "seed must be >= 0, got -1"),
    ({"discount": 1.5}, r"discount must be in \[0, 1\], got 1.5"),
])
def test_nsga2_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=f"NSGA2Policy {message}"):
        NSGA2Policy(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"pop_size": 0}, "pop_size must be >= 2, got 0"),  # gave IndexError
    ({"pop_size": 4.0}, "pop_size must be an int, got 4.0"),
    ({"n_gen": 0}, "n_gen must be >= 1, got 0"),  # pymoo's ZeroDivisionError
    ({"seed": -1}, "seed must be >= 0, got -1"),  # numpy's unnamed error
    ({"seed": "1"}, "seed must be an int, got '1'"),
    ({"discount": float("nan")}, r"discount must be in \[0, 1\], got nan"),
])
def test_nsga2_plan_bad_settings(kwargs, message, monkeypatch):
    import baselines.nsga2

    def no_search(*args, **kw):  # pragma: no cover - reached only if a check is missing
        raise AssertionError("the search ran")

    monkeypatch.setattr(baselines.nsga2, "minimize", no_search)
    with pytest.raises(ValueError, match=f"nsga2_plan {message}"):
        nsga2_plan(NSGA_CFG, generate_episode(NSGA_CFG, 5), **kwargs)


# --- heuristics -------------------------------------------------------------------------
def test_grid_distances_match_a_plain_bfs():
    rng = np.random.default_rng(0)
    free = rng.random((9, 9)) > 0.3
    free[4, 4] = True
    dist = grid_distances(free, (4, 4))
    expect = np.full((9, 9), -1)
    expect[4, 4] = 0
    queue = [(4, 4)]
    while queue:
        r, c = queue.pop(0)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if 0 <= rr < 9 and 0 <= cc < 9 and free[rr, cc] and expect[rr, cc] < 0:
                    expect[rr, cc] = expect[r, c] + 1
                    queue.append((rr, cc))
    np.testing.assert_array_equal(dist, expect)


def test_compiled_grid_distances_equal_the_numpy_frontier_loop(monkeypatch):
    """Random maps, start cells free or not, non-square ones: the compiled queue BFS and
    the numpy path it replaces give the same distances."""
    import baselines.heuristics as heuristics

    rng = np.random.default_rng(1)
    cases = []
    for _ in range(200):
        shape = (int(rng.integers(1, 14)), int(rng.integers(1, 14)))
        free = rng.random(shape) > rng.random()
        cases.append((free, (int(rng.integers(shape[0])), int(rng.integers(shape[1])))))
    assert heuristics.numba is not None, "numba is a dependency: the compiled BFS must load"
    fast = [grid_distances(free, start) for free, start in cases]
    monkeypatch.setattr(heuristics, "numba", None)
    for (free, start), got in zip(cases, fast, strict=True):
        np.testing.assert_array_equal(got, grid_distances(free, start))


@pytest.mark.parametrize("policy_cls", [RandomPolicy, GreedyPolicy, FncBfsPolicy])
def test_heuristics_never_crash_and_are_deterministic(policy_cls):
    runs = []
    for _ in range(2):
        res = compare([policy_cls()], episodes=4, seed=20,
                      env_overrides={"grid_size": 16, "n_nodes": 25, "max_steps": 10})
        assert all(e.outcome in ("success", "timeout") for e in res.episodes)
        runs.append([(e.outcome, e.steps, e.final_fnc) for e in res.episodes])
    assert runs[0] == runs[1]


def play_hand_episode(policy, env, episode):
    """Play ``episode`` (one agent): outcome, steps, actions and the agent's cells."""
    obs, infos = env.reset(options={"episode": episode})
    policy.reset(env)
    actions, path = [], [tuple(env.world.agent_pos[0, 0].tolist())]
    while env.agents:
        act = checked_actions(policy, obs, infos)
        actions.append(act["uav_0"])
        obs, _, _, _, infos = env.step(act)
        path.append(tuple(env.world.agent_pos[0, 0].tolist()))
    return infos["uav_0"]["outcome"], infos["uav_0"]["step"], actions, path


# two static nodes 4 cells apart on row 5; at range 2 only (5, 3) links both
STATIC_PAIR = np.tile(np.array([[[5, 1], [5, 5]]]), (9, 1, 1))


@pytest.mark.parametrize(("comm_range", "start", "action"), [
    (2.0, (6, 2), 2),  # NE to (5, 3) links both (FNC 1); staying links one (1/3)
    (2.5, (5, 2), 2),  # NE, E and SE all reach FNC 1: the lowest action number
    (2.0, (9, 3), 0),  # every move and staying give FNC 0: stay
])
def test_greedy_takes_the_best_neighbouring_cell(comm_range, start, action):
    env = UanetParallelEnv(n_nodes=3, grid_size=10, comm_range=comm_range, max_steps=8)
    outcome, steps, actions, _ = play_hand_episode(GreedyPolicy(), env,
                                                   hand_episode(STATIC_PAIR, start))
    assert actions[0] == action
    assert (outcome, steps) == (("success", 1) if action else ("timeout", 8))


def test_fnc_bfs_walks_a_shortest_path_round_an_obstacle_to_the_relay_cell():
    """The relay cell (5, 3) is 4 king moves away, the straight way north blocked at (8, 3):
    fnc-bfs walks there (first moves in action order among shortest paths) and succeeds
    at step 4, where the one-step greedy sees FNC 0 everywhere around it and stays."""
    env = UanetParallelEnv(n_nodes=3, grid_size=10, comm_range=2.0, max_steps=8)
    episode = hand_episode(STATIC_PAIR, (9, 3), obstacles=[(8, 3)])
    outcome, steps, actions, path = play_hand_episode(FncBfsPolicy(), env, episode)
    assert (outcome, steps) == ("success", 4)
    assert actions == [2, 1, 1, 8] and path == [(9, 3), (8, 4), (7, 4), (6, 4), (5, 3)]
    assert play_hand_episode(GreedyPolicy(), env, episode)[:2] == ("timeout", 8)


@pytest.mark.parametrize("make", [GreedyPolicy, FncBfsPolicy, ExhaustivePolicy,
                                  lambda: NSGA2Policy(receding=True), RandomPolicy])
@pytest.mark.parametrize("reset", [False, True])
def test_planners_asked_before_an_episode_say_so(make, reset):
    """A planner asked before ``reset(env)``, or reset with an env never reset, raises a
    RuntimeError that names it, not an AttributeError from inside."""
    policy = make()
    obs = {"uav_0": {"action_mask": np.ones(9, np.int8)}}
    message = rf"policy {policy.name!r}: call reset\(env\)"
    if reset:
        with pytest.raises(RuntimeError, match=message):
            policy.reset(UanetParallelEnv())
            policy.act(obs, {"uav_0": {}})
    elif isinstance(policy, RandomPolicy):  # its act needs only the mask and its seed
        assert 0 <= policy.act(obs, {"uav_0": {}})["uav_0"] < 9
    else:
        with pytest.raises(RuntimeError, match=message):
            policy.act(obs, {"uav_0": {}})


def test_an_exhaustive_success_plan_is_a_shortest_path_that_moves_first_then_waits():
    """The EM reaches its success cell by a shortest king-move path, its moves first,
    then stays until the nodes come (the plan the module docstring describes)."""
    from uanet_swarm.core import ACTION_DELTAS, STAY

    cfg = EnvConfig(split="test")
    checked = 0
    for seed in range(30):
        episode = generate_episode(cfg, seed)
        plan = optimal_plan(cfg, episode)
        if plan.success_step is None:
            continue
        actions = plan.actions[:, 0]
        end = episode.agent_start[0].astype(int) + ACTION_DELTAS[actions].sum(axis=0)
        distance = int(np.abs(end - episode.agent_start[0]).max())
        moves = np.flatnonzero(actions != STAY)
        assert moves.tolist() == list(range(distance)), (seed, actions.tolist())
        checked += 1
    assert checked >= 8


NSGA_SMALL = dict(grid_size=12, n_nodes=15, max_steps=5, comm_range=3.5)


def test_nsga2_peak_is_discounted_from_the_first_step():
    """``rollout``'s peak is max_h discount ** (h - 1) FNC after step h: step 1 counts
    in full."""
    cfg = EnvConfig(**NSGA_SMALL)
    episode = generate_episode(cfg, 3)
    world, fncs = World(cfg, [episode]), []
    while not world.done[0]:
        world.step(np.zeros((1, 1), np.int64))
        fncs.append(float(world.fnc[0]))
    assert fncs[0] > 0
    stays = np.zeros((1, cfg.max_steps, 1), np.int64)
    for discount in (1.0, 0.5):
        got = rollout(cfg, episode, stays, discount=discount).peak[0]
        assert got == pytest.approx(max(discount ** h * f for h, f in enumerate(fncs)))


def test_nsga2_picks_the_earliest_feasible_success_and_seeds_a_stay_member(monkeypatch):
    """From the final population: crash-free members only, the earliest success first,
    then the higher FNC (objectives ``(-peak, steps)``, constraint ``crashes <= 0``).
    The first population holds the 'always stay' member."""
    import baselines.nsga2 as nsga2_module

    cfg = EnvConfig(**NSGA_SMALL)
    episode = generate_episode(cfg, 3)
    seen = {}

    class Population:
        def __init__(self, arrays):
            self.arrays = arrays

        def get(self, key):
            return self.arrays[key]

    def final_population(problem, algorithm, termination, seed, verbose):
        seen["sampling"] = np.asarray(algorithm.initialization.sampling)
        result = type("Result", (), {})()
        result.pop = Population({
            "X": np.stack([np.full(problem.n_var, v) for v in (1.0, 2.0, 3.0)]),
            "F": np.array([[-0.95, 5.0], [-0.90, 3.0], [-0.99, 2.0]]),
            "G": np.array([[0.0], [0.0], [1.0]]),  # the third member crashes
            "final": np.zeros(3)})  # the tie-break's final FNC, no tie here
        return result

    monkeypatch.setattr(nsga2_module, "minimize", final_population)
    plan = nsga2_plan(cfg, episode, pop_size=4, n_gen=1)
    assert plan.shape == (cfg.max_steps, 1) and (plan == 2).all()
    assert seen["sampling"].shape == (4, cfg.max_steps) and (seen["sampling"][0] == 0).all()


def test_nsga2_receding_plans_the_steps_left_with_a_seed_per_episode_and_step(monkeypatch):
    import baselines.nsga2 as nsga2_module

    calls = []
    plan = nsga2_module.nsga2_plan

    def spy(config, episode, pop_size, n_gen, seed, discount):
        calls.append((config.max_steps, seed))
        return plan(config, episode, pop_size, n_gen, seed, discount)

    monkeypatch.setattr(nsga2_module, "nsga2_plan", spy)
    env = UanetParallelEnv(**NSGA_SMALL)
    policy = NSGA2Policy(receding=True, pop_size=4, n_gen=1, horizon=3)
    first_seeds = []
    for seed in (1, 2):
        calls.clear()
        obs, infos = env.reset(seed=seed)
        policy.reset(env)
        steps = []
        while env.agents:
            steps.append(env.world.t)
            obs, _, _, _, infos = env.step(policy.act(obs, infos))
        assert [c[0] for c in calls] == [min(3, 5 - t) for t in steps]
        assert len({c[1] for c in calls}) == len(calls)  # a seed per step
        first_seeds.append(calls[0][1])
    assert first_seeds[0] != first_seeds[1]  # and per episode


def test_foresight_benchmark_joint_planning_with_the_whole_future_is_the_oracle():
    """benchmarks/foresight.py --agents 2: re-planned on the whole true future, the joint
    search succeeds exactly where the two-agent exhaustive plan does, and wherever the
    independent planners succeed (their moves are one plan the oracle considers)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "foresight", Path(__file__).resolve().parents[1] / "benchmarks" / "foresight.py")
    foresight = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(foresight)
    cfg = EnvConfig(split="test", n_agents=2, n_nodes=12, grid_size=10, max_steps=4,
                    comm_range=2.5)
    seeds = range(20)  # 14 joint successes, 10 independent ones, 4 of them joint only
    joint = foresight.two_agent_success(cfg, seeds, cfg.max_steps, joint=True)
    alone = foresight.two_agent_success(cfg, seeds, cfg.max_steps, joint=False)
    oracle = [optimal_plans(World.from_seeds(cfg, [s]))[0].success_step is not None
              for s in seeds]
    assert joint.tolist() == oracle and 0 < sum(oracle) < len(seeds)
    assert not (alone & ~joint).any() and (joint & ~alone).any()
    world = World.from_seeds(cfg, [0])
    world.step(np.zeros((1, 2), np.int64))  # t = 1: three steps left
    traj = world.trajectories[0]
    now, one = foresight.known_future(world, 0), foresight.known_future(world, 1)
    assert now.shape == one.shape == (3, 10, 2)
    assert (now == traj[1]).all()  # the present, held
    assert (one == traj[2]).all()  # one true step, then held there
    np.testing.assert_array_equal(foresight.known_future(world, 9), traj[2:])


def _foresight():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "foresight", Path(__file__).resolve().parents[1] / "benchmarks" / "foresight.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_foresight_rows_whole_future_is_the_oracle_and_current_flights_are_held():
    """One agent: re-planned on the whole true future it succeeds exactly where EM does;
    ``current_flights`` is each slot's true cells up to its next handover and its last
    cell before it after that (rebuilt here from the replay and its handover marks)."""
    foresight = _foresight()
    cfg = EnvConfig(split="test", n_nodes=14, grid_size=10, max_steps=5, comm_range=2.5)
    seeds = range(24)
    whole = foresight.success_rate(cfg, seeds, cfg.max_steps)
    oracle = [optimal_plan(cfg, generate_episode(cfg, s)).success_step is not None
              for s in seeds]
    assert whole.tolist() == oracle and 0 < sum(oracle) < len(seeds)
    world = World.from_seeds(EnvConfig(split="test"), [3])  # the default replay: handovers
    world.step(np.zeros((1, 1), np.int64))
    world.step(np.zeros((1, 1), np.int64))
    t, traj = world.t, world.trajectories[0]
    handover = world.episodes[0].mobility.handover
    held = foresight.current_flights(world, t)
    assert handover[t + 1:].any()  # some slot changes flight in what is left
    for slot in range(traj.shape[1]):
        later = np.flatnonzero(handover[t + 1:, slot])
        end = t + 1 + later[0] if later.size else traj.shape[0]  # its next flight's row
        expected = traj[t + 1:, slot].copy()
        expected[end - t - 1:] = traj[end - 1, slot]
        np.testing.assert_array_equal(held[:, slot], expected)
    # merged: a handed-over slot sits on the cell of a slot still on its known flight
    merged = foresight.merged_flights(world, t)
    handed = np.cumsum(handover[t + 1:], axis=0) > 0
    for h in range(len(held)):
        np.testing.assert_array_equal(merged[h, ~handed[h]], held[h, ~handed[h]])
        known = {tuple(c) for c in held[h, ~handed[h]].tolist()}
        assert all(tuple(c) in known for c in merged[h, handed[h]].tolist())
    assert handed.any()
    # sampled futures change a slot only from its next handover on, to a training track
    tracks = [np.array([[0, 0], [0, 1]], np.int16), np.array([[5, 5]], np.int16)]
    futures = foresight.sampled_flights(world, t, held, tracks, 3, np.random.default_rng(0))
    first = np.where(handover[t + 1:].any(axis=0), handover[t + 1:].argmax(axis=0), len(held))
    for slot in range(traj.shape[1]):
        before = slice(0, first[slot])
        assert (futures[:, before, slot] == held[None, before, slot]).all()
        for k in range(3):
            drawn = futures[k, first[slot]:, slot]
            assert any(np.array_equal(drawn, track[np.minimum(np.arange(len(drawn)),
                                                              len(track) - 1)])
                       for track in tracks)  # from its start, held at its end


def test_foresight_vote_move_on_the_true_future_is_an_optimal_first_move():
    """Given only the true future, ``vote_move``'s move keeps the earliest success EM finds
    (played on by EM from there), and it is None where no success is reachable."""
    foresight = _foresight()
    cfg = EnvConfig(split="test", n_nodes=14, grid_size=10, max_steps=5, comm_range=2.5)
    seen = {True: 0, False: 0}
    for seed in range(24):
        episode = generate_episode(cfg, seed)
        world = World(cfg, [episode])
        best = optimal_plan(cfg, episode).success_step
        move = foresight.vote_move(world.trajectories[0, 1:][None], world, cfg.threshold)
        seen[best is not None] += 1
        if best is None:
            assert move is None
            continue
        world.step(np.array([[move]]))
        if world.success[0]:
            assert best == 1, seed
        else:  # EM from step 1 on counts its steps from there
            rest = optimal_plans(world)[0].success_step
            assert rest is not None and 1 + rest == best, seed
    assert seen[True] and seen[False]


@pytest.mark.parametrize("n_nodes, grid_size, max_steps, comm_range, threshold", [
    (10, 8, 3, 2.5, 0.6), (12, 10, 4, 3.0, 0.8), (14, 9, 3, 3.5, 0.9)])
def test_continuous_mode_oracle_has_the_most_steps_at_threshold_of_all_sequences(
        n_nodes, grid_size, max_steps, comm_range, threshold):
    """Continuous mode, one agent: the EM plan spans every step and ends as many of them
    at/above the threshold as the best of all 9^T action sequences, simulated literally
    in one batched World; played in the env it gets that count."""
    import itertools

    cfg = EnvConfig(n_nodes=n_nodes, grid_size=grid_size, max_steps=max_steps,
                    comm_range=comm_range, threshold=threshold, continuous=True,
                    split="test", mobility="synthetic")
    seqs = np.array(list(itertools.product(range(9), repeat=max_steps)), np.int64)
    counts = []
    for seed in range(6):
        episode = World.from_seeds(cfg, [seed]).episodes[0]
        every = World(cfg, [episode] * len(seqs))
        for h in range(max_steps):
            every.step(seqs[:, h:h + 1])
        best = int(np.where(every.alive[:, 0], every.steps_above, -1).max())
        plan = optimal_plan(cfg, episode)
        assert plan.actions.shape == (max_steps, 1) and plan.exact
        env = UanetParallelEnv(
            n_nodes=n_nodes, grid_size=grid_size, max_steps=max_steps, comm_range=comm_range,
            threshold=threshold, continuous=True, split="test", mobility="synthetic")
        policy = ExhaustivePolicy()
        observations, infos = env.reset(options={"episode": episode})
        policy.reset(env)
        while env.agents:
            observations, _, _, _, infos = env.step(policy.act(observations, infos))
        assert infos["uav_0"]["steps_above"] == best
        counts.append(best)
    assert len(set(counts)) > 1  # episodes of several kinds


@pytest.mark.parametrize("collision", ["allow", "block"])
def test_continuous_mode_oracle_of_two_agents_against_every_joint_sequence(collision):
    """Continuous mode, two agents: the plan spans every step. Agents that may share a
    cell ("allow"): exactly the most steps at threshold of all 81^2 joint sequences in
    which neither crashes (simulated literally), on all 24 episodes. Under "block":
    best-response rounds, never above the best sequence nor below both staying, and
    the best in 21 of the 24 (not guaranteed: ``exact`` False)."""
    import itertools

    seqs = np.array(list(itertools.product(range(9), repeat=4)), np.int64).reshape(-1, 2, 2)
    found = []
    for n_nodes, grid_size, comm_range, threshold in [(10, 8, 2.5, 0.6), (12, 10, 3.0, 0.8),
                                                       (14, 9, 3.5, 0.9)]:
        cfg = EnvConfig(n_nodes=n_nodes, n_agents=2, grid_size=grid_size, max_steps=2,
                        comm_range=comm_range, threshold=threshold, continuous=True,
                        split="test", mobility="synthetic", agent_collision=collision)
        for seed in range(8):
            episode = World.from_seeds(cfg, [seed]).episodes[0]
            every, stay, played = (World(cfg, [episode] * len(seqs)), World(cfg, [episode]),
                                   World(cfg, [episode]))
            plan = optimal_plan(cfg, episode)
            assert plan.actions.shape == (2, 2) and plan.exact == (collision == "allow")
            for h in range(2):
                every.step(seqs[:, h])
                stay.step(np.zeros((1, 2), np.int64))
                played.step(plan.actions[h][None])
            best = int(np.where(every.alive.all(axis=1), every.steps_above, -1).max())
            got = int(played.steps_above[0])
            assert played.alive[0].all() and int(stay.steps_above[0]) <= got <= best
            found.append(got == best)
    assert sum(found) == (24 if collision == "allow" else 21)


def test_continuous_mode_plans_made_after_a_success_count_their_own_first_success():
    """Planning mid-episode in continuous mode, after the threshold was reached once (the
    world's ``success`` stays True): a plan's ``success_step`` is the first of its own
    steps that ends at the threshold, as replaying it shows, for one and two agents."""
    for n_agents, collision in ((1, "allow"), (2, "allow"), (2, "block")):
        cfg = EnvConfig(n_nodes=14, n_agents=n_agents, grid_size=10, max_steps=6,
                        comm_range=3.0, threshold=0.7, continuous=True, split="test",
                        mobility="synthetic", agent_collision=collision)
        checked = 0
        for seed in range(40):
            world = World.from_seeds(cfg, [seed])
            first = optimal_plans(world)[0]
            if first.success_step is None or first.success_step >= cfg.max_steps - 1:
                continue
            for row in first.actions[:first.success_step]:
                world.step(row[None])
            assert world.success[0]
            again = optimal_plans(world)[0]
            replay = world.clone()
            above = []
            for row in again.actions:
                before = int(replay.steps_above[0])
                replay.step(row[None])
                above.append(int(replay.steps_above[0]) > before)
            want = above.index(True) + 1 if any(above) else None
            assert again.success_step == want, (n_agents, collision, seed)
            checked += 1
        assert checked >= 5
