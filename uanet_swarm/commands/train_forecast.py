"""``uanet-swarm train-forecast``: the relay forecast of ``dvin-tf`` (policies/train.py)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from uanet_swarm.commands._common import (
    add_env_option,
    command_line,
    given_options,
    parse_env_overrides,
)
from uanet_swarm.paths import writable_path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-forecast", help="train the relay forecast of the time-expanded DVIN (dvin-tf)",
        description="Train the relay forecast of the time-expanded DVIN (DVINConfig."
                    "relay_forecast, not in the paper) by binary cross-entropy on the "
                    "replay's true relay maps of training episodes, on top of the dvin-te "
                    "prior, and write it as a weights file (safetensors + JSON sidecar).")
    p.add_argument("--out", required=True, help="weights file to write (.safetensors)")
    p.add_argument("--episodes", type=int, default=18000,
                   help="training-split episodes (default: 18000, about 23 min and 5 GB "
                        "of memory on a 2-core CPU)")
    p.add_argument("--steps", type=int, default=5, help="sampled steps per episode")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight", type=float, default=0.01,
                   help="lambda: weight of the forecast in the step maps")
    p.add_argument("--hidden", type=int, default=16, help="channels of the forecast CNN")
    p.add_argument("--lookahead", type=int, default=4, help="forecast FNC fields 1..L ahead")
    p.add_argument("--history", type=int, default=2, help="past node-position channels")
    p.add_argument("--fnc-weight", type=float, default=0.004, help="the prior's FNC weight")
    p.add_argument("--agent-moves", choices=("stay", "policy"), default="stay",
                   help="the agent while samples are drawn: stays, or moves by the model's "
                        "own run-time decisions (its trail in the history channels)")
    p.add_argument("--seed", type=int, default=0)
    add_env_option(p)  # the scenario of the training episodes (default: the default one)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--resume", action="store_true",
                   help="go on from the checkpoint an interrupted run left beside --out "
                        "(OUT.checkpoint.safetensors, written after every epoch); options "
                        "not typed take the run's own values, typed ones must match them, "
                        "--epochs may grow")
    p.add_argument("--force", action="store_true",
                   help="replace an existing weights file at --out (the shipped ones "
                        "included); without it an existing file is refused before training")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (each epoch's line is still printed)")
    p.set_defaults(func=run)


#: ``train-forecast`` options and where a checkpoint keeps them: its ``forecast_run``
#: settings, or its model's ``dvin_config``.
_SAVED_AS = {"steps": ("forecast_run", "steps"), "batch": ("forecast_run", "batch"),
             "lr": ("forecast_run", "lr"), "seed": ("forecast_run", "seed"),
             "agent_moves": ("forecast_run", "agent_moves"),
             "threads": ("forecast_run", "torch_threads"),
             "history": ("dvin_config", "history"), "weight": ("dvin_config", "relay_forecast"),
             "hidden": ("dvin_config", "forecast_hidden"),
             "fnc_weight": ("dvin_config", "prior_fnc_weight")}


def _resumed_settings(args: argparse.Namespace, checkpoint: Path, env: dict[str, Any],
                      note: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``--resume``: the options not typed on this command line take the interrupted
    run's values from its checkpoint (set on ``args``); returns the ``--env`` settings
    likewise, and the run's note (its first command line, and this one added under
    ``resumed``). A typed value that differs is left for the resume's check to refuse by
    name; a checkpoint that cannot be read is left for it to name."""
    import json

    from policies.dvin import read_checkpoint
    from policies.train import recorded_commands, resumed_commands

    try:
        metadata = read_checkpoint(checkpoint)[1]
        saved = {"forecast_run": json.loads(metadata["forecast_run"]),
                 "dvin_config": json.loads(metadata["dvin_config"])}
        epochs = json.loads(metadata.get("epochs", "null"))
        if not (isinstance(saved["forecast_run"], dict)
                and isinstance(saved["dvin_config"], dict)):
            return env, note
    except (KeyError, TypeError, ValueError):
        return env, note
    note = resumed_commands(recorded_commands(metadata, "note"), note["command"])
    given = given_options(args)
    for option, (where, key) in _SAVED_AS.items():
        if option not in given and key in saved[where]:
            setattr(args, option, saved[where][key])
    run = saved["forecast_run"]
    if "episodes" not in given and isinstance(run.get("seeds"), dict):
        args.episodes = run["seeds"].get("count", args.episodes)
    if "lookahead" not in given and isinstance(saved["dvin_config"].get("lookahead"), list):
        args.lookahead = len(saved["dvin_config"]["lookahead"])
    if "epochs" not in given:
        if not isinstance(epochs, int) or isinstance(epochs, bool):
            raise ValueError(f"{checkpoint} does not record the run's --epochs (written "
                             "before it did): give --epochs")
        args.epochs = epochs
    return (env if "env" in given or not isinstance(run.get("env"), dict) else run["env"],
            note)


