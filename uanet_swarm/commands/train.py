"""``uanet-swarm train``: episodic Q-learning of the DVIN (policies/train.py)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from uanet_swarm.commands._common import (
    add_env_option,
    command_line,
    given_options,
    parse_env_overrides,
)
from uanet_swarm.config import LOOKAHEAD_SOURCES
from uanet_swarm.paths import writable_path

_DEFAULT_OUT = "runs/dvin"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train the DVIN by episodic Q-learning (paper Section 3.2.3)",
        description="Train the DVIN by episodic Q-learning. Defaults are the paper's values "
                    "(32 epochs of 4440 episodes, gamma 0.99, epsilon 0.2, Adam lr 0.01, "
                    "K = 40): about 2 hours on a 2-core CPU; the shipped weights took --fnc-field "
                    "--epochs 3 --episodes-per-epoch 512, 2-3 minutes (docs/dvin.md). Writes "
                    "OUT/log.csv, OUT/checkpoint.safetensors (resumable) and "
                    "OUT/best.safetensors (best held-out success).")
    p.add_argument("--out", default=_DEFAULT_OUT, help=f"run folder (default {_DEFAULT_OUT})")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint; options not "
                        "typed take the run's own values (its --epochs too), typed ones "
                        "must match them, --epochs may grow")
    p.add_argument("--epochs", type=int, default=32,
                   help="epochs in all, also when resuming (paper: 32)")
    p.add_argument("--episodes-per-epoch", type=int, default=4440,
                   help="training episodes rolled out per epoch")
    p.add_argument("--batch-worlds", type=int, default=16,
                   help="episodes rolled out together per Adam step")
    p.add_argument("--lr", type=float, default=0.01, help="Adam's learning rate (paper: 0.01)")
    p.add_argument("--gamma", type=float, default=0.99,
                   help="discount of the episodic returns R_t = r_t + gamma R_t+1 (paper: 0.99)")
    p.add_argument("--epsilon", type=float, default=0.2,
                   help="epsilon-greedy exploration while training (paper: 0.2)")
    p.add_argument("--max-grad-norm", type=float, default=10.0,
                   help="gradient-norm clipping (inf: none; not in the paper)")
    p.add_argument("--targets", choices=("returns", "oracle", "rewards", "imitation"),
                   default="returns",
                   help="regress Q on the episodic returns (paper), on the exhaustive "
                        "method's Q* of all 9 actions, (--time-expanded) regress the "
                        "per-step reward maps on the true ones, or imitate the exhaustive "
                        "method's optimal actions (one agent; docs/dvin.md)")
    p.add_argument("--imitation-tau", type=float, default=0.01,
                   help="softmax temperature of --targets imitation")
    p.add_argument("--fnc-shaping", type=float, default=0.0,
                   help="potential-based reward shaping c (gamma FNC' - FNC) (not in the "
                        "paper; 0: off)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the weights and of every random draw of the run")
    p.add_argument("--train-episodes", type=int, default=0,
                   help="reuse train seeds 0..N-1 (0: fresh episodes every batch)")
    p.add_argument("--eval-episodes", type=int, default=200,
                   help="held-out test episodes evaluated after each epoch")
    p.add_argument("--n-agents", type=int, default=1,
                   help="learning agents per episode, one shared policy")
    add_env_option(p)  # TrainConfig.env: the scenario trained and evaluated on
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--vi-iterations", type=int, default=40, help="K (paper: 40)")
    p.add_argument("--hidden-channels", type=int, default=64)
    p.add_argument("--history", type=int, default=0,
                   help="past node-position channels in the input (paper: 0)")
    p.add_argument("--fnc-field", action=argparse.BooleanOptionalAction, default=False,
                   help="feed the FNC field (relay cells) to the model (paper: no)")
    p.add_argument("--lookahead", type=_steps, nargs="+", default=[], metavar="H",
                   help="look-ahead FNC-field channels H steps ahead; A-B for every step "
                        "from A to B (not in the paper; docs/dvin.md)")
    p.add_argument("--lookahead-source", choices=LOOKAHEAD_SOURCES, default="forecast",
                   help="forecast from the past, or the replay's true future (privileged: "
                        "a diagnostic)")
    p.add_argument("--coords", action=argparse.BooleanOptionalAction, default=False,
                   help="append cell-coordinate channels to the model input (not in the "
                        "paper; docs/dvin.md)")
    p.add_argument("--time-expanded", action=argparse.BooleanOptionalAction, default=False,
                   help="time-expanded VI module: one reward map per future step from the "
                        "look-ahead fields (not in the paper; needs --fnc-field)")
    p.add_argument("--init", choices=("random", "relay"), default="random",
                   help="initial weights: random, or the relay-seeking prior (needs "
                        "--fnc-field); see docs/dvin.md")
    p.add_argument("--prior-discount", type=float, default=None,
                   help="discount of the relay prior's VI kernels (default 0.7; 0.99, the "
                        "returns' gamma, with --time-expanded)")
    p.add_argument("--prior-fnc-weight", type=float, default=0.004,
                   help="time-expanded relay prior: reward per unit of FNC on cells that "
                        "do not reach the threshold (breaks ties towards higher FNC)")
    p.add_argument("--export", metavar="WEIGHTS",
                   help="after training, write OUT/best.safetensors to WEIGHTS "
                        "(.safetensors, + a .json sidecar)")
    p.add_argument("--force", action="store_true",
                   help="let --export replace an existing weights file (the shipped ones "
                        "included); without it an existing file is refused before training")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (each epoch's line is still printed)")
    p.set_defaults(func=run)


def _steps(text: str) -> list[int]:
    """``"4"`` -> [4]; ``"1-12"`` -> [1, ..., 12]."""
    try:
        first, _, last = text.partition("-")
        lo, hi = int(first), int(last or first)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a step or a range A-B: {text!r}") from None
    if hi < lo:
        raise argparse.ArgumentTypeError(f"empty range {text!r}")
    return list(range(lo, hi + 1))


def _config(args: argparse.Namespace) -> Any:
    """The run's ``TrainConfig``; a bad setting is a ``ValueError`` naming the field and
    its flag (``invalid TrainConfig.epochs (--epochs)=0: ...``). With ``--resume``, every
    setting not typed on this command line comes from the run's checkpoint (``--epochs``
    too: a run stopped early goes on to its own target) before anything is checked; a
    typed one that differs is left for ``check_run_folder`` to refuse by name."""
    from policies.dvin import DVINConfig
    from policies.train import TrainConfig

    discount = (args.prior_discount if args.prior_discount is not None
                else 0.99 if args.time_expanded else 0.7)
    dvin = dict(
        vi_iterations=args.vi_iterations, hidden_channels=args.hidden_channels,
        history=args.history, fnc_field=args.fnc_field, init=args.init,
        coords=args.coords, lookahead=tuple(h for steps in args.lookahead for h in steps),
        lookahead_source=args.lookahead_source, time_expanded=args.time_expanded,
        prior_discount=discount, prior_fnc_weight=args.prior_fnc_weight)
    run = dict(
        epochs=args.epochs, episodes_per_epoch=args.episodes_per_epoch,
        batch_worlds=args.batch_worlds, gamma=args.gamma, epsilon=args.epsilon,
        lr=args.lr, max_grad_norm=args.max_grad_norm, fnc_shaping=args.fnc_shaping,
        seed=args.seed, targets=args.targets, imitation_tau=args.imitation_tau,
        train_episodes=args.train_episodes, eval_episodes=args.eval_episodes,
        n_agents=args.n_agents, threads=args.threads, env=parse_env_overrides(args.env))
    saved = _saved_config(args) if args.resume else None
    try:
        if saved is None:
            return TrainConfig(dvin=DVINConfig(**dvin), **run)
        given = given_options(args)
        typed_dvin = {k: v for k, v in dvin.items() if k in given}
        typed_run = {k: v for k, v in run.items() if k in given}
        return TrainConfig.from_dict({**saved, **typed_run,
                                      "dvin": {**saved["dvin"], **typed_dvin}})
    except ValueError as err:
        raise ValueError(re.sub(r"(?:TrainConfig|DVINConfig)\.(\w+)=", lambda m: (
            f"{m[0][:-1]} (--{m[1].replace('_', '-')})=" if hasattr(args, m[1]) else m[0]),
            str(err), count=1)) from None


def _saved_config(args: argparse.Namespace) -> dict[str, Any] | None:
    """The ``train_config`` of the checkpoint in ``--out`` as a dict, or None where there
    is none to read (the resume check then says what is wrong with the folder)."""
    import json

    from policies.dvin import read_checkpoint
    from policies.train import TrainConfig

    ckpt = Path(args.out) / "checkpoint.safetensors"
    if not ckpt.is_file():
        return None
    try:
        saved = TrainConfig.from_dict(json.loads(read_checkpoint(ckpt)[1]["train_config"]))
    except (KeyError, TypeError, ValueError):
        return None  # not a training checkpoint: the resume check names it
    return saved.to_dict()


def run(args: argparse.Namespace) -> int:
    from policies.train import (
        check_not_replacing,
        check_run_folder,
        check_weights_path,
        completed_epochs,
        export_weights,
        train,
    )

    config = _config(args)
    if args.export:  # .safetensors (not its own .json sidecar), not the run's checkpoint
        check_weights_path(args.export, args.out)
        check_not_replacing(args.export, args.force)
    check_run_folder(args.out, config, args.resume)  # before the export's folder is made
    if args.export:
        writable_path(args.export), writable_path(Path(args.export).with_suffix(".json"))
    out = Path(args.out)
    done = completed_epochs(out) if args.resume else 0  # as its checkpoint says
    if args.resume and done >= config.epochs:
        print(f"the run in {args.out}/ has done {done} epochs (--epochs {config.epochs}): "
              "nothing to train, no file of the run changed (a larger --epochs "
              "continues it)")
    else:
        train(config, args.out, resume=args.resume, progress=not args.no_progress, echo=True,
              command=command_line(getattr(args, "argv", None)))
        files = [f for f in ("log.csv", "checkpoint.safetensors", "best.safetensors")
                 if (out / f).exists()]  # no best.safetensors without held-out episodes
        print(f"run written to {args.out}/ ({', '.join(files)})")
    if args.export:
        source = out / "best.safetensors"
        if not source.exists():
            source = out / "checkpoint.safetensors"
        command = command_line(getattr(args, "argv", None))
        print(f"weights exported to {export_weights(source, args.export, command)}")
    return 0
