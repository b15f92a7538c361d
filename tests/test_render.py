"""Rendering and video: PettingZoo's render_test, pixel colours, headless use, MP4/GIF, CLI."""

from __future__ import annotations

import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
from pettingzoo.test import render_test

import uanet_swarm
from policies.base import FunctionPolicy, Policy
from uanet_swarm import render
from uanet_swarm.cli import main
from uanet_swarm.commands._common import parse_env_overrides
from uanet_swarm.commands.demo import demo_policy
from uanet_swarm.video import record_episode

NORTH = 1


def stay_policy(observations):
    """Every live agent stays: a policy that needs no baseline module."""
    return {agent: 0 for agent in observations}


STAY = f"{__name__}:stay_policy"  # as a --policy spec


def cell_pixels(renderer: render.Renderer, frame: np.ndarray, cell) -> np.ndarray:
    rect = renderer.cell_rect(cell)
    return frame[rect.top:rect.bottom, rect.left:rect.right].reshape(-1, 3)


def share(pixels: np.ndarray, colour) -> float:
    return float(np.all(pixels == colour, axis=1).mean())


def test_pettingzoo_render_test(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # "human" mode without a screen ...
    monkeypatch.setattr(render, "_set_dummy_driver", False)  # ... chosen here, so it stays
    render_test(uanet_swarm.env)


def test_human_mode_with_a_failing_chosen_driver_draws_off_screen(monkeypatch):
    import os

    monkeypatch.setenv("SDL_VIDEODRIVER", "no-such-driver")  # the user's choice, unusable
    monkeypatch.setattr(render, "_set_dummy_driver", False)
    env = uanet_swarm.parallel_env(render_mode="human", max_steps=2)
    with pytest.warns(UserWarning, match="drawing off-screen") as caught:
        env.reset(seed=0)  # human mode draws on reset
    assert caught[0].filename == __file__  # the warning points at the user's line
    assert env.render() is None
    env.step({"uav_0": 0})
    env.close()
    assert os.environ["SDL_VIDEODRIVER"] == "no-such-driver"  # the user's choice is kept


def test_frame_shows_nodes_and_obstacles_where_the_state_has_them():
    env = uanet_swarm.parallel_env(split="test", render_mode="rgb_array")
    env.reset(seed=3)
    env.step({"uav_0": 0})
    frame = env.render()
    r = env._renderer
    g = env.config.grid_size
    assert frame.dtype == np.uint8 and frame.shape == (r.height, r.width, 3)
    assert 512 <= r.width <= 640 and r.width % 2 == 0 and r.height % 2 == 0

    world = env.world
    node_cells = {tuple(map(int, p)) for p in world.node_positions()[0]}
    blue_centres = {(row, col) for row in range(g) for col in range(g)
                    if tuple(frame[r.centre((row, col))[::-1]]) == render.NODE}
    assert blue_centres == node_cells

    black = np.array([[share(cell_pixels(r, frame, (row, col)), render.OBSTACLE) >= 0.5
                       for col in range(g)] for row in range(g)])
    np.testing.assert_array_equal(black, world.obstacles[0])
    assert world.obstacles[0].any()

    start = r.cell_rect(world.agent_path[0, 0, 0], -2)  # the start square is one size up
    around_start = frame[start.top:start.bottom, start.left:start.right].reshape(-1, 3)
    assert np.all(around_start == render.START, axis=1).sum() >= 40
    target = render.agent_target(world, 0, 0)
    assert share(cell_pixels(r, frame, target), render.TARGET) > 0.1
    env.close()


def test_target_is_the_nearest_best_relay_cell():
    env = uanet_swarm.parallel_env(split="test")
    env.reset(seed=5)
    world = env.world
    target = render.agent_target(world, 0, 0)
    field = world.relay_field(0)[0]
    best = field[~world.obstacles[0]].max()
    assert field[tuple(target)] == pytest.approx(best)
    here = world.agent_pos[0, 0]
    ties = np.argwhere((field >= best - 1e-9) & ~world.obstacles[0])
    assert np.abs(target - here).max() == np.abs(ties - here).max(axis=1).min()


def test_crashed_agent_is_drawn_with_a_cross():
    env = uanet_swarm.parallel_env(render_mode="rgb_array", max_steps=40, continuous=True)
    env.reset(seed=0)
    while env.agents:  # fly north until the edge of the map or an obstacle
        env.step({"uav_0": NORTH})
    assert not env.world.alive[0, 0]
    frame = env.render()
    x, y = env._renderer.centre(env.world.agent_pos[0, 0])
    assert tuple(frame[y, x]) == render.CRASH_MARK


def test_headless_with_no_sdl_settings():
    code = ("import uanet_swarm\n"
            "e = uanet_swarm.parallel_env(render_mode='rgb_array')\n"
            "e.reset(seed=1)\n"
            "f = e.render()\n"
            "print(f.shape, f.dtype)\n")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("SDL_") and k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "(644, 576, 3) uint8" in out.stdout


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_of_a_default_episode_decodes(tmp_path, suffix):
    path = tmp_path / f"episode{suffix}"
    summary = record_episode(None, FunctionPolicy(stay_policy), path, seed=2)
    frames = iio.imread(path)
    assert summary["frames"] == summary["steps"] + 1 == len(frames)
    assert frames.shape[1:] == (644, 576, 3)
    # the summary is the episode's: the same episode played by a plain PettingZoo loop
    env = uanet_swarm.parallel_env()
    _, infos = env.reset(seed=2)
    fnc = [infos["uav_0"]["fnc"]]
    while env.agents:
        _, _, _, _, infos = env.step({"uav_0": 0})
        fnc.append(infos["uav_0"]["fnc"])
    assert summary["outcome"] == infos["uav_0"]["outcome"]
    assert summary["steps"] == len(fnc) - 1
    np.testing.assert_allclose(summary["fnc_per_step"], fnc)


def last_allowed_move(observations):
    """Every live agent takes its highest-numbered allowed action: it moves, never crashes."""
    return {agent: int(np.flatnonzero(obs["action_mask"])[-1])
            for agent, obs in observations.items()}


def off_pixels(a: np.ndarray, b: np.ndarray) -> float:
    """% of pixels where some channel differs by more than 64: H.264 at quality 7 leaves
    ~0.05 % (sharp edges), while the frames of two different steps differ in >= 1 %."""
    return 100.0 * float((np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 64).mean())


def test_mp4_frames_are_the_frames_of_each_step(tmp_path):
    """Decoded frame ``t`` of the MP4 is what ``Renderer.draw`` gives after ``t`` steps of
    the same episode played by a plain PettingZoo loop, up to codec loss, and no other
    step's frame is as close; the ``hold_last`` copies show the last step."""
    small = {"n_nodes": 16, "grid_size": 16, "comm_range": 4.0, "max_steps": 6}
    path = tmp_path / "episode.mp4"
    summary = record_episode(small, FunctionPolicy(last_allowed_move), path, seed=1,
                             hold_last=2)
    decoded = iio.imread(path)

    env = uanet_swarm.parallel_env(**small)
    observations, _ = env.reset(seed=1)
    renderer = render.Renderer(env.config)
    caption = "policy last_allowed_move"
    expected = [renderer.draw(env.world, 0, env.episode, caption=caption)]
    while env.agents:
        observations, *_ = env.step(last_allowed_move(observations))
        expected.append(renderer.draw(env.world, 0, env.episode, caption=caption))
    renderer.close()
    steps = len(expected) - 1
    assert steps == summary["steps"] == small["max_steps"]  # a timeout: 7 distinct frames
    assert len(decoded) == summary["frames"] == steps + 1 + 2
    tolerance = 0.3
    for a, b in zip(expected, expected[1:]):  # the check can tell every two steps apart
        assert off_pixels(a, b) > 3 * tolerance
    for i, frame in enumerate(decoded):
        step = min(i, steps)  # frames steps + 1 and steps + 2 hold the last step
        distances = [off_pixels(frame, e) for e in expected]
        assert distances[step] < tolerance, (i, distances)
        assert int(np.argmin(distances)) == step, (i, distances)
    assert off_pixels(decoded[0], decoded[-1]) > 3 * tolerance


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_a_failed_recording_keeps_the_old_video_and_leaves_no_folder(tmp_path, suffix):
    """A policy that fails at step 3: the video already at the path is left as it was (no
    truncated one in its place, no temporary file beside it), and a path in a new folder
    leaves no folder behind."""
    small = {"n_nodes": 16, "grid_size": 16, "comm_range": 4.0, "max_steps": 6}
    path = tmp_path / f"good{suffix}"
    record_episode(small, FunctionPolicy(stay_policy), path, seed=1)
    before = path.read_bytes()

    def fails_at_step_3(observations: dict, infos: dict) -> dict:
        if next(iter(infos.values()))["step"] == 3:
            raise RuntimeError("boom")
        return {agent: 0 for agent in observations}

    (tmp_path / "videos").mkdir()  # a folder that was there stays, even reached by ".."
    for target in (path, tmp_path / "new" / "deeper" / f"x{suffix}",
                   tmp_path / "nonexist" / ".." / "videos" / f"x{suffix}"):
        with pytest.raises(RuntimeError, match="boom"):
            record_episode(small, FunctionPolicy(fails_at_step_3), target, seed=1)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, "videos"]
    assert not any((tmp_path / "videos").iterdir())


