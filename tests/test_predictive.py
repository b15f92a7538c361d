"""The constant-velocity forecast and the fnc-predict planner."""

from __future__ import annotations

import numpy as np
import pytest

import uanet_swarm
from baselines.exhaustive import ExhaustivePolicy
from baselines.predictive import PredictivePolicy
from policies.base import checked_actions
from uanet_swarm.mobility.forecast import forecast


def test_forecast_extrapolates_straight_tracks_and_ignores_handovers():
    t = np.arange(5)
    moving = np.stack([10 - t, 3 + 0 * t], axis=1)  # north, one cell a step
    parked = np.stack([5 + 0 * t, 5 + 0 * t], axis=1)
    jumped = np.array([[0, 0], [0, 1], [20, 20], [20, 20], [20, 20]])  # handover at t=2
    history = np.stack([moving, parked, jumped], axis=1)  # (5, 3, 2)
    guess = forecast(history, horizon=3, grid_size=32, window=4)
    assert guess.shape == (3, 3, 2)
    np.testing.assert_array_equal(guess[:, 0], [[5, 3], [4, 3], [3, 3]])
    np.testing.assert_array_equal(guess[:, 1], [[5, 5]] * 3)
    np.testing.assert_array_equal(guess[:, 2], [[20, 20]] * 3)  # no velocity from the jump
    edge = forecast(np.array([[[1, 0]], [[0, 0]]]), horizon=3, grid_size=32)
    assert edge.min() >= 0  # clipped to the map
    only_now = forecast(history[:1], horizon=2, grid_size=32)
    np.testing.assert_array_equal(only_now, np.repeat(history[:1], 2, axis=0))


def play(policy, env, seed):
    obs, infos = env.reset(seed=seed)
    policy.reset(env)
    while env.agents:
        obs, _, _, _, infos = env.step(checked_actions(policy, obs, infos))
    return next(iter(infos.values()))


def test_predictive_never_crashes_and_never_beats_the_oracle():
    env = uanet_swarm.parallel_env(split="test")
    pred, oracle = PredictivePolicy(), ExhaustivePolicy()
    wins = 0
    for seed in range(12):
        mine = play(pred, env, seed)
        best = play(oracle, env, seed)
        assert mine["outcome"] != "crash"
        if mine["outcome"] == "success":
            wins += 1
            assert best["outcome"] == "success" and best["step"] <= mine["step"]
    assert wins >= 1


def test_predictive_meets_two_nodes_where_their_motion_will_line_them_up():
    """Two nodes cross on rows 2 and 6 (east and west, a cell a step) and line up in
    column 5 at step 5 only, where (4, 5) links both at range 2. Once their motion is seen
    fnc-predict heads there and succeeds at step 5, as the exhaustive method does; the
    present-only planners, which chase where the nodes are now, and staying all fail."""
    from baselines.heuristics import FncBfsPolicy, GreedyPolicy
    from policies import make_policy
    from tests.test_baselines import play_hand_episode
    from tests.test_env import hand_episode

    max_steps = 8
    nodes = np.array([[[2, t], [6, 10 - t]] for t in range(max_steps + 1)])
    env = uanet_swarm.parallel_env(n_nodes=3, grid_size=12, comm_range=2.0,
                                   max_steps=max_steps)
    episode = hand_episode(nodes, (7, 5), g=12)
    outcome, steps, _, path = play_hand_episode(PredictivePolicy(), env, episode)
    assert (outcome, steps) == ("success", 5) and path[5] == (4, 5)
    assert play_hand_episode(ExhaustivePolicy(), env, episode)[:2] == ("success", 5)
    for other in (FncBfsPolicy(), GreedyPolicy(), make_policy("stay")):
        assert play_hand_episode(other, env, episode)[:2] == ("timeout", max_steps)


