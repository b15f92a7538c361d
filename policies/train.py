"""Episodic Q-learning of the DVIN (paper Section 3.2.3 and 4), CleanRL style.

Read top to bottom, one update is the paper's loop:

1. roll out whole episodes on ``batch_worlds`` worlds at once, every agent choosing with
   Algorithm 1's training branch (epsilon-greedy on the pseudo action values, Eq. 9);
2. after the episodes end, episodic returns ``R_t = r_t + gamma R_{t+1}`` (Eq. 12);
3. loss ``sum_t (R_t - Q(s_t, a_t))^2`` per episode (Eqs. 10-11), averaged over episodes;
4. one Adam step (paper: lr 0.01), gradient norm clipped at ``max_grad_norm``.

The policy is fixed while its episodes run (weights change "after the entire episode"),
so the rollout runs without gradients and the loss re-evaluates Q on the stored states.

An epoch is ``episodes_per_epoch`` training episodes, then an evaluation of the run-time
policy on held-out ``split="test"`` episodes, one CSV row, and an atomic checkpoint (model,
Adam state, configs, epoch) from which :func:`train` resumes bit for bit: every random
draw of epoch ``e`` comes from ``numpy.random.default_rng([seed, e])``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.dvin import (
    DVIN,
    CheckpointError,
    DVINConfig,
    DVINPolicy,
    agent_cells,
    check_model_tensors,
    model_input,
    nonfinite_tensor,
    observe_for,
    read_checkpoint,
    save_checkpoint,
    select_actions,
)
from uanet_swarm.config import EnvConfig, reject_unknown_fields
from uanet_swarm.core import (
    MAX_TORCH_SEED,
    as_int,
    is_finite_real,
    is_int,
    reaches_threshold,
    short_repr,
)
from uanet_swarm.paths import atomic_write, platform_info, strict_json, writable_path
from uanet_swarm.scenario import check_seed
from uanet_swarm.world import World

CSV_FIELDS = ("epoch", "episodes", "updates", "loss", "mean_reward", "success_rate",
              "eval_mean_reward", "eval_success_rate", "seconds")
#: Held-out episodes for the per-epoch evaluation: test-split seeds from here on, so the
#: benchmark's test seeds 0..9999 are never used to pick a checkpoint.
EVAL_SEED_OFFSET = 100_000
TARGETS = ("returns", "oracle", "rewards", "imitation")


@dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run. Defaults: the paper's values where it gives them."""

    dvin: DVINConfig = field(default_factory=DVINConfig)
    """The model (K = 40 value iterations, observation channels)."""
    epochs: int = 32
    """Training epochs (paper: 32)."""
    episodes_per_epoch: int = 4440
    """Training episodes per epoch (paper: 4440)."""
    batch_worlds: int = 16
    """Episodes rolled out together; one Adam step per batch (paper: one per episode;
    16 keeps enough updates per CPU-minute while batching the rollout)."""
    gamma: float = 0.99
    """Discount of the episodic returns, Eq. 12 (paper: 0.99)."""
    epsilon: float = 0.2
    """Exploration of the training phase's epsilon-greedy policy, Eq. 9 (paper: 0.2)."""
    lr: float = 0.01
    """Adam's learning rate (paper: 0.01)."""
    targets: str = "returns"
    """What Q(s, a) is regressed on: ``"returns"``, the paper's episodic returns of the
    action taken (Eqs. 10-12); or ``"oracle"`` (not in the paper; one agent only): the
    exhaustive method's exact ``Q*(s, a)`` for all 9 actions
    (``baselines.exhaustive.optimal_action_values``), computed from the replay's future
    for training only. The policy still sees only its observation, so it learns
    ``E[Q* | observation]``: a dense, low-variance target in place of one sampled return.
    ``"rewards"`` (not in the paper; time-expanded module, one agent): no value targets;
    the step maps ``R_j``, ``C_j`` are regressed on the env's true reward and
    continuation maps of every future step (from the replay's future, training only), so
    ``R_j`` learns ``E[reward of arriving at a cell at step j | observation]``.
    ``"imitation"`` (not in the paper; one agent): cross-entropy between
    ``softmax(Q(s, .) / imitation_tau)`` and the oracle's optimal actions at ``s`` (those
    within 1e-6 of ``max_a Q*``, uniformly); steps where every action is optimal are
    skipped. Only the ranking of the actions is trained, not the values."""
    imitation_tau: float = 0.01
    """Temperature of the ``"imitation"`` loss's softmax over the action values."""
    fnc_shaping: float = 0.0
    """Potential-based shaping (not in the paper; 0 = off): each step's reward gets
    ``c (gamma FNC_{t+1} - FNC_t)`` in the returns, which leaves the optimal policy as it is."""
    max_grad_norm: float = 10.0
    """Gradient norm clip (not in the paper; keeps lr 0.01 stable through K = 40 backups)."""
    seed: int = 0
    """Seeds the initial weights and every random draw (exploration, episode choice)."""
    train_episodes: int = 0
    """Draw training episodes from train-split seeds ``0..train_episodes-1`` (0: fresh
    seeds every batch, never reused)."""
    eval_episodes: int = 200
    """Held-out test-split episodes evaluated after every epoch (0: no evaluation)."""
    n_agents: int = 1
    """Learning agents per world, all driven by the one shared DVIN."""
    env: dict[str, Any] = field(default_factory=dict)
    """Other :class:`EnvConfig` settings (empty: the default scenario)."""
    threads: int = 2
    """``torch.set_num_threads``; results are exactly reproducible at a fixed value."""

    def __post_init__(self) -> None:
        def fail(name: str, why: str) -> None:
            raise ValueError(f"invalid TrainConfig.{name}={short_repr(getattr(self, name))}: "
                             f"{why}")

        for name in ("epochs", "episodes_per_epoch", "batch_worlds", "seed", "train_episodes",
                     "eval_episodes", "n_agents", "threads"):
            value = getattr(self, name)
            if not is_int(value):
                fail(name, "must be an int")
            object.__setattr__(self, name, int(value))  # numpy ints: plain, JSON-able
        for name in ("gamma", "epsilon", "lr", "imitation_tau", "fnc_shaping",
                     "max_grad_norm"):
            value = getattr(self, name)
            if not (is_finite_real(value) or name == "max_grad_norm" and value == math.inf):
                fail(name, "must be a finite real number" + (
                    " (or math.inf: no clipping)" if name == "max_grad_norm" else ""))
            object.__setattr__(self, name, float(value))
        if not isinstance(self.targets, str):
            fail("targets", "must be a str")
        if not isinstance(self.dvin, DVINConfig):
            fail("dvin", "must be a DVINConfig")
        if not isinstance(self.env, dict):
            fail("env", "must be a dict of EnvConfig settings")
        owned = sorted(set(self.env) & ({"n_agents", "split"} | set(self.dvin.env_settings())))
        if owned:
            fail("env", f"{owned} are set by TrainConfig.n_agents, the split (train, then "
                 "test for evaluation) and the DVIN config's channels, not by env")
        for key, value in self.env.items():  # checkpoints keep the config as JSON
            items = value if isinstance(value, (list, tuple)) else [value]
            if not all(v is None or isinstance(v, (str, int, float, bool)) for v in items):
                fail("env", f"{key}={value!r} is not a plain value (checkpoints store the "
                     "config as JSON; give e.g. comm_range or a mobility file path)")
        for name in ("epochs", "episodes_per_epoch", "batch_worlds", "n_agents", "threads"):
            if getattr(self, name) < 1:
                fail(name, "must be >= 1")
        for name in ("seed", "train_episodes", "eval_episodes"):
            if getattr(self, name) < 0:
                fail(name, "must be >= 0")
        if self.seed > MAX_TORCH_SEED:
            fail("seed", f"must be <= {MAX_TORCH_SEED} (torch.manual_seed)")
        if not 0.0 <= self.gamma <= 1.0:
            fail("gamma", "must be in [0, 1]")
        if not 0.0 <= self.epsilon <= 1.0:
            fail("epsilon", "must be in [0, 1]")
        if not self.lr > 0:
            fail("lr", "must be > 0")
        if self.targets not in TARGETS:
            fail("targets", f"must be one of {TARGETS}")
        if not self.imitation_tau > 0:
            fail("imitation_tau", "must be > 0")
        if self.targets != "returns" and self.n_agents != 1:
            fail("targets", f"{self.targets} targets need n_agents=1")
        if self.targets == "rewards" and not (self.dvin.time_expanded
                                              and self.dvin.init == "relay"):
            fail("targets", "reward-map targets train the step maps only: they need the "
                 "time-expanded module with init='relay' (VI kernels = the grid's moves)")
        if self.targets != "returns" and self.fnc_shaping:
            fail("fnc_shaping", f"shaping changes the returns; {self.targets} targets use "
                 "the env's own rewards (set fnc_shaping=0)")
        if self.targets == "rewards" and self.env.get("continuous", False):
            fail("targets", "reward-map targets end the episode at success: not for "
                 "continuous=True")
        if not self.fnc_shaping >= 0:
            fail("fnc_shaping", "must be >= 0")
        if not self.max_grad_norm > 0:
            fail("max_grad_norm", "must be > 0 (use math.inf for no clipping)")
        self.env_config()  # validates the env settings now, not mid-run

    def env_config(self, split: str = "train") -> EnvConfig:
        """The default scenario with the observation channels the model reads."""
        return EnvConfig.from_kwargs(**{**self.env, "n_agents": self.n_agents, "split": split,
                                        **self.dvin.env_settings()})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        reject_unknown_fields(cls, values, "TrainConfig field")
        values = dict(values)
        values["dvin"] = DVINConfig.from_dict(values.get("dvin", {}))
        return cls(**values)