def test_video_rejects_an_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="episode.avi"):
        record_episode(None, FunctionPolicy(stay_policy), tmp_path / "episode.avi")


def test_parse_env_overrides():
    got = parse_env_overrides(["n_nodes=30", "comm_range=5.5", "continuous=True",
                               "links=none", "split=test"])
    assert got == {"n_nodes": 30, "comm_range": 5.5, "continuous": True, "links": None,
                   "split": "test"}
    assert isinstance(got["n_nodes"], int)
    tuples = ["2,4", "(2,4)", "[2, 4]", "(4,)", "[4]", "()", "2,-1"]
    assert [parse_env_overrides([f"lookahead={t}"])["lookahead"] for t in tuples] == [
        (2, 4), (2, 4), (2, 4), (4,), (4,), (), (2, -1)]
    for text in ("(a,b)", "2,,4", "(2,4", "paris"):  # not a tuple of ints: a string
        assert parse_env_overrides([f"mobility={text}"]) == {"mobility": text}
    with pytest.raises(ValueError, match="'n_nodes'"):
        parse_env_overrides(["n_nodes"])
    with pytest.raises(ValueError, match="'=3'"):
        parse_env_overrides(["=3"])


def test_record_command(tmp_path, capsys):
    out = tmp_path / "ep.gif"
    rc = main(["record", "--policy", STAY, "--seed", "4", "--split", "test", "--out", str(out),
               "--env", "n_nodes=30", "--env", "comm_range=5.5"])
    printed = capsys.readouterr().out
    assert rc == 0 and out.is_file()
    assert "outcome:" in printed and "FNC per step:" in printed
    assert "at threshold:  " in printed and " of " in printed
    assert main(["record", "--policy", STAY, "--out", str(out), "--env", "n_nodes"]) == 2
    assert "'n_nodes'" in capsys.readouterr().err


