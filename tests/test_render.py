"""Rendering and video: PettingZoo's render_test, pixel colours, headless use, MP4/GIF, CLI."""

from __future__ import annotations

import dataclasses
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
from uanet_swarm.core import OUTCOMES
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


def test_an_ended_world_of_a_batch_draws_the_same_frame_at_every_later_step():
    """A world that ended is frozen, its header included (its own last step, not the
    batch's)."""
    from dataclasses import replace

    from uanet_swarm import EnvConfig, World
    from uanet_swarm.scenario import generate_episode

    cfg = EnvConfig(split="test", max_steps=6)
    episodes = [generate_episode(cfg, s) for s in range(4)]
    row = int(np.flatnonzero(~episodes[3].obstacles[:, 1])[0])  # one cell from the west edge
    episodes[3] = replace(episodes[3], agent_start=np.array([[row, 1]], np.int16))
    world = World(cfg, episodes)
    renderer = render.Renderer(cfg)
    world.step(np.array([[0], [0], [0], [0]]))
    world.step(np.array([[0], [0], [0], [7]]))  # world 3's agent: west, west, off the map
    world.step(np.array([[0], [0], [0], [7]]))
    assert world.done[3] and world.end_step[3] == 3 and not world.done[:3].all()
    at_end = renderer.draw(world, 3, world.episodes[3])
    world.step(np.zeros((4, 1), np.int64))
    np.testing.assert_array_equal(renderer.draw(world, 3, world.episodes[3]), at_end)
    renderer.close()


def test_human_windows_share_the_one_display_and_the_last_closes_it(monkeypatch):
    """pygame has one display per process: a second ``human`` env (or an ``rgb_array`` one
    made between them) does not break the first's window, closing one leaves the other
    drawing, and the last one shuts the display."""
    import pygame

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setattr(render, "_set_dummy_driver", False)
    monkeypatch.setattr(render, "_open_windows", 0)
    first = uanet_swarm.parallel_env(render_mode="human", max_steps=3)
    first.reset(seed=0)
    frames = uanet_swarm.parallel_env(render_mode="rgb_array", max_steps=3)
    frames.reset(seed=0)
    frames.render()
    second = uanet_swarm.parallel_env(render_mode="human", max_steps=3, grid_size=20)
    second.reset(seed=0)  # another size: the shared window is resized for it
    first.step({"uav_0": 0})
    assert pygame.display.get_surface().get_size() == (first._renderer.width,
                                                       first._renderer.height)
    first.close()
    second.step({"uav_0": 0})
    assert pygame.display.get_init()
    second.close()
    assert not pygame.display.get_init() and render._open_windows == 0
    assert frames.render().shape == (frames._renderer.height, frames._renderer.width, 3)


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


def test_target_at_the_end_of_a_continuous_episode_is_a_best_cell_unless_connected():
    """Continuous mode: success means "at the threshold once", so at the end the target is
    the agent's cell only if the swarm is at the threshold then; else the best relay
    cell, as while running (record --policy fnc-bfs --seed 2, threshold 0.8, ends at FNC
    0.660 with outcome success)."""
    from policies.registry import make_policy
    from uanet_swarm.core import reaches_threshold

    env = uanet_swarm.parallel_env(split="test", continuous=True, threshold=0.8)
    observations, infos = env.reset(seed=2)
    policy = make_policy("fnc-bfs")
    policy.reset(env)
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
    world = env.world
    assert world.outcome(0) == "success"
    assert not reaches_threshold(float(world.fnc[0]), 0.8)
    target = render.agent_target(world, 0, 0)
    field = np.where(world.obstacles[0], -np.inf, world.relay_field(0)[0])
    assert field[tuple(target)] == pytest.approx(field.max())
    assert target.tolist() != world.agent_pos[0, 0].tolist()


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