def test_stay_never_moves():
    from policies import make_policy

    env = uanet_swarm.parallel_env(split="test")
    policy = make_policy("stay")
    obs, infos = env.reset(seed=2)
    start = env.world.agent_pos.copy()
    policy.reset(env)
    while env.agents:
        obs, _, _, _, infos = env.step(checked_actions(policy, obs, infos))
    assert np.array_equal(env.world.agent_pos, start)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"horizon": 1.5}, "horizon must be an int, got 1.5"),  # was truncated to 1
    ({"window": 2.7}, "window must be an int, got 2.7"),
    ({"horizon": True}, "horizon must be an int, got True"),
    ({"window": "3"}, "window must be an int, got '3'"),
    ({"horizon": None}, "horizon must be an int, got None"),
    ({"window": float("nan")}, "window must be an int, got nan"),
    ({"horizon": float("inf")}, "horizon must be an int, got inf"),
    ({"horizon": 0}, "horizon must be >= 1, got 0"),
    ({"window": -2}, "window must be >= 1, got -2"),
])
def test_predictive_bad_settings_are_named(kwargs, message):
    from baselines.harness import make_planners

    with pytest.raises(ValueError, match=f"PredictivePolicy {message}"):
        PredictivePolicy(**kwargs)
    if not isinstance(next(iter(kwargs.values())), str):  # a bracket value "3" is an int
        key, value = next(iter(kwargs.items()))
        spec = f"fnc-predict[{key}={str(value).lower()}]"
        with pytest.raises(ValueError, match=f"PredictivePolicy {message}"):
            make_planners(spec)
    policy = PredictivePolicy(np.int64(3), window=2)
    assert (policy.horizon, policy.window) == (3, 2) and type(policy.horizon) is int


def _one_node(rows):
    """One node moving along the row axis, column 5: ``(T, 1, 2)``."""
    return np.array([[[r, 5]] for r in rows], np.int16)


@pytest.mark.parametrize(("rows", "ahead", "grid", "window", "want"), [
    ([0, 0, 0, 0, 1, 2], 4, 30, 4, [2, 3, 4, 4]),  # the last 4 steps: 0.5 a step
    ([0, 0, 0, 0, 1, 2], 2, 30, 2, [3, 4]),  # the last 2: 1 a step
    ([0, 10, 11, 5, 5], 2, 30, 4, [5, 5]),  # measured after the last jump only: parked
    ([7, 8, 9], 3, 10, 4, [9, 9, 9]),  # held at the map's last row
])
def test_forecast_uses_its_window_after_the_last_handover_inside_the_map(rows, ahead, grid,
                                                                       window, want):
    got = forecast(_one_node(rows), ahead, grid, 1, window=window)
    assert got[:, 0, 0].tolist() == want and (got[:, 0, 1] == 5).all()


def test_predictive_plans_the_steps_left_with_live_agents_only(monkeypatch):
    """fnc-predict's search sees the replayed nodes and the other agents still alive, over
    min(horizon, steps left) steps."""
    import baselines.predictive as predictive

    shapes = []
    first_move = predictive.first_move
    monkeypatch.setattr(predictive, "first_move", lambda nodes, *rest: (
        shapes.append(nodes.shape), first_move(nodes, *rest))[1])
    env = uanet_swarm.parallel_env(grid_size=12, n_nodes=15, max_steps=5, comm_range=3.5,
                                   n_agents=3)
    obs, infos = env.reset(seed=0)
    policy = PredictivePolicy(horizon=12)
    policy.reset(env)
    replayed = env.world.trajectories.shape[2]
    policy.act({"uav_0": obs["uav_0"]}, infos)
    assert shapes == [(5, replayed + 2, 2)]  # both teammates, all 5 steps left
    for _ in range(2):
        obs, _, _, _, infos = env.step({a: 0 for a in env.agents})
    shapes.clear()
    policy.act({"uav_0": obs["uav_0"]}, infos)
    assert shapes == [(3, replayed + 2, 2)]  # t = 2: three steps left
    env.world._set_alive(np.array([[True, False, True]]))  # as if uav_1 had crashed
    shapes.clear()
    policy.act({"uav_0": obs["uav_0"]}, infos)
    assert shapes == [(3, replayed + 1, 2)]