# --- 1. rollout ------------------------------------------------------------------------
@dataclass
class Rollout:
    """The transitions of whole episodes of B worlds x k agents, step by step.

    ``inputs`` ``(N, C, G, G)``, ``cells`` ``(N, 2)``, ``actions`` ``(N,)`` and
    ``returns`` ``(N,)`` (Eq. 12) for the N steps taken by live agents;
    ``episode_rewards`` ``(B * k,)`` summed rewards; ``success`` ``(B,)``;
    ``targets`` ``(N, 9)``: the oracle's ``Q*(s_t, .)`` when asked for, else None;
    ``steps_left`` ``(N,)``: steps left in the episode at each step (the time-expanded
    module's horizon); ``reward_maps``, when asked for: the true reward and continuation
    maps ``(N, H, G, G)`` of steps ``t+1..t+H`` and their valid mask ``(N, H)``.
    """

    inputs: torch.Tensor
    cells: torch.Tensor
    actions: torch.Tensor
    returns: torch.Tensor
    episode_rewards: np.ndarray
    success: np.ndarray
    targets: torch.Tensor | None = None
    steps_left: torch.Tensor | None = None
    reward_maps: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None


@dataclass(frozen=True)
class Decision:
    """One step of Algorithm 1's training branch for the acting agents of a batch."""

    actions: np.ndarray
    """``(B, k)`` int64: the chosen actions, 0 (stay) for agents not acting."""
    acting: np.ndarray
    """``(B, k)`` bool: the agents that decided."""
    inputs: torch.Tensor
    """``(N, C, G, G)``: their model inputs (observation map + goal map), in ``acting`` order."""
    cells: torch.Tensor
    """``(N, 2)``: their cells."""
    chosen: np.ndarray
    """``(N,)``: their actions."""
    steps_left: torch.Tensor
    """``(N,)``: the steps left in the episode."""


def explore(model: DVIN, world: World, epsilon: float, rng: np.random.Generator,
            acting: np.ndarray | None = None) -> Decision:
    """Epsilon-greedy on the pseudo action values (Eq. 9; stay once FNC reaches the
    threshold) for ``acting`` agents (default: alive, in running worlds)."""
    cfg = world.config
    if acting is None:
        acting = world.alive & ~world.done[:, None]  # (B, k)
    obs = observe_for(world, model.config)[acting]  # (N, C, G, G)
    x = model_input(obs, model.config, cfg.threshold)
    cells = agent_cells(obs)
    left = torch.full((len(cells),), cfg.max_steps - world.t)
    q = model.q_values(x, cells, left)
    reached = reaches_threshold(np.repeat(world.fnc[:, None], cfg.n_agents, axis=1)[acting],
                                cfg.threshold)
    chosen = select_actions(q, reached, model.config, epsilon=epsilon, rng=rng)
    actions = np.zeros((world.batch_size, cfg.n_agents), np.int64)
    actions[acting] = chosen
    return Decision(actions, acting, x, cells, chosen, left)


@torch.no_grad()
def rollout(model: DVIN, world: World, epsilon: float, gamma: float,
            rng: np.random.Generator, fnc_shaping: float = 0.0,
            oracle: bool = False, reward_maps: bool = False) -> Rollout:
    """Play every world of ``world`` to its end with Algorithm 1's training branch.

    ``returns`` use the env's rewards, plus ``fnc_shaping * (gamma FNC' - FNC)`` per step
    if given (``FNC' = 0`` on the agent's last step); ``episode_rewards`` are the env's
    rewards only. ``oracle``: also record
    the exhaustive method's ``Q*(s_t, .)`` of every step taken (one agent).
    ``reward_maps``: also record the env's true reward maps of the steps ahead (one agent).
    """
    cfg = world.config
    b, k = world.batch_size, cfg.n_agents
    table = None
    if oracle:
        from baselines.exhaustive import optimal_action_values

        table, t0 = optimal_action_values(world, gamma), world.t  # (B, H, 9, G, G)
    relays = None
    if reward_maps:
        from baselines.exhaustive import success_maps

        relays, t0 = success_maps(world), world.t  # (B, H, G, G)
    sample_world, sample_step = [], []
    targets: list[np.ndarray] = []
    steps: list[tuple[np.ndarray, torch.Tensor, torch.Tensor, np.ndarray, torch.Tensor]] = []
    rewards = np.zeros((cfg.max_steps, b, k))
    shaped = np.zeros((cfg.max_steps, b, k))
    t = 0
    while not world.done.all():
        d = explore(model, world, epsilon, rng)
        if table is not None:
            w, _ = np.nonzero(d.acting)
            r, c = d.cells[:, 0].numpy(), d.cells[:, 1].numpy()
            targets.append(table[w, world.t - t0, :, r, c])
        fnc_before = world.fnc.copy()
        step_rewards, _, _ = world.step(d.actions)
        rewards[t] = step_rewards
        # potential-based shaping, Phi = FNC; Phi = 0 once the agent's episode is over
        # (crash, success, step limit), so the shaped return differs from the env's by
        # -c Phi(s_0) only and the optimal policy stays the same (Ng et al. 1999)
        going_on = world.alive & ~world.done[:, None]  # (B, k)
        shaped[t] = step_rewards + d.acting * fnc_shaping * (
            gamma * world.fnc[:, None] * going_on - fnc_before[:, None])
        steps.append((d.acting, d.inputs, d.cells, d.chosen, d.steps_left))
        if relays is not None:
            sample_world.append(np.nonzero(d.acting)[0])
            sample_step.append(np.full(int(d.acting.sum()), world.t - 1 - t0))
        t += 1
    returns = episodic_returns(shaped[:t], gamma)  # (T, B, k), Eq. 12
    return Rollout(
        inputs=torch.cat([s[1] for s in steps]),
        cells=torch.cat([s[2] for s in steps]),
        actions=torch.as_tensor(np.concatenate([s[3] for s in steps])),
        returns=torch.as_tensor(np.concatenate([returns[i][s[0]] for i, s in
                                                enumerate(steps)]), dtype=torch.float32),
        episode_rewards=rewards[:t].sum(axis=0).reshape(-1),
        success=world.success.copy(),
        targets=None if table is None else torch.as_tensor(np.concatenate(targets)),
        steps_left=torch.cat([s[4] for s in steps]),
        reward_maps=None if relays is None else _reward_maps(
            cfg, relays, world.obstacles, np.concatenate(sample_world),
            np.concatenate(sample_step)),
    )


