"""Run a policy for one episode and write it as a video (MP4) or an animated GIF.

MP4 goes through imageio-ffmpeg's bundled ffmpeg (libx264, yuv420p, so any player opens
it), streamed frame by frame; GIF through Pillow, written at the end. The file type
follows the extension of ``path``. One frame is drawn after ``reset`` and one after every
step, so an episode of ``s`` steps makes ``s + 1`` frames. ``hold_last`` keeps the last
frame on screen longer: ``hold_last`` more copies of it in an MP4; in a GIF (where Pillow
merges identical frames) the last frame is shown ``1 + hold_last`` frame times instead.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from policies.base import (
    Policy,
    TorchThreads,
    check_env_untouched,
    decide,
    global_rngs_kept,
    seed_global_rngs,
)
from uanet_swarm.config import EnvConfig
from uanet_swarm.core import as_bool, is_int
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.paths import output_file
from uanet_swarm.render import Renderer
from uanet_swarm.scenario import check_seed

VIDEO_SUFFIXES = (".mp4", ".gif")
GIF_MAX_FRAME_MS = 655_350  # a GIF frame's delay is a 16-bit count of 10 ms units
GIF_MAX_FPS = 50  # 20 ms frames: browsers show delays under 2 hundredths as 100 ms


def record_episode(
    env_or_config: UanetParallelEnv | EnvConfig | dict[str, Any] | None,
    policy: Policy | str | Any,
    path: str | Path,
    seed: int = 0,
    fps: int = 4,
    hold_last: int = 0,
    show_field: bool = True,
) -> dict[str, Any]:
    """Run ``policy`` for the episode of ``seed`` and write its frames to ``path``.

    Args:
        env_or_config: an env (used as it is, not closed), an :class:`EnvConfig`, a dict
            of env keywords, or None for the defaults.
        policy: a :class:`~policies.base.Policy`, a registry name / ``module:Class``, or
            what :func:`policies.adapters.as_policy` takes (a callable, an SB3 model, a
            TorchRL module), resolved as :func:`baselines.harness.compare` does.
        path: output file, ``.mp4`` or ``.gif``; parent folders are created. It is
            replaced only once the episode has been played and written: on an error an
            existing file keeps its content and no new folder is left behind.
        seed: the episode (``env.reset(seed=seed)``).
        fps: frames per second of the video (a GIF: at most ``GIF_MAX_FPS``, 50).
        hold_last: extra copies of the last frame, so the outcome stays on screen; in a
            GIF the last frame's ``(1 + hold_last) * 1000 / fps`` ms must fit a GIF frame
            delay (at most ``GIF_MAX_FRAME_MS``, 655.35 s).
        show_field: draw the FNC-field heat overlay (a bool).

    Every argument is checked (``ValueError`` naming it) before the episode is played and
    before any file or folder is made.

    Returns:
        ``{"policy", "seed", "split", "threshold", "outcome", "steps", "initial_fnc", "fnc",
        "fnc_per_step", "steps_above", "frames", "decision_time_s",
        "decision_time_per_step_s", "decision_time_first_s", "decision_time_median_s",
        "path"}``; ``fnc_per_step[t]`` is the FNC after ``t`` steps, ``steps_above`` the
        steps that ended at/above the threshold (in continuous mode, how long the swarm
        stayed connected), ``decision_time_s`` the total time spent in ``policy.act``,
        ``decision_time_first_s`` the first step's (the policy's ``prepare`` runs before
        the clock, but a first call can still be slower) and ``decision_time_median_s``
        the median of the later steps' (the first's if there is no other; 0.0 with no
        step).
    """
    try:
        text = os.fspath(path) if isinstance(path, (str, os.PathLike)) else None
    except TypeError:  # a __fspath__ that gives neither str nor bytes
        text = None
    if not isinstance(text, str) or not text:
        raise ValueError(f"invalid video path={path!r}: must be a path (str or os.PathLike) "
                         f"ending in one of {VIDEO_SUFFIXES}")
    given, path = path, Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        if path.name.lower() in VIDEO_SUFFIXES:  # Path(".mp4") has no suffix
            raise ValueError(f"video path {str(given)!r} has no file name before "
                             f"{path.name!r}")
        raise ValueError(f"video path {str(given)!r} must end in one of {VIDEO_SUFFIXES}")
    if not is_int(fps) or fps < 1:
        raise ValueError(f"fps must be a positive int, got {fps!r}")
    if not is_int(hold_last) or hold_last < 0:
        raise ValueError(f"hold_last must be a non-negative int, got {hold_last!r}")
    fps, hold_last = int(fps), int(hold_last)  # numpy ints: plain
    if suffix == ".gif" and fps > GIF_MAX_FPS:
        raise ValueError(f"fps={fps!r} is too fast for a GIF: its frame delays are in "
                         f"hundredths of a second and browsers show shorter ones than 2 as "
                         f"slow frames; use fps <= {GIF_MAX_FPS}, or an .mp4")
    if suffix == ".gif" and (1 + hold_last) * 1000 > GIF_MAX_FRAME_MS * fps:
        raise ValueError(f"hold_last={hold_last!r} at fps={fps!r} shows the last GIF frame "
                         f"{(1 + hold_last) * 1000 / fps:g} ms; a GIF frame lasts at most "
                         f"{GIF_MAX_FRAME_MS} ms, so hold_last <= "
                         f"{GIF_MAX_FRAME_MS * fps // 1000 - 1} at this fps")
    show_field = as_bool("show_field", show_field)
    check_seed(seed)
    from policies.registry import as_planner  # as compare reads its planners

    threads = TorchThreads(None)  # as compare: a DVIN planner sets torch's threads
    threads.take()
    with global_rngs_kept():  # the episode seeds them (seed_global_rngs)
        try:
            return _record(env_or_config, as_planner(policy), path, seed, fps, hold_last,
                           show_field, suffix)
        finally:
            threads.give_back()


def _record(env_or_config: UanetParallelEnv | EnvConfig | dict[str, Any] | None,
            policy: Policy, path: Path, seed: int, fps: int, hold_last: int,
            show_field: bool, suffix: str) -> dict[str, Any]:
    """:func:`record_episode` with its arguments checked and its planner made."""
    env, own_env = _as_env(env_or_config)
    try:
        renderer = Renderer(env.config, fps=fps, show_field=show_field)
    except BaseException:
        if own_env:
            env.close()
        raise
    name = getattr(policy, "name", type(policy).__name__)
    frames, frame, fnc_per_step, elapsed_by_step = 0, None, [], []
    try:  # written beside path and renamed at the end: a failed run leaves the old file
        with output_file(path) as tmp:
            writer = _GifWriter(tmp, fps) if suffix == ".gif" else _Mp4Writer(tmp, fps)
            try:
                for elapsed in play_episode(env, policy, seed):
                    world = env.world
                    assert world is not None  # play_episode yields after env.reset
                    elapsed_by_step.append(elapsed)  # time in policy.act so far
                    fnc_per_step.append(float(world.fnc[0]))
                    frame = renderer.draw(world, 0, env.episode, caption=f"policy {name}")
                    writer.append_data(frame)
                    frames += 1
                if frame is not None:
                    frames += writer.hold(frame, hold_last)
            except BaseException:
                writer.abort()
                raise
            writer.close()
    finally:
        renderer.close()
        if own_env:
            env.close()
    world = env.world
    assert world is not None
    steps = world.t
    decision_time = elapsed_by_step[-1]  # play_episode yields after the reset at least
    per_step = np.diff(elapsed_by_step)  # each step's time in policy.act
    first = float(per_step[0]) if per_step.size else 0.0
    return {
        "policy": name,
        "seed": int(seed),
        "split": env.config.split,
        "threshold": env.config.threshold,
        "outcome": str(world.outcome()[0]),
        "steps": steps,
        "initial_fnc": fnc_per_step[0],
        "fnc": fnc_per_step[-1],
        "fnc_per_step": fnc_per_step,
        "steps_above": int(world.steps_above[0]),
        "frames": frames,
        "decision_time_s": decision_time,
        "decision_time_per_step_s": decision_time / max(steps, 1),
        "decision_time_first_s": first,
        "decision_time_median_s": float(np.median(per_step[1:])) if per_step.size > 1
        else first,
        "path": str(path),
    }


def play_episode(env: UanetParallelEnv, policy: Policy, seed: int) -> Iterator[float]:
    """Reset ``env`` to the episode of ``seed`` and run ``policy`` until it ends.

    Yields after the reset and after every step (the state is ``env.world``): the time
    spent in ``policy.act`` so far, in seconds. Actions go through ``policies.base.decide``.
    ``policy.prepare`` (its one-time set-up) runs after the reset, as ``compare`` runs it
    before a planner's first episode, and is not timed.
    """
    observations, infos = env.reset(seed=seed)
    world = env.world
    policy.prepare(env)
    check_env_untouched(policy, env, world, 0, "prepare")
    seed_global_rngs(seed)  # as compare does: a sampling planner replays its episode
    policy.reset(env)
    check_env_untouched(policy, env, world, 0, "reset")
    decision_time = 0.0
    yield decision_time
    while env.agents:
        started = time.perf_counter()
        actions = decide(policy, env, observations, infos)
        decision_time += time.perf_counter() - started
        observations, _, _, _, infos = env.step(actions)
        yield decision_time


def _as_env(spec: UanetParallelEnv | EnvConfig | dict | None) -> tuple[UanetParallelEnv, bool]:
    if isinstance(spec, UanetParallelEnv):
        return spec, False
    if spec is None:
        kwargs = {}
    elif isinstance(spec, EnvConfig):
        kwargs = {f.name: getattr(spec, f.name) for f in fields(spec)}
    elif isinstance(spec, dict):
        kwargs = dict(spec)
    else:
        raise ValueError(f"expected an env, an EnvConfig or a dict of env settings, got "
                         f"{type(spec).__name__}")
    kwargs["render_mode"] = None  # frames come from our own off-screen Renderer
    return UanetParallelEnv(**kwargs), True


class _Mp4Writer:
    def __init__(self, path: Path, fps: int):
        import imageio.v2 as imageio

        # Frames already have even sides: macro_block_size=1 keeps them as they are.
        self._writer = imageio.get_writer(path, format="FFMPEG", mode="I", fps=fps,
                                          codec="libx264", pixelformat="yuv420p",
                                          macro_block_size=1, quality=7,
                                          ffmpeg_log_level="error")

    def append_data(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)

    def hold(self, frame: np.ndarray, extra: int) -> int:
        for _ in range(extra):
            self._writer.append_data(frame)
        return extra

    def close(self) -> None:
        self._writer.close()

    def abort(self) -> None:
        self._writer.close()


class _GifWriter:
    def __init__(self, path: Path, fps: int):
        self.path, self.frame_ms = path, 1000.0 / fps
        self.frames: list[np.ndarray] = []
        self.last_ms = self.frame_ms

    def append_data(self, frame: np.ndarray) -> None:
        self.frames.append(frame)

    def hold(self, frame: np.ndarray, extra: int) -> int:
        self.last_ms = self.frame_ms * (1 + extra)
        return 0

    def abort(self) -> None:
        self.frames.clear()

    def close(self) -> None:
        if not self.frames:
            return
        import imageio.v3 as iio

        durations = [self.frame_ms] * (len(self.frames) - 1) + [self.last_ms]
        iio.imwrite(self.path, np.stack(self.frames), extension=".gif", duration=durations,
                    loop=0)