def test_record_runs_a_policys_prepare_before_its_episode(tmp_path):
    """A policy that sets itself up in ``prepare`` (as compare calls it) records too: prepare
    after the reset, then reset, then its moves, and prepare's time is not decision time."""
    from policies import Policy

    class SetUpInPrepare(Policy):
        name = "set-up-in-prepare"

        def __init__(self):
            self.calls = []

        def prepare(self, env):
            self.calls.append(("prepare", env.world.t))
            self.move = 0

        def reset(self, env):
            self.calls.append(("reset", env.world.t))

        def act(self, observations, infos):
            return {a: self.move for a in observations}

    small = {"n_nodes": 16, "grid_size": 16, "comm_range": 4.0, "max_steps": 3}
    policy = SetUpInPrepare()
    summary = record_episode(small, policy, tmp_path / "episode.gif", seed=1)
    assert policy.calls == [("prepare", 0), ("reset", 0)] and summary["steps"] >= 1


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
    class BytesPath:
        def __fspath__(self):
            return b"x.mp4"

    for path, needle in ((3, "path=3"), ("", "path=''"), (tmp_path / ".mp4", "no file name"),
                         (b"x.mp4", "path=b'x.mp4'"), (BytesPath(), "BytesPath")):
        with pytest.raises(ValueError, match=needle):
            record_episode(None, FunctionPolicy(stay_policy), path)
    assert not any(tmp_path.iterdir())

    class OwnPath:  # any os.PathLike of a str is a path
        def __fspath__(self):
            return str(tmp_path / "own.gif")

    record_episode(SMALL, FunctionPolicy(stay_policy), OwnPath())
    assert (tmp_path / "own.gif").is_file()


def test_record_refuses_a_planner_that_resets_the_env_and_keeps_the_callers_state(tmp_path):
    """A planner that resets the env it plays would record another episode under the
    asked seed's name: refused. A sampling planner records its episode the same way every
    time (the episode seeds the global RNGs), and the caller's torch threads and RNG state
    are given back."""
    import torch

    from policies.base import PolicyError
    from tests.test_harness import ResetsTheEnv

    with pytest.raises(PolicyError, match="stepped or reset the env it plays in reset"):
        record_episode(SMALL, ResetsTheEnv(), tmp_path / "x.gif", seed=1)
    sampling = FunctionPolicy(lambda o: {a: int(torch.randint(0, 9, ())) for a in o})
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        paths = []
        for i in range(2):
            torch.rand(i + 1)  # the caller's generator is elsewhere each time
            env = uanet_swarm.parallel_env(**{**SMALL, "max_steps": 8})
            record_episode(env, sampling, tmp_path / f"{i}.gif", seed=4)
            paths.append(env.world.agent_path[0, :env.world.t + 1].tolist())
        assert paths[0] == paths[1] and len(paths[0]) > 2
        state = torch.get_rng_state()
        record_episode(SMALL, "dvin", tmp_path / "dvin.gif")  # DVINPolicy sets 1 thread
        assert torch.get_num_threads() == 2
        assert torch.equal(torch.get_rng_state(), state)
    finally:
        torch.set_num_threads(threads)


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
    assert "outcome:" in printed and "FNC by step:   start " in printed
    assert "at threshold:  " in printed and " of " in printed
    assert main(["record", "--policy", STAY, "--out", str(out), "--env", "n_nodes"]) == 2
    assert "'n_nodes'" in capsys.readouterr().err


TINY = ["--env", "n_nodes=16", "--env", "grid_size=16", "--env", "comm_range=4.0",
        "--env", "max_steps=3"]


def test_record_labels_the_start_fnc_and_counts_steps_in_words(tmp_path, capsys):
    """``FNC by step`` says its first value is the start (steps + 1 values in all)."""
    assert main(["record", "--policy", STAY, "--out", str(tmp_path / "r.gif"), *TINY]) == 0
    lines = dict(line.split(":", 1) for line in capsys.readouterr().out.splitlines())
    steps = int(lines["outcome"].split("after")[1].split()[0])
    start, then = lines["FNC by step"].strip().removeprefix("start ").split(", then ")
    assert len(then.split()) == steps and start == lines["FNC"].split()[0]


