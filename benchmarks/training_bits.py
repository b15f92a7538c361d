"""Do two hosts train the same bits? Digests of two short seeded training runs.

    python benchmarks/training_bits.py [--threads 2] [--kernels]

Trains, from seed 0, the ``dvin-tf`` relay forecast (``train_relay_forecast``, 60
training episodes x 5 steps, 2 epochs) and the paper's DVIN (``train``, one epoch of 64
episodes), and prints a SHA-256 prefix of each model's tensors with this host's
``platform_info()``. Two hosts that print the same digests train the same bits; the
shipped weights record the host they were trained on (their JSON sidecar's
``platform``; files from before 2026-12-17 have none). ``--kernels`` runs the same again
in child processes with torch held to other CPU kernels (``ONEDNN_MAX_CPU_ISA=AVX2``:
oneDNN's convolutions; ``ATEN_CPU_CAPABILITY=avx2``: ATen's own vectorised ops), which
is what a host with other CPU features would pick, and says which digests change
(docs/dvin.md, the ``dvin-tf`` rerun). About 45 s per run on the 2-core VM (2 min 20 s
with ``--kernels``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import torch

from policies.dvin import DVIN, checkpoint_digest, time_expanded_prior
from policies.train import TrainConfig, train, train_relay_forecast
from uanet_swarm.paths import platform_info

#: Child-process settings for ``--kernels``: what a host with fewer CPU features runs.
KERNEL_SETTINGS = {"oneDNN held to AVX2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
                   "ATen held to AVX2": {"ATEN_CPU_CAPABILITY": "avx2"}}


def digest(model: DVIN) -> str:
    """A prefix of the model tensors' SHA-256 (``checkpoint_digest``: names, dtypes,
    shapes and bytes)."""
    return checkpoint_digest(model.state_dict(), {})[:16]


def digests(threads: int) -> dict[str, str]:
    """The two short runs' digests at ``threads`` torch threads."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    forecast = time_expanded_prior(4, fnc_weight=0.004, history=2, relay_forecast=0.01,
                                   forecast_hidden=16)  # dvin-tf's recipe, smaller
    train_relay_forecast(forecast, range(60), steps=5, epochs=2, batch=64, lr=1e-3, seed=0,
                         progress=False)
    config = TrainConfig.from_dict({**TrainConfig().to_dict(), "epochs": 1,
                                    "episodes_per_epoch": 64, "eval_episodes": 0,
                                    "threads": threads})
    with tempfile.TemporaryDirectory() as run:
        dvin = train(config, run, progress=False)
    return {"relay forecast (dvin-tf)": digest(forecast), "Q-learning (dvin)": digest(dvin)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--kernels", action="store_true",
                        help="also run with torch held to other CPU kernels")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # child
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    here = digests(args.threads)
    if args.json:
        print(json.dumps(here))
        return
    print("host:", json.dumps(platform_info()))
    for name, value in here.items():
        print(f"{name:26s} {value}")
    if not args.kernels:
        return
    for label, settings in KERNEL_SETTINGS.items():
        child = subprocess.run(
            [sys.executable, __file__, "--threads", str(args.threads), "--json"],
            env={**os.environ, **settings}, capture_output=True, text=True, check=True)
        other = json.loads(child.stdout.strip().splitlines()[-1])
        for name, value in other.items():
            same = "same bits" if value == here[name] else "other bits"
            print(f"{label:20s} {name:26s} {value}  ({same})")


if __name__ == "__main__":
    main()