def run(args: argparse.Namespace) -> int:
    import torch

    from policies.dvin import time_expanded_prior
    from policies.train import (
        check_not_replacing,
        check_weights_path,
        forecast_checkpoint_path,
        forecast_env,
        nothing_to_resume,
        save_weights,
        train_relay_forecast,
    )
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.core import MAX_TORCH_SEED

    out = check_weights_path(args.out)  # a .safetensors path, not its own sidecar
    checkpoint = forecast_checkpoint_path(out)
    env_settings = parse_env_overrides(args.env)
    if args.resume and not checkpoint.exists():
        raise nothing_to_resume(checkpoint)  # before the settings it would take from it
    note = {"command": command_line(getattr(args, "argv", None))}  # kept through resumes
    if args.resume:
        env_settings, note = _resumed_settings(args, checkpoint, env_settings, note)
    for name in ("episodes", "epochs", "batch", "hidden", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    for name in ("lookahead", "history"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name} must be >= 0, got {getattr(args, name)}")
    if not 0 <= args.seed <= MAX_TORCH_SEED:
        raise ValueError(f"--seed must be in 0..{MAX_TORCH_SEED}, got {args.seed}")
    if args.steps < 1:  # and at most the episode's steps, checked with --env below
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ValueError(f"--lr must be a finite number > 0, got {args.lr}")
    if not 0 < args.weight <= 1:
        raise ValueError(f"--weight must be in (0, 1], got {args.weight}")
    if not args.resume:  # a resume may finish (rewrite) its own weights
        check_not_replacing(out, args.force)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)  # the forecast's initial weights
    model = time_expanded_prior(args.lookahead, fnc_weight=args.fnc_weight,
                                history=args.history, relay_forecast=args.weight,
                                forecast_hidden=args.hidden)  # checks the model's settings
    env = forecast_env(env_settings, model.config)
    max_steps = EnvConfig.from_kwargs(**env).max_steps
    if args.steps > max_steps:
        raise ValueError(f"--steps must be in 1..{max_steps} (the episode's steps), got "
                         f"{args.steps}")
    writable_path(out), writable_path(out.with_suffix(".json"))  # before the long run
    losses = train_relay_forecast(model, range(args.episodes), steps=args.steps,
                                  epochs=args.epochs, batch=args.batch, lr=args.lr,
                                  seed=args.seed, agent_moves=args.agent_moves, env=env,
                                  progress=not args.no_progress, echo=True,
                                  checkpoint=checkpoint, resume=args.resume, note=note)
    settings = {name: getattr(args, name) for name in (
        "episodes", "steps", "epochs", "batch", "lr", "weight", "hidden", "lookahead",
        "history", "fnc_weight", "agent_moves", "seed", "threads")}
    save_weights(out, model, {**note, "losses": losses,  # command (+ resumed)
                              "settings": {**settings, "env": env}})
    checkpoint.unlink()  # the run is in the weights now
    print(f"relay forecast trained (loss {losses[0]:.5f} -> {losses[-1]:.5f}); "
          f"weights written to {out} and {out.with_suffix('.json')}")
    return 0