def _reward_maps(cfg: EnvConfig, relays: np.ndarray, obstacles: np.ndarray,
                 worlds: np.ndarray, steps: np.ndarray
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The env's reward and continuation of arriving at each cell after each step ahead
    (success ends, a crash ends, else the step reward) for samples at ``(worlds, steps)``."""
    b, horizon, g, _ = relays.shape
    ahead = steps[:, None] + np.arange(horizon)[None]  # (N, H) index into relays
    valid = ahead < horizon
    relay = relays[worlds[:, None], np.minimum(ahead, horizon - 1)]  # (N, H, G, G)
    blocked = obstacles[worlds][:, None]
    reward = np.where(blocked, cfg.reward_crash,
                      np.where(relay, cfg.reward_success, cfg.reward_step))
    cont = ~blocked & ~relay
    return (torch.as_tensor(reward, dtype=torch.float32),
            torch.as_tensor(cont, dtype=torch.float32), torch.as_tensor(valid))


# --- 2. returns ------------------------------------------------------------------------
def episodic_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """Eq. 12, ``R_t = r_t + gamma R_{t+1}`` backwards from ``R_{T+1} = 0``, along axis 0.

    Steps after an agent's episode ended hold reward 0, so they add nothing to earlier
    returns (an episode ends at success, crash or the step limit; no bootstrapping).
    """
    returns = np.zeros_like(rewards, dtype=np.float64)
    future = np.zeros(rewards.shape[1:])
    for t in range(len(rewards) - 1, -1, -1):
        future = rewards[t] + gamma * future
        returns[t] = future
    return returns


# --- 3. loss ---------------------------------------------------------------------------
def q_learning_loss(model: DVIN, batch: Rollout, n_episodes: int, chunk: int = 64,
                    imitation_tau: float | None = None) -> float:
    """Eqs. 10-11 averaged over episodes; backpropagates chunk by chunk, returns the loss.

    ``L = (1 / n_episodes) sum_episodes sum_t (R_t - Q(s_t, a_t; theta))^2`` with
    ``Q(s_t, a_t)`` the value map V at the cell action ``a_t`` leads to.
    With oracle targets (``batch.targets``) the squared error is summed over all 9 actions
    of every step instead: ``sum_t sum_a (Q*(s_t, a) - Q(s_t, a))^2``; with
    ``imitation_tau``, the cross-entropy of ``targets="imitation"`` instead.
    """
    total = 0.0
    for i in range(0, len(batch.actions), chunk):
        sl = slice(i, i + chunk)
        if batch.reward_maps is not None:
            loss = _reward_map_loss(model, batch, sl) / n_episodes
            loss.backward()
            total += loss.item()
            continue
        left = None if batch.steps_left is None else batch.steps_left[sl]
        q = model.q_values(batch.inputs[sl], batch.cells[sl], left)
        if batch.targets is not None and imitation_tau is not None:
            loss = _imitation_loss(q, batch.targets[sl], imitation_tau) / n_episodes
        elif batch.targets is not None:
            loss = ((batch.targets[sl] - q) ** 2).sum() / n_episodes
        else:
            q_taken = q.gather(1, batch.actions[sl, None])[:, 0]  # Eq. 11
            loss = ((batch.returns[sl] - q_taken) ** 2).sum() / n_episodes  # Eq. 10
        loss.backward()
        total += loss.item()
    return total


def _imitation_loss(q: torch.Tensor, q_star: torch.Tensor, tau: float) -> torch.Tensor:
    """``-sum_s sum_a p*(a | s) log softmax(Q(s, .) / tau)_a``, ``p*`` uniform over the
    oracle's optimal actions, over the steps where some action is not optimal."""
    best = q_star >= q_star.max(dim=1, keepdim=True).values - 1e-6
    informative = ~best.all(dim=1)
    target = best.float() / best.sum(dim=1, keepdim=True)
    nll = -(target * torch.log_softmax(q / tau, dim=1)).sum(dim=1)
    return nll[informative].sum()


def _reward_map_loss(model: DVIN, batch: Rollout, sl: slice) -> torch.Tensor:
    """``sum_j mean_cells (R_j - R*_j)^2 + (C_j - C*_j)^2`` over the steps ahead of each
    sample (``targets="rewards"``)."""
    assert batch.reward_maps is not None  # recorded for targets="rewards"
    reward, cont, valid = (t[sl] for t in batch.reward_maps)
    horizon = min(model.config.vi_iterations, reward.shape[1])
    pred_r, pred_c = model.step_maps(batch.inputs[sl], horizon)
    err = (pred_r - reward[:, :horizon]) ** 2 + (pred_c - cont[:, :horizon]) ** 2
    return (err.mean(dim=(2, 3)) * valid[:, :horizon]).sum()


# --- evaluation ------------------------------------------------------------------------
@dataclass(frozen=True)
class Evaluation:
    success_rate: float
    mean_reward: float
    """An agent's episode reward, averaged over episodes and agents (as training's
    ``mean_reward`` in log.csv)."""
    mean_steps: float
    outcomes: dict[str, int]
    successes: np.ndarray = field(repr=False, compare=False)
    """bool per episode, in the order of the seeds (for paired comparisons)."""


def episode_seeds(seeds: Sequence[int] | np.ndarray, what: str) -> list[int]:
    """``seeds`` as a non-empty list of episode seeds (non-negative ints, not 1.7, "3"
    or True), else a ``ValueError`` naming ``what`` and the first bad one."""
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__len__"):
        raise ValueError(f"{what} must be a sequence of ints, got {seeds!r}")
    if len(seeds) == 0:
        raise ValueError(f"{what} must name at least one episode, got none")
    return [check_seed(s, what[:-1] if what.endswith("s") else what) for s in seeds]


def evaluate(policy: DVINPolicy, config: EnvConfig, seeds: list[int] | range,
             batch_worlds: int = 100) -> Evaluation:
    """The run-time policy (Algorithm 1 lines 8-9) on the episodes of ``seeds``."""
    seeds = episode_seeds(seeds, "evaluate seeds")
    batch_worlds = as_int("evaluate batch_worlds", batch_worlds, minimum=1)
    success, rewards, steps = [], [], []
    outcomes: dict[str, int] = {}
    for i in range(0, len(seeds), batch_worlds):
        world = World.from_seeds(config, seeds[i:i + batch_worlds])
        total = np.zeros(world.batch_size)
        while not world.done.all():
            r, _, _ = world.step(policy.act_world(world))
            total += r.mean(axis=1)  # per agent, as training's mean_reward
        success.append(world.success)
        rewards.append(total)
        steps.append(world.end_step.copy())
        for name in world.outcome():
            outcomes[name] = outcomes.get(name, 0) + 1
    successes = np.concatenate(success)
    return Evaluation(float(successes.mean()), float(np.concatenate(rewards).mean()),
                      float(np.concatenate(steps).mean()), outcomes, successes)


# --- the relay forecast (DVINConfig.relay_forecast) -------------------------------------
#: How the agent moves while the relay forecast's samples are drawn.
AGENT_MOVES = ("stay", "policy")


def relay_forecast_data(config: DVINConfig, seeds: Sequence[int] | np.ndarray, steps: int,
                        rng: np.random.Generator, env: dict[str, Any] | None = None,
                        mover: DVINPolicy | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Samples for the relay forecast from training-split episodes ``seeds``: at
    ``steps`` random steps t of each, the model input (float16) ``(N, C, G, G)``, the
    replay's true relay maps after steps ``t+1..t+K`` (bool ``(N, K, G, G)``,
    ``baselines.exhaustive.success_maps``) and their valid mask ``(N, K)`` (steps
    before the episode's end). The maps do not depend on the agent: it stays, or moves
    by ``mover``'s run-time decisions (so the history channels show its trail as they
    do at run time), and the episode runs to its last step (``continuous``). Inputs
    are stored as float16 (the FNC gaps rounded to about 3 digits)."""
    from baselines.exhaustive import success_maps

    if mover is not None and mover.config.env_settings() != config.env_settings():
        raise ValueError(f"the mover reads other observation channels "
                         f"({mover.config.env_settings()}) than the samples "
                         f"({config.env_settings()})")
    cfg = EnvConfig.from_kwargs(**{**(env or {}), "split": "train", "continuous": True,
                                   "n_agents": 1, **config.env_settings()})
    k, g = config.vi_iterations, cfg.grid_size
    if not 1 <= steps <= cfg.max_steps:
        raise ValueError(f"steps must be in 1..{cfg.max_steps} (the episode's steps), "
                         f"got {steps}")
    # every world gives exactly `steps` samples: filled in place, no copy at the end
    total = len(seeds) * steps
    inputs = torch.empty((total, config.in_channels, g, g), dtype=torch.float16)
    targets = torch.zeros((total, k, g, g), dtype=torch.bool)
    valid = torch.zeros((total, k), dtype=torch.bool)
    filled = 0
    for first in range(0, len(seeds), 100):
        world = World.from_seeds(cfg, list(seeds[first:first + 100]))
        relays = success_maps(world)  # (B, T, G, G): after steps 1..T
        picks = np.stack([rng.choice(cfg.max_steps, steps, replace=False)
                          for _ in range(world.batch_size)])
        while not world.done.all():
            t = world.t
            rows = np.flatnonzero((picks == t).any(axis=1))
            obs = observe_for(world, config)[:, 0] if rows.size or mover is not None else None
            if rows.size:
                assert obs is not None
                end = filled + rows.size
                inputs[filled:end] = model_input(obs[rows], config, cfg.threshold).half()
                n = min(k, cfg.max_steps - t)
                targets[filled:end, :n] = torch.as_tensor(relays[rows, t:t + n])
                valid[filled:end, :n] = True
                filled = end
            actions = np.zeros(world.batch_size, np.int64)
            if mover is not None:
                assert obs is not None
                actions = mover.decide(obs, world.fnc, cfg.threshold, world.action_mask()[:, 0],
                                       np.full(world.batch_size, cfg.max_steps - t))
            world.step(actions[:, None])
    assert filled == total
    return inputs, targets, valid


def relay_forecast_loss(model: DVIN, x: torch.Tensor, target: torch.Tensor,
                        valid: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the relay forecast, mean over the cells and valid steps."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits(
        model.relay_logits(x), target.float(), reduction="none").mean(dim=(2, 3))
    return (bce * valid).sum() / valid.sum().clamp(min=1)


def train_relay_forecast(model: DVIN, seeds: Sequence[int] | np.ndarray, *, steps: int = 5,
                         epochs: int = 12, batch: int = 64, lr: float = 1e-3, seed: int = 0,
                         env: dict[str, Any] | None = None, agent_moves: str = "stay",
                         progress: bool = True, echo: bool | None = None,
                         checkpoint: str | Path | None = None, resume: bool = False,
                         note: dict[str, Any] | None = None) -> list[float]:
    """Fit ``model``'s relay forecast (only its weights) by Adam on
    :func:`relay_forecast_data` of training episodes ``seeds`` (``env``: other
    :class:`EnvConfig` settings; default scenario); the training loss of every epoch.
    ``agent_moves``: ``"stay"``, or ``"policy"``: the agent moves by the model's own
    run-time decisions as it is before training. Every random draw comes from ``seed``.
    The samples stay in memory: 53 kB per sample at the default grid (4.5 GiB for the
    CLI's 18000 episodes x 5 steps), written in place (no second copy at the end).
    ``progress``: a progress bar; ``echo``: a line per epoch (default: as ``progress``).

    ``checkpoint``: a file written atomically after every epoch (the model, Adam's state,
    torch's generator, the losses so far and these settings), which a fresh run refuses to
    overwrite; ``resume=True`` goes on from it bit for bit (same ``model`` as built for the
    first run, same settings and torch threads; ``epochs`` may grow). A bad or foreign
    checkpoint is refused before the samples are drawn, and changes nothing. ``note``:
    JSON-able values kept in every checkpoint as ``note`` (the CLI's command line)."""
    from tqdm import tqdm

    if model.forecaster is None:
        raise ValueError("the model has no relay forecast: set DVINConfig.relay_forecast > 0")
    if not (is_finite_real(lr) and lr > 0):
        raise ValueError(f"invalid lr={lr!r}: must be a finite number > 0")
    if agent_moves not in AGENT_MOVES:
        raise ValueError(f"agent_moves must be one of {AGENT_MOVES}, got {agent_moves!r}")
    seeds = episode_seeds(seeds, "train_relay_forecast seeds")
    for name, value in (("steps", steps), ("epochs", epochs), ("batch", batch)):
        as_int(f"train_relay_forecast {name}", value, minimum=1)
    if check_seed(seed, "train_relay_forecast seed") > MAX_TORCH_SEED:
        raise ValueError(f"train_relay_forecast seed must be <= {MAX_TORCH_SEED} "
                         f"(torch.manual_seed), got {seed!r}")
    if not isinstance(resume, bool):
        raise ValueError(f"train_relay_forecast resume must be True or False, got {resume!r}")
    settings = json.loads(strict_json({
        "seeds": {"count": len(seeds), "sha256": hashlib.sha256(
            json.dumps(seeds).encode()).hexdigest()},
        "steps": steps, "batch": batch, "lr": lr, "seed": seed, "env": env or {},
        "agent_moves": agent_moves, "torch_threads": torch.get_num_threads()}))
    optimizer = torch.optim.Adam(model.forecaster.parameters(), lr=lr)
    saved = None
    if checkpoint is not None:
        checkpoint = Path(checkpoint)
        if resume:
            saved = _read_forecast_checkpoint(checkpoint, model, optimizer, settings, epochs,
                                              updates=math.ceil(len(seeds) * steps / batch))
        elif checkpoint.exists():
            raise ValueError(f"{checkpoint} holds an unfinished relay-forecast run: resume it "
                             "(--resume), or delete it to start again")
        writable_path(checkpoint)
    elif resume:
        raise ValueError("train_relay_forecast resume=True needs the checkpoint to resume")
    losses: list[float] = []
    if saved is not None and len(saved["losses"]) == epochs:  # all done: no samples needed
        model.load_state_dict(saved["model"])
        model.eval()
        return saved["losses"]
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    mover = DVINPolicy(model=model, threads=None) if agent_moves == "policy" else None
    x, target, valid = relay_forecast_data(model.config, seeds, steps, rng, env, mover)
    if saved is not None:  # after the samples: they are drawn with the initial model
        model.load_state_dict(saved["model"])  # each of the three tried on a copy before
        optimizer.load_state_dict(saved["optimizer"])
        torch.set_rng_state(saved["rng"])
        losses = saved["losses"]
    for epoch in tqdm(range(len(losses), epochs), desc="relay forecast",
                      disable=not progress, initial=len(losses), total=epochs):
        order = torch.randperm(len(x))
        total = 0.0
        for i in range(0, len(x), batch):
            rows = order[i:i + batch]
            loss = relay_forecast_loss(model, x[rows].float(), target[rows], valid[rows])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(rows)
        losses.append(total / len(x))
        if checkpoint is not None:  # refuses a diverged state, keeping the last good file
            tensors, groups = optimizer_tensors(optimizer)
            save_checkpoint(checkpoint, model, {**tensors, "rng.torch": torch.get_rng_state()},
                            {"forecast_run": settings, "losses": losses, "epochs": epochs,
                             "param_groups": groups, "note": note or {}})
        if progress if echo is None else echo:
            tqdm.write(f"epoch {epoch + 1}: loss {losses[-1]:.5f}")
    model.eval()
    return losses


def forecast_env(env: dict[str, Any], config: DVINConfig) -> dict[str, Any]:
    """``env`` as the scenario of :func:`train_relay_forecast`'s episodes, checked: not the
    settings the samples fix themselves (training split, continuous, one agent, the
    model's channels), and a valid :class:`EnvConfig` with them; a ``ValueError`` names
    the first bad one."""
    owned = sorted(set(env) & ({"split", "continuous", "n_agents"} | set(config.env_settings())))
    if owned:
        raise ValueError(f"--env {owned[0]}: set by the forecast's samples (training split, "
                         "continuous episodes, one agent) and the model's channels "
                         "(--history, --lookahead), not by --env")
    EnvConfig.from_kwargs(**{**env, "split": "train", "continuous": True, "n_agents": 1,
                             **config.env_settings()})
    return env


def forecast_checkpoint_path(weights: str | Path) -> Path:
    """The checkpoint ``uanet-swarm train-forecast --out WEIGHTS`` writes after every epoch
    and deletes once ``WEIGHTS`` is written: ``NAME.checkpoint.safetensors`` beside it."""
    weights = Path(weights)
    return weights.with_name(f"{weights.stem}.checkpoint.safetensors")


def nothing_to_resume(checkpoint: Path) -> FileNotFoundError:
    """The error of a relay-forecast resume whose ``checkpoint`` is not there."""
    return FileNotFoundError(f"nothing to resume: no {checkpoint} (it is kept beside --out "
                             "while a run trains, and deleted once its weights are "
                             "written: resume with the interrupted run's --out)")


def _read_forecast_checkpoint(path: Path, model: DVIN, optimizer: torch.optim.Optimizer,
                              settings: dict[str, Any], epochs: int, updates: int
                              ) -> dict[str, Any]:
    """The state a relay-forecast run left in ``path`` (model and Adam state, torch's
    generator, losses), checked against this run: the same model config and ``settings``,
    no more epochs done than ``epochs``, ``optimizer``'s own settings and every
    parameter's Adam state after ``updates`` steps per epoch done; the state is loaded
    into copies of the model, the optimizer and torch's generator, so loading it later
    cannot fail. Nothing here changes; a bad file raises :class:`CheckpointError` (a
    mismatch ``ValueError``) naming it."""
    if not path.exists():
        raise nothing_to_resume(path)
    tensors, metadata = read_checkpoint(path)
    run, losses, groups, stored_model = _json_fields(
        path, metadata, ("forecast_run", "losses", "param_groups", "dvin_config"),
        "not a relay-forecast checkpoint")
    if not (isinstance(losses, list) and losses and all(is_finite_real(v) for v in losses)):
        raise CheckpointError(f"{path}: bad losses {short_repr(losses)} (expected a list of "
                              "finite numbers, one per epoch done)")
    own = json.loads(json.dumps(asdict(model.config)))
    if stored_model != own:
        differ = _differences(stored_model, own, own) if isinstance(stored_model, dict) else []
        raise ValueError(f"{path} trained another model: resume with the same model settings"
                         f" ({', '.join(differ) or short_repr(stored_model)})")
    if not isinstance(run, dict):
        raise CheckpointError(f"{path}: bad forecast_run {short_repr(run)}")
    differ = _differences(run, settings, settings)
    if differ:
        raise ValueError(f"{path} was written with other settings; resume with the same ones "
                         f"(only the epochs may change): {', '.join(differ)}")
    if len(losses) > epochs:
        raise ValueError(f"{path} has done {len(losses)} epochs; resume with --epochs >= "
                         f"{len(losses)}, got {epochs}")
    found, state, extra = _split_tensors(path, tensors, extra=("rng.torch",))
    check_model_tensors(path, model, found)
    own = json.loads(json.dumps(optimizer.state_dict()["param_groups"]))
    if groups != own:
        if isinstance(groups, list) and len(groups) == len(own) and all(
                isinstance(g, dict) for g in groups):
            differ = [d for g, o in zip(groups, own)
                      for d in _differences(g, o, sorted(set(g) | set(o)))]
        else:
            differ = [f"param_groups={short_repr(groups)}"]
        raise CheckpointError(f"{path}: Adam's settings are not this run's: "
                              f"{', '.join(differ)}")
    _check_optimizer_state(path, optimizer, groups, state)
    steps = updates * len(losses)
    for index in range(len(own[0]["params"])):  # every parameter, all of Adam's slots
        slots = state.get(index, {})
        if set(slots) != {"step", "exp_avg", "exp_avg_sq"} or float(slots["step"]) != steps:
            raise CheckpointError(f"{path}: parameter {index} has Adam state "
                                  f"{sorted(slots)} at step "
                                  f"{float(slots['step']) if 'step' in slots else None}, "
                                  f"expected step, exp_avg and exp_avg_sq after {steps} "
                                  f"updates ({len(losses)} epochs of {updates})")
    rng = extra.get("rng.torch")
    now = torch.get_rng_state()
    if rng is None or rng.dtype != now.dtype or rng.shape != now.shape:
        raise CheckpointError(f"{path}: no torch generator state of torch's own shape "
                              f"{tuple(now.shape)} and dtype {now.dtype} (rng.torch)")
    try:  # each tried on a copy: the real ones are loaded only after the samples
        torch.Generator().set_state(rng)
        scratch = [p.detach().clone() for g in optimizer.param_groups for p in g["params"]]
        torch.optim.Adam(scratch).load_state_dict({"state": state, "param_groups": groups})
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: its state does not load: {err}") from err
    return {"model": found, "optimizer": {"state": state, "param_groups": groups},
            "rng": rng, "losses": [float(v) for v in losses]}


# --- checkpoints -----------------------------------------------------------------------
def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor],
                                                                  list[dict]]:
    state = optimizer.state_dict()
    tensors = {f"optim.{idx}.{name}": torch.as_tensor(value)
               for idx, slots in state["state"].items() for name, value in slots.items()}
    return tensors, state["param_groups"]


def save_training_checkpoint(path: Path, model: DVIN, optimizer: torch.optim.Optimizer,
                             config: TrainConfig, epoch: int, extra: dict | None = None) -> None:
    tensors, groups = optimizer_tensors(optimizer)
    save_checkpoint(path, model, tensors, {"train_config": config.to_dict(), "epoch": epoch,
                                           "param_groups": groups, **(extra or {})})


def load_training_checkpoint(path: Path, model: DVIN,
                             optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore model and Adam state in place from ``path``; returns its ``epoch``,
    ``train_config``, the ``platform`` that wrote it (None if it has no record), the
    ``earlier_platforms`` the run was on before (a list) and the run's ``commands`` (None
    if it has no readable record: :func:`recorded_commands`).

    Everything is checked first (the file, the epoch: an int >= 0, the model's tensors,
    the optimizer's groups and each state tensor's name, shape, dtype and finiteness);
    a bad file raises :class:`CheckpointError` naming it and changes nothing."""
    tensors, metadata = read_checkpoint(path)
    groups, epoch, train_config = _json_fields(
        path, metadata, ("param_groups", "epoch", "train_config"),
        "a DVIN weights file, not a training checkpoint")
    epoch = _valid_epoch(path, epoch)
    model_state, state, _ = _split_tensors(path, tensors)
    check_model_tensors(path, model, model_state)
    _check_optimizer_state(path, optimizer, groups, state)
    try:  # the optimizer checks its groups before it changes anything
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (RuntimeError, ValueError, KeyError) as err:
        raise CheckpointError(f"{path} does not fit this optimizer: {err}") from err
    model.load_state_dict(model_state)
    hosts = {}
    for key in ("platform", "earlier_platforms"):  # absent before 2026-12-17; never used
        try:  # but to tell hosts apart, so a bad record is no record
            hosts[key] = json.loads(metadata.get(key, "null"))
        except ValueError:
            hosts[key] = None
    earlier = hosts["earlier_platforms"]
    return {"epoch": epoch, "train_config": train_config,
            "platform": hosts["platform"] if isinstance(hosts["platform"], dict) else None,
            "earlier_platforms": [h for h in earlier if isinstance(h, dict)]
            if isinstance(earlier, list) else [], "commands": recorded_commands(metadata)}


def recorded_commands(metadata: dict[str, str], key: str = "commands"
                      ) -> dict[str, Any] | None:
    """A checkpoint's record of the command lines of its run, ``metadata[key]``:
    ``{"command": first, "resumed": [each resume's, ...]}`` (no ``resumed`` before a
    resume; ``first`` empty for a run started from Python), or None where it has none
    (``train``'s files before 2026-12-22) or it cannot be read."""
    try:
        record = json.loads(metadata.get(key, "null"))
    except ValueError:
        return None
    if not (isinstance(record, dict) and isinstance(record.get("command"), str)):
        return None
    resumed = record.get("resumed", [])
    if not (isinstance(resumed, list) and all(isinstance(c, str) for c in resumed)):
        return None
    return {"command": record["command"], **({"resumed": resumed} if resumed else {})}


def resumed_commands(recorded: dict[str, Any] | None, command: str) -> dict[str, Any]:
    """The record of a run resumed by ``command``: its first command line (or a word
    that it is unknown) and ``command`` added to its ``resumed`` list."""
    first = recorded or {"command": "unknown: the checkpoint does not record it"}
    return {"command": first["command"], "resumed": [*first.get("resumed", []), command]}


def _differences(saved: dict[str, Any], now: dict[str, Any], keys: Iterable[str]
                 ) -> list[str]:
    """``key=saved (now value)`` for each of ``keys`` whose value in ``saved`` (what a
    checkpoint recorded) is not the one in ``now``: the words of a mismatch error."""
    return [f"{k}={saved.get(k)!r} (now {now.get(k)!r})" for k in keys
            if saved.get(k) != now.get(k)]


def _json_fields(path: Path, metadata: dict[str, str], keys: Sequence[str],
                 what: str) -> list[Any]:
    """The JSON values of ``keys`` in a checkpoint's metadata, or :class:`CheckpointError`
    saying ``path`` is ``what`` (``"not a relay-forecast checkpoint"``) and which is
    missing."""
    try:
        return [json.loads(metadata[key]) for key in keys]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path} is {what} (missing {err})") from err


def _split_tensors(path: Path, tensors: dict[str, torch.Tensor], extra: Sequence[str] = ()
                   ) -> tuple[dict[str, torch.Tensor], dict[int, dict[str, torch.Tensor]],
                              dict[str, torch.Tensor]]:
    """A training checkpoint's tensors as the model's state, the optimizer's per-parameter
    state (``optim.<index>.<name>``) and the ``extra`` ones; any other name raises
    :class:`CheckpointError` naming it."""
    model_state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    state: dict[int, dict[str, torch.Tensor]] = {}
    others = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            idx, _, name = key[len("optim."):].partition(".")
            if not (idx.isdigit() and idx.isascii() and name):
                raise CheckpointError(f"{path}: bad optimizer tensor name {key!r} (expected "
                                      "optim.<parameter index>.<state name>)")
            state.setdefault(int(idx), {})[name] = value
        elif key in extra:
            others[key] = value
        elif not key.startswith("model."):
            raise CheckpointError(f"{path}: unexpected tensor {key!r} in a training checkpoint")
    return model_state, state, others


def _check_optimizer_state(path: Path, optimizer: torch.optim.Optimizer, groups: Any,
                           state: dict[int, dict[str, torch.Tensor]]) -> None:
    """Raise :class:`CheckpointError` unless ``groups`` and ``state`` (a saved optimizer's
    ``state_dict``) fit ``optimizer``: the same groups of parameters, finite settings,
    and per parameter (if it has state) a whole, finite ``step`` >= 0 and, for the other
    slots, finite tensors of the parameter's shape and dtype (for Adam: exactly its
    ``exp_avg``, ``exp_avg_sq`` and, with ``amsgrad``, ``max_exp_avg_sq``)."""
    def unfit(why: str) -> CheckpointError:
        return CheckpointError(f"{path} does not fit this optimizer: {why}")

    current = optimizer.param_groups
    if not (isinstance(groups, list) and len(groups) == len(current) and all(
            isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups)):
        raise unfit(f"param_groups must be {len(current)} group(s) with a params list")
    params: dict[int, tuple[torch.Tensor, dict[str, Any]]] = {}
    for saved, group in zip(groups, current):
        if len(saved["params"]) != len(group["params"]):
            raise unfit(f"a parameter group of {len(saved['params'])} parameters, the "
                        f"optimizer's has {len(group['params'])}")
        for key, value in saved.items():
            if key != "params" and not _same_kind(value, group.get(key)):
                raise unfit(f"param_groups setting {key}={value!r} (the optimizer's: "
                            f"{group.get(key)!r})")
        for i, param in zip(saved["params"], group["params"]):
            if isinstance(i, bool) or not isinstance(i, int) or i in params:
                raise unfit(f"bad or repeated parameter index {i!r} in param_groups")
            params[i] = (param, saved)
    for i in sorted(state):
        slots, where = state[i], f"optimizer state of parameter {i}"
        if i not in params:
            raise unfit(f"{where}: no such parameter in param_groups")
        param, group = params[i]
        if isinstance(optimizer, torch.optim.Adam):
            names = {"step", "exp_avg", "exp_avg_sq"} | (
                {"max_exp_avg_sq"} if group.get("amsgrad") else set())
            if set(slots) != names:
                raise unfit(f"{where} has {sorted(slots)}, expected {sorted(names)}")
        for name, value in slots.items():
            if name == "step":
                if (value.shape != () or value.dtype not in (torch.float32, torch.float64)
                        or not (math.isfinite(value.item()) and value.item() >= 0
                                and value.item() == int(value.item()))):
                    raise CheckpointError(f"{path}: {where}: step {value!r} is not a whole "
                                          "number >= 0 (a float scalar)")
            elif value.shape != param.shape or value.dtype != param.dtype:
                raise CheckpointError(f"{path}: {where}: {name} has shape "
                                      f"{tuple(value.shape)} and dtype {value.dtype}, "
                                      f"expected {tuple(param.shape)} and {param.dtype}")
            elif not torch.isfinite(value).all():
                raise CheckpointError(f"{path}: {where}: {name} has non-finite values")


def _same_kind(saved: Any, current: Any) -> bool:
    """A saved optimizer setting is of the current one's kind: a bool for a bool, a finite
    real number for a number, a list of as many for a list; else a plain finite value."""
    if isinstance(current, bool):
        return isinstance(saved, bool)
    if is_finite_real(current) or isinstance(current, float):
        return is_finite_real(saved)
    if isinstance(current, (list, tuple)):
        return isinstance(saved, list) and len(saved) == len(current) and all(
            _same_kind(a, b) for a, b in zip(saved, current))
    return saved is None or isinstance(saved, (bool, str)) or is_finite_real(saved)


# --- the run ---------------------------------------------------------------------------
def check_run_folder(out_dir: str | Path, config: TrainConfig, resume: bool) -> None:
    """Raise before any work (and before the folder is made) if ``train`` could not start
    in ``out_dir``: nothing to resume, a resume with other settings or a damaged log, or a
    run that a fresh start would overwrite (its checkpoint, best weights or log rows)."""
    if not isinstance(config, TrainConfig):
        raise ValueError(f"train config must be a TrainConfig, got {config!r} "
                         f"({type(config).__name__}); TrainConfig.from_dict reads a dict")
    if not isinstance(resume, bool):
        raise ValueError(f"train resume must be True or False, got {resume!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"run folder {str(out)!r} is a file")
    ckpt = out / "checkpoint.safetensors"
    if resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"nothing to resume: no {ckpt}")
        metadata = _check_resumable(ckpt, config)
        _check_log_matches(out / "log.csv", ckpt, metadata)
    elif ckpt.exists() or (out / "best.safetensors").exists() or _read_log_named(
            out / "log.csv"):
        raise ValueError(f"{out} already holds a run (checkpoint, best weights or log); "
                         "resume it (--resume), choose another --out, or delete it first")


def completed_epochs(out_dir: str | Path) -> int:
    """Epochs the run in ``out_dir`` has finished, as its checkpoint says (0 without one;
    the log can hold one row more, written just before a checkpoint that never was)."""
    ckpt = Path(out_dir) / "checkpoint.safetensors"
    if not ckpt.exists():
        return 0
    return _checkpoint_epoch(ckpt, read_checkpoint(ckpt)[1]) + 1


def _checkpoint_epoch(ckpt: Path, metadata: dict[str, str]) -> int:
    epoch, = _json_fields(ckpt, metadata, ("epoch",), "not a training checkpoint")
    return _valid_epoch(ckpt, epoch)


def _valid_epoch(ckpt: Path, epoch: Any) -> int:
    """A training checkpoint's stored ``epoch``: an int >= 0, or :class:`CheckpointError`."""
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        raise CheckpointError(f"{ckpt}: bad training checkpoint epoch {epoch!r} (expected "
                              "an int >= 0)")
    return epoch


def _check_log_matches(log: Path, ckpt: Path, metadata: dict[str, str]) -> None:
    """A resume reads the best held-out success so far from ``log``: it must hold a row
    for every epoch up to the checkpoint's (every column a number), the last of them the
    row the checkpoint stored, or a ``ValueError`` names the file."""
    epoch = _checkpoint_epoch(ckpt, metadata)
    if not log.exists():
        raise FileNotFoundError(f"no training log at {log}: a resume needs the run's log.csv "
                                f"(its {epoch + 1} rows up to the checkpoint's epoch)")
    rows = read_log(log)  # every column, every value a number, or it names both
    if len(rows) < epoch + 1:
        raise ValueError(f"{log} has {len(rows)} row(s), the checkpoint {ckpt} is of epoch "
                         f"{epoch + 1}: the log is not this run's (or was cut)")
    try:
        stored = json.loads(metadata["log"])
    except (KeyError, TypeError, ValueError):
        return  # a checkpoint without its log row: nothing to compare with
    row = rows[epoch]
    if not isinstance(stored, dict) or any(
            not _same_number(row.get(k), stored.get(k)) for k in CSV_FIELDS if k != "seconds"):
        raise ValueError(f"{log}: row {epoch + 1} is not the one the checkpoint {ckpt} "
                         "stored for its epoch: the log is not this run's (or was edited)")


def _same_number(logged: Any, stored: Any) -> bool:
    """A log.csv value (a float, NaN for "none") is the checkpoint's JSON one (None for
    NaN)."""
    if logged is None:
        return False
    if stored is None or isinstance(stored, float) and math.isnan(stored):
        return math.isnan(logged)
    return is_finite_real(stored) and logged == stored


def _check_resumable(ckpt: Path, config: TrainConfig) -> dict[str, str]:
    """Raise ``ValueError`` naming every setting (``--epochs`` aside) in which ``config``
    differs from the run that wrote ``ckpt``, before anything is loaded; return the
    checkpoint's metadata."""
    _, metadata = read_checkpoint(ckpt)
    try:
        saved = TrainConfig.from_dict(json.loads(metadata["train_config"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{ckpt} is not a training checkpoint ({err})") from err

    def flat(c: TrainConfig) -> dict[str, Any]:  # as JSON holds it: tuples are lists
        d = json.loads(json.dumps(c.to_dict()))
        return {**{k: v for k, v in d.items() if k not in ("dvin", "epochs")},
                **{f"dvin.{k}": v for k, v in d["dvin"].items()}}

    old, new = flat(saved), flat(config)
    differ = _differences(old, new, old)
    if differ:
        raise ValueError(f"{ckpt} was written with other settings; resume with the same ones "
                         f"(only the epochs may change): {', '.join(differ)}")
    return metadata


def _episode_seeds(config: TrainConfig, epoch: int, batch: int, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    if config.train_episodes:
        return rng.integers(0, config.train_episodes, n)
    start = (epoch * math.ceil(config.episodes_per_epoch / config.batch_worlds) + batch) * \
        config.batch_worlds
    return np.arange(start, start + n)


def train(config: TrainConfig, out_dir: str | Path, *, resume: bool = False,
          progress: bool = True, echo: bool | None = None, command: str = "") -> DVIN:
    """Train (or resume) a run in ``out_dir``: ``checkpoint.safetensors``, ``best.safetensors``
    (best held-out success so far), ``log.csv``. Returns the final model.

    ``progress`` shows a progress bar; ``echo`` prints each epoch's log row (default: as
    ``progress``; the CLI's ``--no-progress`` keeps the rows for logs of batch jobs).
    ``command``: the command line that started the run, kept in its checkpoints under
    ``commands`` (a resume's is added to its ``resumed`` list) for :func:`export_weights`;
    empty for a run from Python (whose resumes from Python add nothing)."""
    from tqdm import tqdm

    check_run_folder(out_dir, config, resume)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # e.g. a file where a parent folder should be, or no permission
        raise OSError(f"cannot make the run folder {str(out)!r}: "
                      f"{err.strerror or err}") from err
    ckpt, best_path, log_path = out / "checkpoint.safetensors", out / "best.safetensors", \
        out / "log.csv"
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    model = DVIN(config.dvin)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    start_epoch, best, earlier = 0, -1.0, []
    commands: dict[str, Any] | None = {"command": command}  # "": started from Python
    if resume:
        meta = load_training_checkpoint(ckpt, model, optimizer)
        earlier = _hosts_before(ckpt, meta["platform"], meta["earlier_platforms"])
        commands = resumed_commands(meta["commands"], command) if command else \
            meta["commands"]  # a resume from Python adds nothing
        start_epoch = meta["epoch"] + 1
        rows = _read_log(log_path)[:start_epoch]
        best = max((float(r["eval_success_rate"]) for r in rows), default=-1.0)
        _write_log(log_path, rows)
    else:
        _write_log(log_path, [])

    env_train, env_eval = config.env_config("train"), config.env_config("test")
    eval_seeds = range(EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + config.eval_episodes)
    n_batches = math.ceil(config.episodes_per_epoch / config.batch_worlds)
    for epoch in range(start_epoch, config.epochs):
        started = time.perf_counter()
        rng = np.random.default_rng([config.seed, epoch])
        losses, rewards, successes, done = [], [], [], 0
        bar = tqdm(range(n_batches), desc=f"epoch {epoch + 1}/{config.epochs}",
                   disable=not progress, leave=False)
        for batch in bar:
            n = min(config.batch_worlds, config.episodes_per_epoch - done)
            world = World.from_seeds(env_train, _episode_seeds(config, epoch, batch, n, rng))
            model.eval()
            data = rollout(model, world, config.epsilon, config.gamma, rng,
                           config.fnc_shaping,
                           oracle=config.targets in ("oracle", "imitation"),
                           reward_maps=config.targets == "rewards")  # 1.
            model.train()
            optimizer.zero_grad()
            loss = q_learning_loss(model, data, n_episodes=n * config.n_agents,  # 2.-3.
                                   imitation_tau=config.imitation_tau
                                   if config.targets == "imitation" else None)
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.max_grad_norm)
            optimizer.step()  # 4.
            done += n
            losses.append(loss)
            rewards.append(data.episode_rewards.mean())
            successes.append(data.success.mean())
            bar.set_postfix(loss=f"{loss:.3f}", reward=f"{rewards[-1]:.3f}",
                            success=f"{successes[-1]:.2f}")
        bad = nonfinite_tensor({**{f"model.{k}": v for k, v in model.state_dict().items()},
                                **optimizer_tensors(optimizer)[0]})
        if bad is not None:  # no log row, no checkpoint: the last good epoch stays the last
            raise ValueError(f"training diverged in epoch {epoch + 1}: tensor {bad} has "
                             f"non-finite values; {ckpt} (the last good checkpoint, if "
                             "any) is kept")
        model.eval()
        ev = None
        if config.eval_episodes:
            ev = evaluate(DVINPolicy(model=model, threads=None), env_eval, eval_seeds)
        row = {
            "epoch": epoch + 1, "episodes": done * (epoch + 1), "updates": n_batches * (epoch + 1),
            "loss": float(np.mean(losses)), "mean_reward": float(np.mean(rewards)),
            "success_rate": float(np.mean(successes)),
            "eval_mean_reward": ev.mean_reward if ev else float("nan"),
            "eval_success_rate": ev.success_rate if ev else float("nan"),
            "seconds": time.perf_counter() - started,
        }
        _write_log(log_path, _read_log(log_path) + [row])
        kept = {**({"commands": commands} if commands else {}),
                **({"earlier_platforms": earlier} if earlier else {})}
        if ev is not None and ev.success_rate > best:
            best = ev.success_rate
            save_checkpoint(best_path, model, metadata={"train_config": config.to_dict(),
                                                        "epoch": epoch, "log": row, **kept})
        save_training_checkpoint(ckpt, model, optimizer, config, epoch, {"log": row, **kept})
        if progress if echo is None else echo:
            tqdm.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                for k, v in row.items()))
    return model


def _hosts_before(ckpt: Path, saved: dict[str, Any] | None,
                  earlier: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The hosts a resumed run was on before this one: ``earlier`` (the checkpoint's), and
    the host that wrote ``ckpt`` if it is another one. That case warns: the run goes on,
    but torch may pick other CPU kernels here, so its last bits may differ from those of
    a run straight through on the first host (docs/dvin.md, the ``dvin-tf`` rerun)."""
    if saved is None:
        return earlier
    here = platform_info()
    differ = _differences(saved, here, [k for k in sorted(saved)
                                        if k != "torch_threads"])  # threads: TrainConfig's
    if not differ:
        return earlier
    warnings.warn(f"resuming {ckpt} on another host: {', '.join(differ)}; the run goes on, "
                  "but may differ in its last bits from one run straight through (the "
                  "checkpoints keep the earlier host as earlier_platforms)", stacklevel=3)
    return [*earlier, saved]


def export_weights(checkpoint: str | Path, weights: str | Path, command: str = "") -> Path:
    """Ship a run's model: ``weights`` (safetensors, model only) and a JSON sidecar.

    The sidecar ``weights.with_suffix(".json")`` holds the model and training configs, the
    epoch and its log row, the command that trained it and the host it was trained on
    (``platform``, and ``earlier_platforms`` if it was resumed on another host; both
    from the checkpoint, null for one written before 2026-12-17, which had no record).
    The command is the checkpoint's record (the first command line, with each resume's
    under ``resumed``: :func:`train`'s ``command``); ``command`` stands in where it has
    no first command line (a run started from Python, or a file from before the record).
    """
    from policies.dvin import load_checkpoint

    if Path(weights).resolve() == Path(checkpoint).resolve():
        raise ValueError(f"weights path {str(weights)!r} is the checkpoint {str(checkpoint)!r} "
                         "being exported: export somewhere else")
    model, metadata = load_checkpoint(checkpoint)
    record = recorded_commands(metadata) or {"command": ""}
    info: dict[str, Any] = {**record, "command": record["command"] or command}
    for key in ("train_config", "epoch", "log"):
        if key in metadata:
            info[key] = json.loads(metadata[key])
    info["platform"] = json.loads(metadata.get("platform", "null"))  # the training host
    if "earlier_platforms" in metadata:  # and those it ran on before a resume elsewhere
        info["earlier_platforms"] = json.loads(metadata["earlier_platforms"])
    return save_weights(weights, model, info)


def check_weights_path(weights: str | Path, run_dir: str | Path | None = None) -> Path:
    """``weights`` as a ``Path`` if it may be written by :func:`save_weights`, else a
    ``ValueError`` naming it: it must end in ``.safetensors`` (its JSON sidecar
    ``weights.with_suffix(".json")`` must be another file), and must not be the resumable
    checkpoint or the best weights of the run in ``run_dir``."""
    path = Path(weights)
    if path.suffix != ".safetensors":
        raise ValueError(f"weights path {str(weights)!r} must end in .safetensors (its JSON "
                         f"sidecar is {str(path.with_suffix('.json'))!r})")
    if run_dir is not None:
        for name, what in (("checkpoint.safetensors", "resumable checkpoint"),
                           ("best.safetensors", "best weights (the file exported)")):
            own = Path(run_dir) / name
            if path.resolve() == own.resolve():
                raise ValueError(f"weights path {str(weights)!r} is the run's {what} "
                                 f"{str(own)!r}: export somewhere else")
    return path


def check_not_replacing(weights: str | Path, force: bool) -> None:
    """Refuse, before any work, to write weights over an existing file (or its sidecar)
    unless ``force``: a finished training run, or the shipped weights, are not replaced
    by a typo in a path."""
    path = Path(weights)
    for existing in (path, path.with_suffix(".json")):
        if existing.exists() and not force:
            raise FileExistsError(f"{existing} exists: choose another path, or --force to "
                                  "replace it")


def save_weights(weights: str | Path, model: DVIN, info: dict[str, Any]) -> Path:
    """``weights`` (safetensors, ``info`` in its metadata) and the JSON sidecar
    ``weights.with_suffix(".json")``: the model's config and ``info`` (with ``platform``,
    this host's ``platform_info()`` unless ``info`` has one), written atomically.
    A path not ending in ``.safetensors`` is refused (:func:`check_weights_path`)."""
    weights = check_weights_path(weights)
    if not isinstance(info, dict):
        raise ValueError(f"weights info must be a dict, got {info!r}")
    sidecar = writable_path(weights.with_suffix(".json"))  # both paths, before either file
    writable_path(weights)
    if "platform" not in info:  # the host, unless given (an export's training host)
        info = {**info, "platform": platform_info()}
    save_checkpoint(weights, model, metadata=info)
    with atomic_write(sidecar) as tmp:
        tmp.write_text(strict_json({"dvin_config": asdict(model.config), **info}, indent=2)
                       + "\n")
    return weights


def read_log(path: str | Path) -> list[dict[str, float]]:
    """``log.csv`` of a run as floats per column."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no training log at {path}")
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = sorted(set(CSV_FIELDS) - set(reader.fieldnames or ()))
            if missing:
                raise ValueError(f"no column(s) {missing}")
            return [{k: float(v) for k, v in row.items()} for row in reader]
    except (ValueError, TypeError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a training log.csv of `uanet-swarm train` "
                         f"({err})") from None


def _read_log(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _read_log_named(path: Path) -> list[dict[str, str]]:
    """:func:`_read_log`, with an error naming ``path`` for a file that is not text."""
    try:
        return _read_log(path)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a training log.csv of `uanet-swarm train` "
                         f"({err})") from None


def _write_log(path: Path, rows: list[dict]) -> None:
    with atomic_write(path) as tmp, tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
