"""The value iteration's backups, each form beside the one it replaced (docs/dvin.md,
Decision time; every run in docs/performance.md).

    python benchmarks/bench_backups.py [--batches 1 16 64] [--repeats 15] [--threads 1]

On real model inputs (the shipped DVIN's reward maps, ``dvin-te``'s step maps, test
episode starts) it prints the best milliseconds per sample of:

- the paper's module, K = 40 backups: ``conv2d`` over ``[R, V]`` then the max over the
  action channels (Eqs. 1-2, the plain form), against ``_backups``' torch loop (the
  convolution as a (9 actions x 9 taps) matrix times V's 9 shifts, in preallocated
  buffers; training's forward) and its compiled loop (numba, ``_fma_backups``: inference);
- the time-expanded module with the grid's moves as kernels (``dvin-te``, 20 steps left;
  ``q_values``, so its step maps are included): the matrix backups against the max-pool
  backups (``_pooled_backups``; compiled, ``_pooling_loop``, for batches above 16 in
  passes of 16 and of 64 samples, ``_POOLED_CHUNK``; and its torch loop);
- ``dvin-tf``'s relay forecast CNN (``DVIN.relay_logits``, default memory layout) against
  the same CNN on a channels-last input, with the largest difference of their logits (an
  experiment: not used, as it would make inference and training round differently);
- a 3x3 max over a ``(16, 34, 34)`` map: ``max_pool2d`` against a max over rows then
  columns (``_pooled_backups``' form);
- torch's cost of one small operation (``torch.maximum`` of two ``(1, 34, 34)`` maps).

Every round times every variant in turn, so a slow spell of a shared machine hits all alike.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from typing import Any
from unittest import mock

import numpy as np
import torch
import torch.nn.functional as F

import policies.dvin as dvin
from policies.dvin import (
    DVIN,
    DVINPolicy,
    ForecastDVINPolicy,
    TimeExpandedDVINPolicy,
    model_input,
    observe_for,
)
from uanet_swarm.config import EnvConfig
from uanet_swarm.world import World


def conv_backups(reward: torch.Tensor, weight: torch.Tensor, k: int, outside: float
                 ) -> torch.Tensor:
    """The plain form of Eqs. 1-2, as ``DVIN.value_iteration`` ran at inference before
    ``_backups`` (commit 5ccb0f7): ``Q = conv(R) + conv(V)``, ``V = max_a Q``; R is
    ``outside`` off the map and V is 0 there."""
    w_reward, w_value = weight[:, :1], weight[:, 1:]
    q_reward = F.conv2d(F.pad(reward, (1, 1, 1, 1), value=outside), w_reward)
    value = torch.zeros_like(reward)
    for _ in range(k):
        q = q_reward + F.conv2d(value, w_value, padding=1)  # Eq. 1
        value = torch.amax(q, dim=1, keepdim=True)  # Eq. 2
    return value


def rows_then_columns(padded: torch.Tensor) -> torch.Tensor:
    rows = torch.maximum(torch.maximum(padded[:, :, :-2], padded[:, :, 1:-1]), padded[:, :, 2:])
    return torch.maximum(torch.maximum(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:])


def best_ms(variants: dict[str, Callable[[], Any]], per: dict[str, int],
            repeats: int) -> dict[str, float]:
    """Best milliseconds per sample (``per[name]`` samples a call) of each variant."""
    for run in variants.values():
        run()  # warm-up
    best = dict.fromkeys(variants, float("inf"))
    for _ in range(repeats):
        for name, run in variants.items():
            start = time.perf_counter()
            run()
            best[name] = min(best[name], 1e3 * (time.perf_counter() - start) / per[name])
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = max(args.batches)
    world = World.from_seeds(EnvConfig(split="test"), range(n))
    cells = torch.as_tensor(world.agent_pos[:, 0])
    left = np.full(n, world.config.max_steps)
    shipped, expanded = DVINPolicy(threads=None), TimeExpandedDVINPolicy(4, threads=None)
    print(f"torch {torch.__version__}, {args.threads} thread(s), grid "
          f"{world.config.grid_size}, best of {args.repeats} rounds, ms per sample")

    model: DVIN = shipped.model
    cfg = model.config
    with torch.no_grad():
        rewards = model.reward_map(model_input(observe_for(world, cfg)[:, 0], cfg, 1.0))
    te: DVIN = expanded.model
    te_x = model_input(observe_for(world, te.config)[:, 0], te.config, 1.0)
    tf: DVIN = ForecastDVINPolicy(threads=None).model
    tf_x = model_input(observe_for(world, tf.config)[:, 0], tf.config, 1.0)
    weight, k, outside = model.vi.weight, cfg.vi_iterations, cfg.out_of_map_value
    no_gamma = mock.patch.object(DVIN, "_move_gamma", return_value=None)
    for b in args.batches:
        r, x, c = rewards[:b], te_x[:b], cells[:b]

        def matrix_te(x: torch.Tensor = x, c: torch.Tensor = c, b: int = b) -> Any:
            with no_gamma:
                return te.q_values(x, c, left[:b])

        def pooled(size: int, x: torch.Tensor = x, c: torch.Tensor = c, b: int = b,
                   compiled: bool = True) -> Callable[[], Any]:
            def run() -> Any:
                loop = dvin._compiled_pooling if compiled else None
                with (mock.patch.object(dvin, "_POOLED_CHUNK", size),
                      mock.patch.object(dvin, "_compiled_pooling", loop)):
                    return te.q_values(x, c, left[:b])
            return run

        def matrix(r: torch.Tensor = r) -> torch.Tensor:
            with mock.patch.object(dvin, "_compiled_backups", None):  # the torch loop
                return dvin._backups(r, weight, k, outside)[0]

        variants: dict[str, Callable[[], Any]] = {
            "paper's module: conv2d backups": partial(conv_backups, r, weight, k, outside),
            "paper's module: _backups (matrix)": matrix,
            "dvin-te: matrix backups": matrix_te,
        }
        if dvin._compiled_backups is not None:
            variants["paper's module: compiled loop (numba)"] = partial(
                dvin._backups, r, weight, k, outside)
        if b > 16:  # batches of 16 or fewer run in one pass
            variants["dvin-te: max-pool backups, passes of 16"] = pooled(16)
            variants["dvin-te: max-pool backups, passes of 64"] = pooled(64)
        else:
            variants["dvin-te: max-pool backups"] = pooled(64)
        variants["dvin-te: max-pool backups, torch loop"] = pooled(64, compiled=False)
        with torch.no_grad():
            same = (torch.equal(conv_backups(r, weight, k, outside).reshape(-1), matrix())
                    and torch.equal(matrix(), dvin._backups(r, weight, k, outside)[0])
                    and torch.equal(matrix_te(), pooled(64)())
                    and torch.equal(pooled(64)(), pooled(64, compiled=False)()))
            print(f"batch {b:3d}  conv2d == matrix == compiled loop and matrix == max-pool "
                  f"(compiled == torch loop), bit for bit: {same}")
            for name, ms in best_ms(variants, dict.fromkeys(variants, b), args.repeats).items():
                print(f"batch {b:3d}  {name:42s} {ms:8.3f}")
            forecast_in = tf.forecast_input(tf_x[:b])
            assert tf.forecaster is not None
            layouts: dict[str, Callable[[], Any]] = {
                "dvin-tf forecast: default layout": partial(tf.relay_logits, tf_x[:b]),
                "dvin-tf forecast: channels-last": partial(
                    tf.forecaster, forecast_in.contiguous(memory_format=torch.channels_last))}
            gap = (layouts["dvin-tf forecast: default layout"]()
                   - layouts["dvin-tf forecast: channels-last"]()).abs().max().item()
            for name, ms in best_ms(layouts, dict.fromkeys(layouts, b), args.repeats).items():
                print(f"batch {b:3d}  {name:42s} {ms:8.3f}")
            print(f"batch {b:3d}  {'dvin-tf forecast: largest logit difference':42s} {gap:8.1e}")
    padded = torch.randn(16, 34, 34)
    small = torch.zeros(1, 34, 34)
    micro = {"3x3 max of (16, 34, 34): max_pool2d": lambda: F.max_pool2d(padded, 3, stride=1),
             "3x3 max of (16, 34, 34): rows then columns": lambda: rows_then_columns(padded),
             "one small op (torch.maximum, 1x34x34)": lambda: torch.maximum(small, small)}
    for name, ms in best_ms(micro, dict.fromkeys(micro, 1), 20 * args.repeats).items():
        print(f"{name:52s} {1e3 * ms:8.1f} us")


if __name__ == "__main__":
    main()