def test_record_refuses_a_split_contradicting_env_split(tmp_path, capsys):
    """As ``compare``: exit 2 before anything is played or written; agreeing is fine."""
    out = tmp_path / "s.gif"
    assert main(["record", "--policy", "never:called", "--split", "train", "--env",
                 "split=test", "--out", str(out)]) == 2
    assert capsys.readouterr().err == ("uanet-swarm record: error: --split train "
                                       "contradicts --env split=test\n")
    assert not out.exists()
    for split in (["--split", "train", "--env", "split=train"], ["--env", "split=train"]):
        assert main(["record", "--policy", STAY, "--out", str(out), *TINY, *split]) == 0
        assert "(train split)" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["record", "demo"])
def test_record_and_demo_note_a_start_solved_episode_in_one_line(tmp_path, capsys,
                                                                 monkeypatch, command):
    """One line of the summary, not Python's two-line warning; "1 step", not "1 steps"."""
    import importlib
    import warnings

    from uanet_swarm.scenario import StartsSolvedWarning

    env_module = importlib.import_module("uanet_swarm.env")  # uanet_swarm.env: a function

    argv = ["record", "--env", "grid_size=6", "--env", "comm_range=8.0"]  # all linked
    if command == "demo":  # the demo takes no --env: its episode is made to warn
        generate = env_module.generate_episode

        def solved(config, seed, mobility):
            episode = generate(config, seed, mobility)
            warnings.warn(StartsSolvedWarning.of(seed, 1.0, config), stacklevel=2)
            return episode

        monkeypatch.setattr(env_module, "generate_episode", solved)
        argv = ["demo", "--policy", STAY]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # none may escape
        assert main([*argv, "--out", str(tmp_path / "x.gif")]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    notes = [line for line in captured.out.splitlines() if "starts solved" in line]
    assert len(notes) == 1 and notes[0].startswith("note:          the episode starts solved")
    assert notes[0].endswith("success is still judged after each step, when the nodes have moved")
    if command == "record":
        assert "outcome:       success after 1 step\n" in captured.out
        assert "at threshold:  1 of 1 step (FNC >= " in captured.out


def test_plot_value_map_says_it_shows_the_step_it_is_given(capsys):
    with pytest.raises(SystemExit, match="0"):
        main(["plot", "value-map", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "at the episode's start" not in text and "at a step of the episode (--step" in text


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


SMALL = {"n_nodes": 16, "grid_size": 16, "comm_range": 4.0, "max_steps": 3}


def never_called(observations):
    raise AssertionError("the episode was played before the arguments were checked")


def test_record_episode_takes_the_policies_compare_takes(tmp_path):
    """A plain callable works as in ``compare`` (``make_planners``); a non-policy is a
    ValueError naming it, before any folder or file is made."""
    summary = record_episode(SMALL, lambda o: {a: 0 for a in o}, tmp_path / "f.mp4")
    assert summary["policy"] == "<lambda>" and summary["frames"] == summary["steps"] + 1
    for bad, needle in ((None, "None"), (5, "5"), (FunctionPolicy, "FunctionPolicy")):
        with pytest.raises(ValueError, match=needle):
            record_episode(SMALL, bad, tmp_path / "new" / "x.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.mp4"]


def test_gif_hold_beyond_a_gif_frame_delay_is_refused_before_playing(tmp_path):
    """A GIF frame's delay is a 16-bit count of 10 ms: at 1 fps, hold_last=654 (655 s)
    fits, 655 (656 s) is refused by name before the episode is played."""
    from PIL import Image

    path = tmp_path / "long.gif"
    summary = record_episode(SMALL, FunctionPolicy(stay_policy), path, fps=1, hold_last=654)
    with Image.open(path) as gif:
        gif.seek(summary["frames"] - 1)
        assert gif.info["duration"] == 655_000
    for hold in (655, 700):
        with pytest.raises(ValueError, match=f"hold_last={hold} at fps=1.*hold_last <= 654"):
            record_episode(SMALL, FunctionPolicy(never_called), tmp_path / "d" / "x.gif",
                           fps=1, hold_last=hold)
    record_episode(SMALL, FunctionPolicy(stay_policy), tmp_path / "long.mp4", fps=1,
                   hold_last=0)  # MP4 frames have no such limit (a short hold here)
    with pytest.raises(ValueError, match="show_field must be a bool, got 'no'"):
        record_episode(SMALL, FunctionPolicy(never_called), tmp_path / "d" / "x.gif",
                       show_field="no")
    # GIF delays are hundredths of a second, and browsers slow down those under 2
    with pytest.raises(ValueError, match="fps=51 is too fast for a GIF.*fps <= 50"):
        record_episode(SMALL, FunctionPolicy(never_called), tmp_path / "d" / "x.gif", fps=51)
    record_episode(SMALL, FunctionPolicy(stay_policy), tmp_path / "fast.gif", fps=50)
    with Image.open(tmp_path / "fast.gif") as gif:
        assert gif.info["duration"] == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fast.gif", "long.gif", "long.mp4"]


@pytest.mark.parametrize("kwargs, needle", [
    ({"cell_px": 0}, "cell_px must be >= 2, got 0"),
    ({"cell_px": -5}, "cell_px must be >= 2, got -5"),
    ({"cell_px": 1.7}, "cell_px must be an int, got 1.7"),
    ({"cell_px": True}, "cell_px must be an int, got True"),
    ({"cell_px": "10"}, "cell_px must be an int, got '10'"),
    ({"cell_px": 10**5}, r"cell_px must be <= 256 for a 32x32 grid .*got 100000"),
    ({"cell_px": 257}, r"cell_px must be <= 256 .*got 257"),
    ({"fps": 0}, "fps must be >= 1, got 0"),
    ({"fps": -1}, "fps must be >= 1, got -1"),
    ({"fps": 1.9}, "fps must be an int, got 1.9"),
    ({"human": "no"}, "human must be a bool, got 'no'"),
    ({"show_field": 1}, "show_field must be a bool, got 1"),
])
def test_renderer_refuses_bad_settings_by_name(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        render.Renderer(uanet_swarm.parallel_env().config, **kwargs)


def test_renderer_cell_size_bounds_and_batch_index():
    env = uanet_swarm.parallel_env(**SMALL)
    env.reset(seed=0)
    assert render.Renderer(env.config, cell_px=None).cell == 36  # None: ~576 px of map
    r = render.Renderer(env.config, cell_px=np.int64(2), fps=np.int32(1))
    assert (r.cell, r.width) == (2, 32) and type(r.cell) is int and type(r.fps) is int
    big = render.Renderer(env.config, cell_px=512)  # 16 x 512 = 8192 px: the largest
    assert big.width == render.MAX_MAP_PX
    with pytest.raises(ValueError, match="cell_px must be <= 512"):
        render.Renderer(env.config, cell_px=513)
    assert r.draw(env.world, np.int64(0)).shape == (r.height, r.width, 3)
    for b in (3, 1, -1, 0.0, True):
        with pytest.raises(ValueError, match=rf"b must be an int in range\(1\).*got {b!r}"):
            r.draw(env.world, b=b)


def test_plots_check_their_input_first_and_leave_no_figure_open(tmp_path):
    import matplotlib.pyplot as plt

    from policies.figures import plot_training_curve, plot_value_map

    rows = [{"epoch": 1.0, "loss": 0.5}, {"epoch": 2.0, "loss": 0.4}]
    open_before = plt.get_fignums()
    bad_calls = [
        (lambda: plot_training_curve(rows, "bogus", "y", "t", tmp_path / "a" / "x.png"),
         r"column must be a column of every row, one of \['epoch', 'loss'\], got 'bogus'"),
        (lambda: plot_training_curve(rows, "loss", "y", "t", tmp_path / "a" / "x.png",
                                     eval_column="eval_loss"), "got 'eval_loss'"),
        (lambda: plot_training_curve(rows, "loss", "y", "t", tmp_path / "a" / "x.bogus"),
         r"figure path '.*x\.bogus' must end in"),
    ]
    g = np.zeros((4, 4))
    ok = {"value": g, "obstacles": g > 1, "nodes": np.zeros((2, 2)),
          "path": np.zeros((3, 2), int), "out": tmp_path / "b" / "v.png"}
    value_map_errors = [
        ({"path": np.zeros((0, 2))}, r"path must be .*got shape \(0, 2\)"),
        ({"path": np.zeros(3)}, r"path must be .*got shape \(3,\)"),
        ({"nodes": np.zeros((2, 3))}, r"nodes must be .*\(2, 3\)"),
        ({"obstacles": np.zeros((4, 5), bool)}, r"obstacles must be .*got shape \(4, 5\)"),
        ({"obstacles": g}, r"obstacles must be a bool .*float64"),
        ({"value": np.zeros((0, 0))}, r"value must be .*\(0, 0\)"),
        ({"step": 3}, r"step must be an int in 0\.\.2 .*got 3"),
        ({"out": tmp_path / "b" / "v.bogus"}, "v.bogus"),
    ]
    for change, needle in value_map_errors:
        bad_calls.append((lambda change=change: plot_value_map(**{**ok, **change}), needle))
    for call, needle in bad_calls:
        with pytest.raises(ValueError, match=needle):
            call()
    assert plt.get_fignums() == open_before
    assert list(tmp_path.iterdir()) == []  # no folder made

    (tmp_path / "taken").write_text("a file where a folder should be")
    with pytest.raises(NotADirectoryError, match="taken"):  # fails at the write itself
        plot_training_curve(rows, "loss", "y", "t", tmp_path / "taken" / "x.png")
    assert plt.get_fignums() == open_before
    assert plot_training_curve(rows, "loss", "y", "t", tmp_path / "c" / "x.png").is_file()
    assert plot_value_map(**{**ok, "step": 1}).is_file()
    assert plt.get_fignums() == open_before


def test_sweep_checks_the_first_seed_before_making_output_folders(tmp_path, capsys,
                                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "--first-seed", "-1", "--csv", "d/a/x.csv", "--out", "d/b/x.png",
                 "--episodes", "1"]) == 2
    assert list(tmp_path.iterdir()) == []  # no d/a, no d/b
    assert "--first-seed must be a non-negative int, got -1" in capsys.readouterr().err


def test_the_first_steps_decision_time_is_told_apart_from_the_median(tmp_path, monkeypatch,
                                                                     capsys):
    """On a scripted clock (the policy's first decision 5 s, the others 1, 2, 1, 2, ...
    s), the summary's total, first step and median of the later steps are those times,
    and the printed summary gives the first and the median on their own line."""
    import uanet_swarm.video as video
    from uanet_swarm.commands.record import print_summary

    clock = [0.0]
    calls = [0]

    def act(observations):
        calls[0] += 1
        clock[0] += 5.0 if calls[0] == 1 else (1.0 if calls[0] % 2 == 0 else 2.0)
        return {a: 0 for a in observations}

    monkeypatch.setattr(video.time, "perf_counter", lambda: clock[0])
    summary = record_episode({**SMALL, "split": "test"}, FunctionPolicy(act),
                             tmp_path / "e.mp4", seed=1, fps=4)
    steps = summary["steps"]
    assert steps == calls[0] >= 3
    later = [1.0 if k % 2 == 0 else 2.0 for k in range(2, steps + 1)]
    assert summary["decision_time_s"] == 5.0 + sum(later)
    assert summary["decision_time_first_s"] == 5.0
    assert summary["decision_time_median_s"] == float(np.median(later))
    print_summary(summary)
    assert (f"\nfirst step:    5000.0 ms, then a median of {np.median(later) * 1e3:.2f} ms "
            "per step (the policy's one-time set-up not counted)\n") in capsys.readouterr().out


def test_component_colours_rank_components_by_size_and_grey_out_the_rest():
    """The largest component gets its own colour, the others the palette by decreasing
    size (ties by label); a node alone and an inactive node are grey."""
    from uanet_swarm.render import (
        COMPONENT_COLOURS,
        ISOLATED,
        LARGEST_COMPONENT,
        component_colours,
    )

    labels = np.array([3, 3, 7, 7, 7, 9, 5, 4, 4, 5])
    active = np.array([True] * 9 + [False])  # the last node's component is node 6 alone
    assert component_colours(labels, active) == (
        [COMPONENT_COLOURS[0]] * 2 + [LARGEST_COMPONENT] * 3 + [ISOLATED] * 2
        + [COMPONENT_COLOURS[1]] * 2 + [ISOLATED])  # labels 3 and 4 tie: 3 first


def test_a_crashed_agent_has_no_target_cell():
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.render import agent_target
    from uanet_swarm.world import World

    world = World.from_seeds(EnvConfig(n_agents=2), [0])
    world.step(np.array([[0, 0]]))
    assert agent_target(world, 0, 0) is not None and agent_target(world, 0, 1) is not None
    world._set_alive(np.array([[True, False]]))  # as if uav_1 had crashed
    assert agent_target(world, 0, 1) is None and agent_target(world, 0, 0) is not None


@pytest.fixture
def drawn(monkeypatch):
    """What the figures draw: each saved figure's lines, images and scatter offsets."""
    import policies.figures as figures

    captured = []
    save = figures._save

    def capture(fig, out):
        ax = fig.axes[0]
        captured.append({
            "lines": [(line.get_label(), [float(x) for x in line.get_xdata()],
                       [float(y) for y in line.get_ydata()]) for line in ax.lines],
            "images": [image.get_array() for image in ax.get_images()],
            "points": {c.get_label(): c.get_offsets().tolist() for c in ax.collections}})
        return save(fig, out)

    monkeypatch.setattr(figures, "_save", capture)
    return captured


def test_figure_data_are_the_numbers_given(tmp_path, drawn):
    """Fig. 7 draws the training column and the held-out one; Fig. 8 one line per range,
    success in %, by threshold; Fig. 3 masks V on obstacles only and draws cells (row,
    col) at x = col, y = row."""
    from policies.figures import plot_sweep, plot_training_curve, plot_value_map

    rows = [{"epoch": 1, "mean_reward": -1.0, "eval_mean_reward": 0.5},
            {"epoch": 2, "mean_reward": -0.5, "eval_mean_reward": 0.7}]
    plot_training_curve(rows, "mean_reward", "r", "t", tmp_path / "a.png",
                        eval_column="eval_mean_reward")
    assert [line[1:] for line in drawn[-1]["lines"]] == [([1, 2], [-1.0, -0.5]),
                                                         ([1, 2], [0.5, 0.7])]
    plot_sweep([{"comm_range": 4.0, "threshold": 0.9, "success_rate": 0.25},
                {"comm_range": 4.0, "threshold": 0.6, "success_rate": 0.75},
                {"comm_range": 6.0, "threshold": 0.6, "success_rate": 1.0}],
               tmp_path / "b.png")
    assert drawn[-1]["lines"] == [("range 4", [0.6, 0.9], [75.0, 25.0]),
                                  ("range 6", [0.6], [100.0])]
    obstacles = np.zeros((4, 4), bool)
    obstacles[1, 2] = True
    plot_value_map(np.arange(16.0).reshape(4, 4), obstacles, np.array([[0, 3], [2, 1]]),
                   np.array([[3, 0], [2, 0], [1, 1]]), tmp_path / "v.png", step=1)
    image, points = drawn[-1]["images"][0], drawn[-1]["points"]
    assert np.ma.getmaskarray(image).tolist() == obstacles.tolist()
    assert image[0, 0] == 0 and image[3, 3] == 15
    assert points["nodes"] == [[3, 0], [1, 2]] and points["obstacle"] == [[2, 1]]
    assert points["agent at step 1"] == [[0, 2]]


def test_plot_commands_cap_the_step_and_count_flights(tmp_path, monkeypatch):
    """``plot value-map --step 20`` on an episode that ends at step 7 draws its last step;
    the mobility panels count each pattern's flights as the data does."""
    import re

    import matplotlib.figure

    from uanet_swarm.cli import main
    from uanet_swarm.mobility.replay import SHIPPED, ReplayTracks

    assert main(["plot", "value-map", "--seed", "1", "--step", "20",
                 "--out", str(tmp_path / "v.png")]) == 0
    titles = []
    savefig = matplotlib.figure.Figure.savefig

    def keep_titles(self, *args, **kwargs):
        titles.extend(ax.get_title() for ax in self.axes)
        return savefig(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep_titles)
    assert main(["plot", "mobility", "--out", str(tmp_path / "m.png")]) == 0
    flights = ReplayTracks.load(SHIPPED).flight_patterns()
    counts = [int(re.search(r": (\d+) tracks", title)[1]) for title in titles]
    assert counts == [int((flights == i).sum()) for i in range(4)]


class _RecordingFont:
    """A font that records the width of every text it renders (the header's labels)."""

    def __init__(self, font):
        self.font, self.texts = font, []

    def render(self, text, *args):
        label = self.font.render(text, *args)
        self.texts.append((text, label.get_width()))
        return label

    def __getattr__(self, name):
        return getattr(self.font, name)


@pytest.mark.parametrize("cell_px, max_steps, grid", [(px, 20, 32) for px in range(2, 14)] +
                         [(px, m, 32) for px in (2, 3, 6, 9, 12) for m in (5, 100, 1111, 7111)]
                         + [(2, 7111, 139), (12, 1111, 23)])  # widths where the step fits
def test_a_narrow_header_leaves_labels_out_whole_and_never_overlaps_them(cell_px, max_steps,
                                                                          grid):
    """The first header line (step, FNC, outcome) of every frame of real episodes: the
    same labels and the same FNC bar in every frame, inside the frame's margins, at least
    6 px apart; the step label goes first, FNC last (and the bar with it). Positions as
    drawn: step and FNC from x = 10, 14 px apart, the outcome right-aligned 10 px from
    the edge."""
    shown_sets, bars = set(), set()
    bar_colours = np.array([render.BAR_BG, render.BAR_FILL, render.BAR_THRESHOLD])
    for seed, moves in ((0, 1), (3, 5)):  # a timeout, and an agent that flies off (crash)
        env = uanet_swarm.parallel_env(max_steps=min(max_steps, 40), grid_size=grid,
                                       n_nodes=min(50, grid * grid // 4))
        env.reset(seed=seed)
        renderer = render.Renderer(env.config, cell_px=cell_px)
        renderer.config = dataclasses.replace(env.config, max_steps=max_steps)  # its labels
        font = renderer.font = _RecordingFont(renderer.font)
        while True:
            font.texts.clear()
            frame = renderer.draw(env.world, 0, env.episode)
            width = frame.shape[1]
            bars.add(int((frame[14, :, None, :] == bar_colours).all(axis=-1).any(-1).sum()))
            kinds = [("step" if t.startswith("step ") else "fnc" if t.startswith("FNC ")
                      else "outcome", w) for t, w in font.texts
                     if t.startswith(("step ", "FNC ")) or t in OUTCOMES]
            shown_sets.add(tuple(k for k, _ in kinds))
            spans, x = [], 10
            for kind, w in kinds:
                if kind == "outcome":
                    spans.append((width - 10 - w, width - 10))
                else:
                    spans.append((x, x + w))
                    x += w + 14
            spans.sort()
            assert all(a[1] + 6 <= b[0] for a, b in zip(spans, spans[1:])), (spans, width)
            assert all(10 <= lo and hi <= width - 10 for lo, hi in spans), (spans, width)
            if not env.agents:
                break
            env.step({a: moves for a in env.agents})
    assert len(shown_sets) == 1, shown_sets  # nothing comes and goes between frames
    assert len(bars) == 1, bars  # nor does the FNC bar change its width
    shown = shown_sets.pop()
    assert shown in (("step", "fnc", "outcome"), ("fnc", "outcome"), ("fnc",), ())
    assert "fnc" in shown or bars == {0}
    if shown == ("step", "fnc", "outcome"):  # also for steps these episodes do not reach
        size = font.font.size
        widest = [max(size(t)[0] for t in texts) for texts in (
            [f"step {t}/{max_steps}" for t in range(max_steps + 1)],
            [f"FNC {v / 1000:.3f}" for v in range(1001)], OUTCOMES)]
        assert 10 + widest[0] + 14 + widest[1] + 6 + widest[2] + 10 <= width