def test_demo_command_with_a_given_policy(tmp_path, capsys):
    out = tmp_path / "demo.mp4"
    assert main(["demo", "--out", str(out), "--policy", STAY, "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert out.is_file() and "test split" in printed and "decision time:" in printed


def test_demo_command_with_the_demo_policy(tmp_path, capsys):
    policy = demo_policy()
    assert isinstance(policy, Policy) and policy.name == "dvin"  # the shipped weights
    out = tmp_path / "demo.mp4"
    assert main(["demo", "--out", str(out)]) == 0
    assert "policy:        dvin\n" in capsys.readouterr().out
    assert len(iio.imread(out)) >= 2


@pytest.mark.parametrize("damage", ["missing", "flipped"])
def test_demo_refuses_damaged_shipped_weights_instead_of_switching_planner(
        tmp_path, capsys, monkeypatch, damage):
    import policies.dvin

    weights = tmp_path / "dvin_default.safetensors"
    if damage == "flipped":
        data = policies.dvin.DEFAULT_WEIGHTS.read_bytes()
        weights.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    monkeypatch.setattr(policies.dvin, "DEFAULT_WEIGHTS", weights)
    out = tmp_path / "demo.mp4"
    assert main(["demo", "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "shipped DVIN weights" in err and str(weights) in err and "--policy" in err
    assert not out.exists()
