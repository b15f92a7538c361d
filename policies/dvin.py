"""The dynamic value iteration network (paper Section 3.2, Fig. 2) and its planner.

Data flow of one decision, for every agent of every world at once::

    observation (obstacles, nodes, goal map, self, [history], [relay cells], [look-ahead])
      -> conv 3x3 -> ReLU -> conv 1x1                       = reward map R   (Fig. 2)
      -> VI module: V_0 = 0; K times Q = conv3x3([R, V]),
         one output channel per action; V = max over them    (Eqs. 1-2)
      -> V read at the 9 cells of ``poss`` (own cell + 8 neighbours, out-of-map
         neighbours valued ``out_of_map_value``)            = pseudo action values
      -> Algorithm 1: FNC >= threshold -> stay; training: epsilon-greedy (Eq. 9);
         run time: softmax with temperature tau (Eq. 8), its most probable action.

The "concatenate the observation map with the connectivity goal map" step of Fig. 2 is
the channel stack of :func:`uanet_swarm.observation.observe`, whose channel 2 is the goal
map. With ``fnc_field=True`` the env's FNC-field channel is fed as two channels relative
to the threshold: ``relay`` (1 where a relay would reach the threshold with the nodes
where they are now; they move during the step, so this forecasts the success reward, it
does not equal it) and ``fnc_gap`` (field minus threshold).
Because both are relative to the threshold, one trained model serves every threshold.
Look-ahead fields (``lookahead``: the FNC field with the replayed nodes h steps ahead,
forecast from their past, or the replay's truth for a privileged diagnostic) are fed the
same way, two channels each.

With ``time_expanded=True`` (not in the paper) the VI module plans over time instead::

    per future step j = 1..K: relu(conv(obs) + conv(field_j) + (j / K) w) -> conv 1x1
                                                        = R_j and continuation C_j
    V_{K+1} = 0; for j = K..1: Q_j = conv3x3([R_j, C_j * V_{j+1}]), V_j = max_a Q_j
    Q_1's 9 channels at the agent's cell                 = action values

``field_j`` is the look-ahead field of the largest step <= j (else the present field), and
steps beyond the episode's end count 0. The static module plans as if the map stood still;
this one can say *when* a cell is good (docs/dvin.md, "time-expanded module").

Checkpoints are safetensors files (no code runs on load); the header's metadata carries
the model config as JSON. :func:`load_checkpoint` checks format, config and every tensor
name and shape before anything is built or changed.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.base import Actions, Infos, Observations, Policy, checked_actions
from uanet_swarm.config import EnvConfig, reject_unknown_fields
from uanet_swarm.core import (
    ACTION_DELTAS,
    N_ACTIONS,
    STAY,
    as_int,
    compile_kernel,
    is_finite_real,
    is_int,
    reaches_threshold,
    short_repr,
)
from uanet_swarm.paths import atomic_write, platform_info, strict_json

numba: Any
try:
    import numba
    from numba.extending import intrinsic
except ImportError:  # pragma: no cover - numba is a dependency; this keeps the torch loop
    numba = None

#: ``format`` key of every DVIN checkpoint's safetensors metadata.
CHECKPOINT_FORMAT = "uanet-swarm-dvin"
#: Version 2 holds a SHA-256 of its metadata and tensors (``checkpoint_digest``);
#: version 1 files (written before it) still load, without that check.
CHECKPOINT_VERSION = "2"
_LEGACY_VERSIONS = ("1",)
_RESERVED_METADATA = ("format", "version", "dvin_config", "sha256")
#: The weights shipped with the package (trained by the command in docs/dvin.md).
DEFAULT_WEIGHTS = Path(__file__).with_name("weights") / "dvin_default.safetensors"

_VI_CHUNK = 16  # samples per pass: small tensors stay in cache (about 2x faster on CPU)
_POOLED_CHUNK = 64  # samples per pass of the max-pool backups (DVIN._pass_size)
#: The default scenario: the rewards the hand-set priors are written for (Section 3.2.3),
#: the threshold without an env.
_DEFAULT_ENV = EnvConfig()
INITS = ("random", "relay")


#: Upper bounds of :class:`DVINConfig`'s sizes (``lookahead``: its number of steps), far
#: above any useful model, so that a checkpoint's config cannot make loading allocate
#: gigabytes or build for ever: 4096 channels, a 9x9 kernel, 10000 value iterations.
MAX_SIZES = {"vi_iterations": 10_000, "hidden_channels": 4096, "hidden_kernel": 9,
             "history": 64, "lookahead": 64, "forecast_hidden": 1024}


class CheckpointError(ValueError):
    """A file is not a readable DVIN checkpoint (corrupted, foreign or mismatched)."""


@dataclass(frozen=True)
class DVINConfig:
    """The DVIN model and its action selection. Defaults: the paper's values where given."""

    vi_iterations: int = 40
    """K, value iterations in the VI module (paper: 40)."""
    hidden_channels: int = 64
    """Channels of the first convolution (the paper does not say; VIN used 150)."""
    hidden_kernel: int = 3
    """Kernel size of the first convolution (odd)."""
    history: int = 0
    """Past node-position channels read from the observation (paper: 0, current nodes only)."""
    fnc_field: bool = False
    """Read the env's FNC-field channel as relay / fnc_gap channels (paper: not used)."""
    lookahead: tuple[int, ...] = ()
    """Look-ahead FNC-field channels read from the observation (``EnvConfig.lookahead``,
    not in the paper), each fed as relay / fnc_gap channels like ``fnc_field``."""
    lookahead_source: str = "forecast"
    """``EnvConfig.lookahead_source``: ``"forecast"`` (from the past) or ``"replay"``
    (the true future: the policy becomes privileged, a diagnostic)."""
    coords: bool = False
    """Append two channels of cell coordinates (row, column scaled to [0, 1]) to the
    input (not in the paper). Convolutions are translation invariant; with coordinates
    the reward map can learn where on a fixed map (the Paris replay's airports and
    corridors) relays tend to be needed."""
    time_expanded: bool = False
    """Not in the paper: a time-expanded VI module (needs ``fnc_field``). One reward map
    ``R_j`` and one continuation map ``C_j`` per future step ``j = 1..K``, each from the
    FNC field of that step (the look-ahead channel of the largest step <= j, else the
    present field), and backups ``Q_j = conv([R_j, C_j * V_{j+1}])``, ``V_j = max_a Q_j``
    from ``V_{K+1} = 0``, cut at the steps left in the episode. The actions are valued by
    ``Q_1`` at the agent's cell. The paper's static module plans as if the map stood
    still; this one can say *when* a cell is good. With the relay prior
    (``prior_fnc_weight=0``, ``prior_discount=0.99``) and the true future it is the
    exhaustive method's backward induction for the default rewards, success ending the
    episode (not ``continuous``; docs/dvin.md)."""
    out_of_map_value: float = -1.0
    """Reward (in the VI module) and value (in ``poss``) of a cell outside the map: the
    crash reward an off-map move earns; the value beyond it is 0 (the episode ends)."""
    init: str = "random"
    """Initial weights: ``"random"`` (PyTorch's default), or ``"relay"`` (needs
    ``fnc_field``): the VI kernels are the grid's deterministic moves (``move_kernels``,
    discount ``prior_discount``) and the reward map is read off the present FNC field,
    ``R = relay + (fnc_field - threshold) - 0.05``; the other hidden channels start random
    with zero reward weight. Training then starts from a relay-seeking planner."""
    prior_discount: float = 0.7
    """Discount of the ``"relay"`` initial VI kernels."""
    prior_fnc_weight: float = 0.004
    """Time-expanded ``"relay"`` prior: reward ``w (fnc_field - threshold)`` added on free
    cells that do not reach the threshold, so that among plans that reach no relay the one
    through higher FNC wins (0: the env's rewards exactly, i.e. the exhaustive method's
    Q*). Keep ``w`` below about 0.005 for the default 20 steps: beyond, a plan through
    cells far below the threshold sums to less than the crash reward, and crashing
    becomes the backed-up optimum there (docs/dvin.md)."""
    relay_forecast: float = 0.0
    """Time-expanded module, not in the paper: weight ``lambda`` of a learned relay
    forecast (0: none). A CNN (``forecast_hidden`` channels, dilations 1, 2, 4) reads the
    model input but the agent's own goal and self channels, plus cell coordinates, and
    gives per future step ``j`` the logit of "a relay here reaches the threshold after
    step j" (``policies.train.train_relay_forecast``: binary cross-entropy on the replay's
    true relay maps of training episodes). With ``q_j = lambda sigmoid(logit_j)`` on free
    cells the step maps become ``R_j + q_j (1 - R_j)`` and ``C_j (1 - q_j)``: the cell is
    a relay with probability ``q_j``. A small ``lambda`` makes it a tie-break between
    plans that reach no forecast relay (docs/dvin.md)."""
    forecast_hidden: int = 16
    """Channels of the relay forecast's convolutions."""
    temperature: float = 1.0
    """tau of the run-time softmax (Eq. 8); the most probable action does not depend on it."""
    respect_action_mask: bool = True
    """At run time never pick a move onto an obstacle or off the map (the paper's agent
    can crash; training follows the paper and explores every action)."""

    def __post_init__(self) -> None:
        """Check every field's type and range (a checkpoint's config is checked here
        before any model is built): ints are ints (not bools), bools are bools, floats are
        finite real numbers, and the sizes have generous upper bounds (``MAX_SIZES``) so
        that no file can make loading allocate absurdly or run for ever."""
        def fail(name: str, why: str) -> None:
            raise ValueError(f"invalid DVINConfig.{name}={short_repr(getattr(self, name))}: "
                             f"{why}")

        for name in ("vi_iterations", "hidden_channels", "hidden_kernel", "history",
                     "forecast_hidden"):
            value = getattr(self, name)
            if not is_int(value):
                fail(name, "must be an int")
            object.__setattr__(self, name, int(value))  # numpy ints: plain, JSON-able
            if value > MAX_SIZES[name]:
                fail(name, f"must be <= {MAX_SIZES[name]}")
        if self.vi_iterations < 1:
            fail("vi_iterations", "must be >= 1")
        if self.hidden_channels < 1:
            fail("hidden_channels", "must be >= 1")
        if self.hidden_kernel < 1 or self.hidden_kernel % 2 == 0:
            fail("hidden_kernel", "must be a positive odd int")
        if self.history < 0:
            fail("history", "must be >= 0")
        for name in ("fnc_field", "coords", "time_expanded", "respect_action_mask"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "must be a bool")
        for name in ("out_of_map_value", "prior_discount", "prior_fnc_weight",
                     "relay_forecast", "temperature"):
            if not is_finite_real(getattr(self, name)):
                fail(name, "must be a finite real number")
            object.__setattr__(self, name, float(getattr(self, name)))  # numpy floats too
        for name in ("init", "lookahead_source"):
            if not isinstance(getattr(self, name), str):
                fail(name, "must be a str")
        if isinstance(self.lookahead, list):  # from a checkpoint's JSON
            object.__setattr__(self, "lookahead", tuple(self.lookahead))
        if isinstance(self.lookahead, tuple) and len(self.lookahead) > MAX_SIZES["lookahead"]:
            fail("lookahead", f"must have <= {MAX_SIZES['lookahead']} steps")
        try:  # the same rules as the env's, and its form: a tuple of plain ints
            env = EnvConfig(lookahead=self.lookahead, lookahead_source=self.lookahead_source)
        except ValueError as err:
            raise ValueError(f"invalid DVINConfig: {err}") from None
        object.__setattr__(self, "lookahead", env.lookahead)
        if self.lookahead_source != "forecast" and not self.lookahead:
            fail("lookahead_source", "needs lookahead steps")
        if self.time_expanded and not self.fnc_field:
            fail("time_expanded", "the per-step reward maps read FNC fields: set fnc_field=True")
        if self.init not in INITS:
            fail("init", f"must be one of {INITS}")
        if self.init == "relay" and not self.fnc_field:
            fail("init", "the relay prior reads the FNC field: set fnc_field=True")
        if self.init == "relay" and self.hidden_channels < 2 + self.time_expanded:
            fail("hidden_channels", "the relay prior needs at least "
                 f"{2 + self.time_expanded} hidden channels")
        if self.forecast_hidden < 1:
            fail("forecast_hidden", "must be >= 1")
        if not 0.0 <= self.relay_forecast <= 1.0:
            fail("relay_forecast", "must be in [0, 1]")
        if self.relay_forecast and not self.time_expanded:
            fail("relay_forecast", "the relay forecast enters the time-expanded module's "
                 "step maps: set time_expanded=True")
        if not 0.0 <= self.prior_fnc_weight <= 1.0:
            fail("prior_fnc_weight", "must be in [0, 1]")
        if not self.temperature > 0:
            fail("temperature", "must be > 0")
        if not 0.0 <= self.prior_discount <= 1.0:
            fail("prior_discount", "must be in [0, 1]")

    @property
    def env_channels(self) -> int:
        """Channels of the env observation this model reads (see ``observation.py``)."""
        return 4 + self.history + int(self.fnc_field) + len(self.lookahead)

    @property
    def in_channels(self) -> int:
        """Channels entering the first convolution."""
        return self.env_channels + self.field_channels + 2 * int(self.coords)

    @property
    def field_channels(self) -> int:
        """FNC-field channels of the observation (now and look-ahead), each read as two."""
        return int(self.fnc_field) + len(self.lookahead)

    @property
    def base_channels(self) -> int:
        """Model-input channels before the field channels (obstacles .. history)."""
        return 4 + self.history

    @property
    def step_shared_channels(self) -> int:
        """Time-expanded module: model-input channels every step's map reads (all but the
        fields: obstacles .. history, coordinates)."""
        return self.in_channels - 2 * self.field_channels

    @property
    def forecast_channels(self) -> int:
        """Input channels of the relay forecast: the model input but goal and self, with
        cell coordinates."""
        return self.in_channels - 2 + 2 * int(not self.coords)

    def field_of_step(self, j: int) -> int:
        """Time-expanded module: which field channel (0 = the present field, i + 1 =
        ``lookahead[i]``) gives the reward map of future step ``j >= 1``: the one of the
        largest step <= j."""
        steps = (0,) + self.lookahead
        return max((s, i) for i, s in enumerate(steps) if s <= j)[1]

    def env_settings(self) -> dict[str, Any]:
        """The :class:`EnvConfig` fields that must match for the observation to fit."""
        return {"history": self.history, "fnc_field_channel": self.fnc_field,
                "lookahead": self.lookahead, "lookahead_source": self.lookahead_source}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DVINConfig:
        reject_unknown_fields(cls, values, "DVINConfig field")
        return cls(**values)


class DVIN(nn.Module):
    """Fig. 2: observation -> reward map R -> K value iterations -> value map V."""

    def __init__(self, config: DVINConfig):
        super().__init__()
        self.config = config
        pad = config.hidden_kernel // 2
        hidden, kernel = config.hidden_channels, config.hidden_kernel
        if config.time_expanded:
            # hidden_j = relu(conv(base) + conv(field_j) + (j / K) * ahead): the part that
            # is the same for every step is computed once (see step_maps)
            self.hidden = nn.Conv2d(config.step_shared_channels, hidden, kernel, padding=pad)
            self.hidden_field = nn.Conv2d(2, hidden, kernel, padding=pad, bias=False)
            self.hidden_ahead = nn.Parameter(torch.zeros(hidden))
            self.reward = nn.Conv2d(hidden, 2, 1)  # R_j and the continuation C_j
            self._fields = [config.field_of_step(j) for j in
                            range(1, config.vi_iterations + 1)]
        else:
            self.hidden = nn.Conv2d(config.in_channels, hidden, kernel, padding=pad)
            self.reward = nn.Conv2d(hidden, 1, 1)
        self.forecaster = None
        if config.relay_forecast:
            width = config.forecast_hidden
            self.forecaster = nn.Sequential(
                nn.Conv2d(config.forecast_channels, width, 3, padding=1), nn.ReLU(),
                nn.Conv2d(width, width, 3, padding=2, dilation=2), nn.ReLU(),
                nn.Conv2d(width, width, 3, padding=4, dilation=4), nn.ReLU(),
                nn.Conv2d(width, config.vi_iterations, 1))
        # Q = conv over the stack [R, V]: input channel 0 sees R, channel 1 sees V (Eq. 1);
        # no bias, so a backup is a weighted sum of neighbour rewards and values.
        self.vi = nn.Conv2d(2, N_ACTIONS, 3, padding=1, bias=False)
        if config.init == "relay":
            (self._time_relay_prior if config.time_expanded else self._relay_prior)()

    @torch.no_grad()
    def _relay_prior(self) -> None:
        """``config.init == "relay"``: start as a planner towards cells where a relay
        succeeds now (and towards higher FNC where there is none)."""
        relay = self.config.base_channels  # model_input's relay and fnc_gap of fnc_field
        centre = self.config.hidden_kernel // 2
        for ch in (0, 1):
            self.hidden.weight[ch].zero_()
            self.hidden.weight[ch, relay + ch, centre, centre] = 1.0
        _bias(self.hidden)[:2] = torch.tensor([0.0, 1.0])  # relu(relay), relu(gap + 1)
        self.reward.weight.zero_()
        self.reward.weight[0, :2, 0, 0] = 1.0
        _bias(self.reward).fill_(_DEFAULT_ENV.reward_step - 1.0)  # R = relay + gap + step reward
        self.vi.weight.copy_(move_kernels(self.config.prior_discount))

    @torch.no_grad()
    def _time_relay_prior(self) -> None:
        """``init="relay"`` of the time-expanded module: the env's rewards written as maps,
        ``R_j`` = success reward where a relay reaches the threshold at step j, crash
        reward on obstacles, step reward minus ``prior_fnc_weight`` times the FNC short of
        the threshold elsewhere (the default scenario's rewards, ``EnvConfig()``);
        ``C_j`` = 0 where the episode ends (success or crash), 1 elsewhere; the VI kernels
        are the grid's moves."""
        centre, w = self.config.hidden_kernel // 2, self.config.prior_fnc_weight
        self.hidden.weight[:3].zero_()
        self.hidden_field.weight[:3].zero_()
        _bias(self.hidden)[:3].zero_()
        self.hidden_field.weight[0, 0, centre, centre] = 1.0  # h0: relay_j ...
        self.hidden.weight[0, 0, centre, centre] = -1.0  # ... on a free cell
        self.hidden.weight[1, 0, centre, centre] = 1.0  # h1: obstacle
        self.hidden_field.weight[2, 1, centre, centre] = -1.0  # h2: threshold - field_j ...
        self.hidden.weight[2, 0, centre, centre] = -2.0  # ... on a free cell
        self.reward.weight.zero_()
        step = _DEFAULT_ENV.reward_step  # R = step + (success - step) h0 + (crash - step) h1 - w h2
        self.reward.weight[0, :3, 0, 0] = torch.tensor(
            [_DEFAULT_ENV.reward_success - step, _DEFAULT_ENV.reward_crash - step, -w])
        self.reward.weight[1, :2, 0, 0] = -1.0  # C = 1 - h0 - h1
        _bias(self.reward).copy_(torch.tensor([step, 1.0]))
        self.vi.weight.copy_(move_kernels(self.config.prior_discount))

    def reward_map(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, C, G, G)`` model input -> ``(N, 1, G, G)`` reward map R."""
        return self.reward(F.relu(self.hidden(x)))

    def value_iteration(self, reward: torch.Tensor) -> torch.Tensor:
        """The VI module: ``K`` backups from ``V_0 = 0`` with shared weights (Eqs. 1-2).

        Off the map, R is ``out_of_map_value`` (the crash reward) and V is 0 (the episode
        ends), so a backup towards the edge values a move off the map as a crash. The
        backups are the 3x3 convolution ``self.vi`` written as a (9 actions x 9 taps) matrix
        times the map's 9 shifts (:func:`_backups`; 1.2-2.4x faster than ``conv2d`` on
        CPU, and bit-identical to it: ``benchmarks/bench_backups.py``); at inference
        (float32 on the CPU, no gradient, numba there) they run as one compiled loop
        (:func:`_fma_backups`, the same bits on the hosts measured, not on every CPU); when
        training, :class:`_ValueIteration` adds its hand-written backward (about 2x faster
        than autograd through 40 layers).
        """
        if reward.shape[0] > _VI_CHUNK:
            return torch.cat([self.value_iteration(part) for part in reward.split(_VI_CHUNK)])
        k, outside = self.config.vi_iterations, self.config.out_of_map_value
        if torch.is_grad_enabled() and (reward.requires_grad or self.vi.weight.requires_grad):
            return _ValueIteration.apply(reward, self.vi.weight, k, outside)
        n, g = reward.shape[0], reward.shape[-1]
        return _backups(reward, self.vi.weight, k, outside)[0].view(n, 1, g, g)

    def step_maps(self, x: torch.Tensor, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Time-expanded module: ``R_j`` and ``C_j`` ``(N, horizon, G, G)``, j = 1..horizon."""
        cfg = self.config
        n, g, first, fields = x.shape[0], x.shape[-1], cfg.base_channels, cfg.field_channels
        base = torch.cat([x[:, :first], x[:, first + 2 * fields:]], dim=1)
        per_field = self.hidden_field(x[:, first:first + 2 * fields].reshape(
            n * fields, 2, g, g)).view(n, fields, -1, g, g)
        steps = self._fields[:horizon]
        used = list(dict.fromkeys(steps)) if self.shares_step_maps() else steps
        if used is steps:
            ahead = torch.arange(1, horizon + 1, dtype=x.dtype, device=x.device) / cfg.vi_iterations
            ahead = ahead[:, None, None, None] * self.hidden_ahead[:, None, None]
            hidden = F.relu(self.hidden(base)[:, None] + per_field[:, steps] + ahead[None])
        else:  # one map per field read, in order of first use
            hidden = F.relu(self.hidden(base)[:, None] + per_field[:, used])
        # (N, steps, hidden, G, G); the 1x1 convolution as an einsum (mkldnn is about 7x
        # slower on so few channels)
        out = torch.einsum("njcxy,oc->njoxy", hidden, self.reward.weight[:, :, 0, 0])
        out = out + _bias(self.reward)[None, None, :, None, None]
        if used != steps:
            out = out[:, [used.index(f) for f in steps]]
        rewards, conts = out[:, :, 0], out[:, :, 1].clamp(0.0, 1.0)
        if self.forecaster is not None:  # a relay with probability q_j, not on obstacles
            q = cfg.relay_forecast * torch.sigmoid(self.relay_logits(x)[:, :horizon])
            q = q * (1.0 - x[:, :1])
            rewards, conts = rewards + q * (1.0 - rewards), conts * (1.0 - q)
        return rewards, conts

    def shares_step_maps(self) -> bool:
        """Time-expanded inference with no step term (``hidden_ahead`` = 0 and no gradient
        asked for it): steps that read the same field have the same maps, built once."""
        if torch.is_grad_enabled() and self.hidden_ahead.requires_grad:
            return False
        return not bool(self.hidden_ahead.any())

    def relay_logits(self, x: torch.Tensor) -> torch.Tensor:
        """The relay forecast: ``(N, C, G, G)`` model input -> logits ``(N, K, G, G)`` of "a
        relay on this cell reaches the threshold after step j", j = 1..K."""
        if self.forecaster is None:
            raise ValueError("this DVIN has no relay forecast (relay_forecast=0)")
        return self.forecaster(self.forecast_input(x))

    def forecast_input(self, x: torch.Tensor) -> torch.Tensor:
        """What the relay forecast reads: the model input without the goal and self
        channels, with cell coordinates (``config.forecast_channels`` channels)."""
        parts = [x[:, :2], x[:, 4:]]
        if not self.config.coords:
            parts.append(_coordinates(x))
        return torch.cat(parts, dim=1)

    def time_value_iteration(self, x: torch.Tensor,
                             steps_left: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """The time-expanded VI module: ``Q_1`` ``(N, 9, G, G)``, the value of each action
        at each cell now, from backups over future steps ``j = K..1``:
        ``Q_j = conv([R_j, C_j * V_{j+1}])`` (Eq. 1 with the step's maps),
        ``V_j = max_a Q_j`` (Eq. 2), ``V_{K+1} = 0``, and ``Q_j = 0`` beyond the episode's
        end (``j > steps_left``; ``Q_1`` is always computed, also for an ended episode
        with 0 steps left). Off the map R is ``out_of_map_value`` and V is 0."""
        cfg = self.config
        horizon, shortest = cfg.vi_iterations, cfg.vi_iterations
        left = None if steps_left is None else torch.as_tensor(steps_left, device=x.device)
        if left is not None:
            horizon = max(1, min(horizon, int(left.max())))
            shortest = int(left.min())
        rewards, conts = self.step_maps(x, horizon)
        n, g = x.shape[0], x.shape[-1]
        mask = None if left is None else [(left >= j).to(x.dtype)[:, None, None]
                                           if j > max(shortest, 1) else None
                                           for j in range(horizon + 1)]
        gamma = self._move_gamma()
        if gamma is not None:  # each action reads one neighbour: the max is a max-pool
            return _pooled_backups(rewards, conts, gamma, cfg.out_of_map_value, mask)
        # a 3x3 convolution as a (9 actions, 9 taps) matrix times the map's 9 shifts, faster
        # on CPU than conv2d with one input channel (docs/dvin.md); layout (9, step, N, G, G)
        w_reward, w_value = self.vi.weight[:, 0].reshape(9, 9), self.vi.weight[:, 1].reshape(9, 9)
        q_reward = (w_reward @ _shifts(rewards.transpose(0, 1).reshape(-1, g, g),
                                       cfg.out_of_map_value)).view(N_ACTIONS, horizon, n, g, g)
        value = torch.zeros_like(rewards[:, 0])
        for j in range(horizon, 0, -1):
            q = q_reward[:, j - 1] + (w_value @ _shifts(conts[:, j - 1] * value)).view(
                N_ACTIONS, n, g, g)
            cut = None if mask is None else mask[j]
            if cut is not None:  # some episodes end before step j
                q = q * cut[None]
            if j > 1:
                value = torch.amax(q, dim=0)
        return q.transpose(0, 1)

    def _move_gamma(self) -> torch.Tensor | None:
        """The discount of the VI kernels when they are the grid's moves and no gradient
        is asked of them (the time-expanded module then backs up by max-pool,
        :func:`_pooled_backups`), else None."""
        if torch.is_grad_enabled() and self.vi.weight.requires_grad:
            return None
        return _move_discount(self.vi.weight)

    def _pass_size(self) -> int:
        """Samples per inference pass (asked only of batches above 16, as the kernel check
        costs about 0.1 ms): the matrix backups hold 9 taps per cell and run
        fastest in cache-sized passes (16); the max-pool backups hold one map per cell
        and step, and larger passes pay torch's cost per operation less often (64:
        about 10 % faster than 16 on this project's 2-core VM, ``bench_backups.py``)."""
        if self.config.time_expanded and self._move_gamma() is not None:
            return _POOLED_CHUNK
        return _VI_CHUNK

    def forward(self, x: torch.Tensor, steps_left: torch.Tensor | np.ndarray | None = None
                ) -> torch.Tensor:
        """``(N, C, G, G)`` -> value map V ``(N, G, G)`` (inference: in cache-sized chunks).

        ``steps_left`` ``(N,)``: steps left in each episode (time-expanded module only;
        None plans ``K`` steps ahead)."""
        if x.shape[0] > _VI_CHUNK and not torch.is_grad_enabled():  # else one pass
            size = self._pass_size()
            if x.shape[0] > size:
                return torch.cat([self(*part) for part in _chunks(size, x, steps_left)])
        if self.config.time_expanded:
            return self.time_value_iteration(x, steps_left).amax(dim=1)
        return self.value_iteration(self.reward_map(x))[:, 0]

    def action_values(self, value: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """V at the 9 cells of ``poss`` around each agent: ``(N, G, G)``, ``(N, 2)`` -> ``(N, 9)``.

        Action ``a`` is valued by V at ``cell + ACTION_DELTAS[a]``; a neighbour off the map
        is valued ``out_of_map_value`` (a constant, so it carries no gradient).
        """
        padded = F.pad(value, (1, 1, 1, 1), value=self.config.out_of_map_value)
        deltas = torch.as_tensor(ACTION_DELTAS, dtype=torch.long, device=value.device)
        target = cells.long()[:, None, :] + deltas + 1  # (N, 9, 2) in padded coordinates
        n = torch.arange(value.shape[0], device=value.device)[:, None]
        return padded[n, target[..., 0], target[..., 1]]

    def q_values(self, x: torch.Tensor, cells: torch.Tensor,
                 steps_left: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """The pseudo action values Q(s, .) ``(N, 9)`` of the paper (Section 3.2.2); with
        the time-expanded module, ``Q_1``'s nine channels at the agent's cell."""
        if not self.config.time_expanded:
            return self.action_values(self(x), cells)
        if x.shape[0] > _VI_CHUNK and not torch.is_grad_enabled():  # else one pass
            size = self._pass_size()
            if x.shape[0] > size:
                return torch.cat([self.q_values(*part)
                                  for part in _chunks(size, x, cells, steps_left)])
        q = self.time_value_iteration(x, steps_left)
        n = torch.arange(x.shape[0], device=x.device)
        cells = cells.long()
        return q[n, :, cells[:, 0], cells[:, 1]]


def _bias(conv: nn.Conv2d) -> torch.Tensor:
    """The bias of a convolution built with one (torch types ``bias`` as optional)."""
    bias = conv.bias
    assert bias is not None
    return bias


def _chunks(size: int, *tensors: torch.Tensor | np.ndarray | None) -> list[tuple]:
    """Split tensors (None passes through) along dim 0 into parts of ``size``."""
    n = next(t for t in tensors if t is not None).shape[0]
    return [tuple(None if t is None else t[i:i + size] for t in tensors)
            for i in range(0, n, size)]


def _shifts(x: torch.Tensor, outside: float = 0.0) -> torch.Tensor:
    """``(N, G, G)`` -> ``(9, N*G*G)``: tap ``3 i + j`` holds ``x[r + i - 1, c + j - 1]``
    (``outside`` off the map), so a 3x3 convolution is a ``(9, 9)`` matrix times this."""
    n, g = x.shape[0], x.shape[-1]
    w = g + 2
    p = F.pad(x, (1, 1, 1, 1), value=outside).contiguous()  # the 9 shifts: one strided view
    return p.as_strided((3, 3, n, g, g), (w, 1, w * w, w, 1)).reshape(9, -1)


def _unshift_sum(taps: torch.Tensor, n: int, g: int) -> torch.Tensor:
    """The adjoint of :func:`_shifts`: ``(9, N*G*G)`` -> ``(N, G, G)``."""
    taps = taps.view(9, n, g, g)
    out = taps.new_zeros(n, g + 2, g + 2)
    for k in range(9):
        i, j = divmod(k, 3)
        out[:, i:i + g, j:j + g] += taps[k]
    return out[:, 1:-1, 1:-1]


def _backups(reward: torch.Tensor, weight: torch.Tensor, k: int, outside: float,
             keep: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
    """``k`` VI backups from ``V_0 = 0``: ``Q = W_R * R + W_V * V`` (Eq. 1; the R half,
    with the crash reward off the map, is the same every iteration), ``V = max_a Q``
    (Eq. 2). Returns ``V`` ``(N*G*G,)``, R's 9 shifts and, with ``keep``, each backup's
    input ``V`` and argmax action (uint8) for the backward pass.

    V lives inside a buffer with a border of zeros (V off the map) and each backup writes
    into preallocated taps and Q: three torch calls per iteration instead of about ten,
    the same arithmetic (about 1.7x faster for one sample; docs/performance.md, the DVIN
    decision-time record). Without
    ``keep``, for float32 CPU tensors that need no gradient, the backups run in one
    compiled loop instead (:func:`_fma_backups`, when numba is there)."""
    n, g = reward.shape[0], reward.shape[-1]
    w = g + 2
    w_reward, w_value = weight[:, 0].reshape(9, 9), weight[:, 1].reshape(9, 9)
    reward_taps = _shifts(reward[:, 0], outside)
    q_reward = w_reward @ reward_taps
    if (not keep and _compiled_backups is not None and not q_reward.requires_grad
            and q_reward.dtype == torch.float32 and q_reward.device.type == "cpu"):
        value = _compiled_backups(q_reward.view(9, n, g, g).numpy(),
                                  w_value.detach().contiguous().numpy(), k)
        return torch.from_numpy(value).view(-1), reward_taps, [], []
    padded = reward.new_zeros(n, w, w)
    value = padded[:, 1:-1, 1:-1]  # a view: V, bordered by zeros
    windows = padded.as_strided((3, 3, n, g, g), (w, 1, w * w, w, 1))  # as in _shifts
    taps = torch.empty_like(reward_taps)
    tap_maps = taps.view(3, 3, n, g, g)  # views made once: each costs a torch call
    q = torch.empty_like(q_reward)
    q_maps = q.view(9, n, g, g)
    values: list[torch.Tensor] = []
    picks: list[torch.Tensor] = []
    for _ in range(k):
        tap_maps.copy_(windows)
        torch.addmm(q_reward, w_value, taps, out=q)  # Eq. 1
        if keep:
            values.append(value.reshape(-1))  # a copy
            best, pick = q_maps.max(dim=0)  # Eq. 2
            picks.append(pick.view(-1).to(torch.uint8))
            value.copy_(best)
        else:
            torch.amax(q_maps, dim=0, out=value)  # Eq. 2
    return value.reshape(-1), reward_taps, values, picks


def _fma_backups(q_reward: np.ndarray, w_value: np.ndarray, k: int) -> np.ndarray:
    """:func:`_backups`' loop, inference only, compiled: ``(9, N, G, G)`` ``W_R * R`` and
    the ``(9, 9)`` V kernels -> V after ``k`` backups ``(N, G, G)``, one sample at a time
    in cache. Q sums V's 9 taps in tap order with fused multiply-adds, then adds
    ``W_R * R``: on the hosts measured (a Xeon with AVX-512, an AMD EPYC with AVX2) that
    is the order and rounding of ``addmm`` in ``_backups``, so V is the same to the bit
    (but for the sign of a zero or a NaN; ``benchmarks/bench_backups.py`` checks); on the
    Xeon with MKL held to AVX2 it differs by a few 1e-7. 2-3x faster than the
    torch loop (``bench_backups.py``)."""
    n, g = q_reward.shape[1], q_reward.shape[-1]
    out = np.empty((n, g, g), np.float32)
    for s in range(n):
        v = np.zeros((g + 2, g + 2), np.float32)  # V with its border of zeros (off the map)
        nv = np.zeros((g + 2, g + 2), np.float32)
        for _ in range(k):
            for r in range(g):
                for c in range(g):
                    best = np.float32(-np.inf)
                    for a in range(9):  # Eq. 1 for action a, then Eq. 2's max
                        acc = w_value[a, 0] * v[r, c]
                        for t in range(1, 9):  # tap t is V[r + t // 3 - 1, c + t % 3 - 1]
                            acc = _fma(w_value[a, t], v[r + t // 3, c + t % 3], acc)
                        best = _nan_max(q_reward[a, s, r, c] + acc, best)
                    nv[r + 1, c + 1] = best
            v, nv = nv, v
        out[s] = v[1:-1, 1:-1]
    return out


def _nan_max(a: Any, b: Any) -> Any:
    """The larger of ``a`` and ``b``, a NaN carried as ``torch.amax`` and
    ``torch.maximum`` carry it (``b`` on a tie): the compiled loops' max."""
    return a if a > b or a != a else b


def _fma_typing(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """numba intrinsic: float32 ``a * b + c`` rounded once (LLVM's fma); other types do
    not type (no silent float32)."""
    f32 = numba.types.float32
    if (a, b, c) != (f32, f32, f32):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.fma(*args)
    return f32(f32, f32, f32), codegen


_fma: Any = None
_compiled_backups: Any = None
if numba is not None and not numba.config.DISABLE_JIT:  # an intrinsic has no Python form
    _fma = intrinsic(_fma_typing)
    _nan_max = compile_kernel(_nan_max)
    _compiled_backups = compile_kernel(_fma_backups)


class _ValueIteration(torch.autograd.Function):
    """``K`` VI backups ``V <- max_a (W_R[a] * R + W_V[a] * V)`` with an explicit backward:
    each step's argmax action is kept (uint8), and the gradient flows back through it."""

    @staticmethod
    def forward(ctx: Any, reward: torch.Tensor, weight: torch.Tensor, k: int,
                outside: float) -> torch.Tensor:
        n, g = reward.shape[0], reward.shape[-1]
        value, reward_taps, values, picks = _backups(reward, weight, k, outside, keep=True)
        ctx.save_for_backward(reward, weight, reward_taps, torch.stack(values),
                              torch.stack(picks))
        return value.view(n, 1, g, g)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        reward, weight, reward_taps, values, picks = ctx.saved_tensors
        n, g = reward.shape[0], reward.shape[-1]
        w_reward, w_value = weight[:, 0].reshape(9, 9), weight[:, 1].reshape(9, 9)
        grad_value = grad.reshape(-1)
        grad_q_reward = torch.zeros_like(reward_taps)
        grad_w_value = weight.new_zeros(9, 9)
        for it in range(len(picks) - 1, -1, -1):
            grad_q = torch.zeros_like(reward_taps).scatter_(0, picks[it].long()[None],
                                                            grad_value[None])
            grad_q_reward += grad_q
            grad_w_value += grad_q @ _shifts(values[it].view(n, g, g)).t()
            grad_value = _unshift_sum(w_value.t() @ grad_q, n, g).reshape(-1)
        grad_w_reward = grad_q_reward @ reward_taps.t()
        grad_reward = _unshift_sum(w_reward.t() @ grad_q_reward, n, g)[:, None]
        grad_weight = torch.stack([grad_w_reward.view(9, 3, 3), grad_w_value.view(9, 3, 3)], 1)
        return grad_reward, grad_weight, None, None


def _move_discount(weight: torch.Tensor) -> torch.Tensor | None:
    """``gamma`` if the VI kernels ``weight`` are :func:`move_kernels` ``(gamma)`` (each
    action reads ``R + gamma V`` at its own neighbour only), else None."""
    if weight.shape != _MOVE_TAPS.shape or bool(weight[~_MOVE_TAPS].any()):
        return None
    read = weight[_MOVE_TAPS].view(N_ACTIONS, 2)  # per action: its R tap, its V tap
    if not (bool((read[:, 0] == 1.0).all()) and bool((read[:, 1] == read[0, 1]).all())):
        return None
    return read[0, 1]


def _pooled_backups(rewards: torch.Tensor, conts: torch.Tensor, gamma: torch.Tensor,
                    outside: float, mask: list[torch.Tensor | None] | None) -> torch.Tensor:
    """The time-expanded backups of :meth:`DVIN.time_value_iteration` when the VI kernels
    are the grid's moves: ``Q_j(s, a) = M_j(s + d_a)`` with ``M_j = R_j + gamma C_j
    V_{j+1}`` (``outside`` off the map), so ``V_j = max_a Q_j`` is a 3x3 max-pool of
    ``M_j`` (Eq. 3, classical value iteration). The same arithmetic as the matrix form,
    bit for bit, without its 81 products per cell. Returns ``Q_1`` ``(N, 9, G, G)``.
    Without gradients, for float32 CPU tensors, the backups run as one compiled loop
    (:func:`_pooling_loop`), else in torch (:func:`_torch_pooling`)."""
    horizon, n, g = rewards.shape[1], rewards.shape[0], rewards.shape[-1]
    if (_compiled_pooling is not None and rewards.dtype == conts.dtype == torch.float32
            and rewards.device.type == "cpu" and not torch.is_grad_enabled()):
        cuts = np.ones((horizon + 1, n), np.float32)
        applied = np.zeros(horizon + 1, np.bool_)
        for j, cut in enumerate(mask or ()):
            if cut is not None:
                cuts[j], applied[j] = cut.reshape(-1).numpy(), True
        backed = torch.from_numpy(_compiled_pooling(
            rewards.detach().contiguous().numpy(), conts.detach().contiguous().numpy(),
            np.float32(gamma.item()), np.float32(outside), cuts, applied))[:, 1:-1, 1:-1]
    else:
        backed = _torch_pooling(rewards, conts, gamma, outside, mask)
    return _shifts(backed, outside).view(9, n, g, g)[_ACTION_TAPS].transpose(0, 1)


def _torch_pooling(rewards: torch.Tensor, conts: torch.Tensor, gamma: torch.Tensor,
                   outside: float, mask: list[torch.Tensor | None] | None) -> torch.Tensor:
    """:func:`_pooled_backups`' loop in torch: ``M_1`` ``(N, G, G)``.

    ``M_j`` is written inside a buffer bordered by ``outside``, and the 3x3 max, over rows
    then columns (exact; 4-12x faster than ``max_pool2d`` on CPU), into preallocated maps
    through views made once: about eight torch calls per step instead of about twenty."""
    horizon, n, g = rewards.shape[1], rewards.shape[0], rewards.shape[-1]
    padded = rewards.new_full((n, g + 2, g + 2), outside)
    backed = padded[:, 1:-1, 1:-1]  # M_j, bordered by ``outside``
    rows = rewards.new_empty(n, g + 2, g)  # max over each row's 3 neighbours
    left, mid, right = padded[:, :, :-2], padded[:, :, 1:-1], padded[:, :, 2:]
    up, down, below = rows[:, :-2], rows[:, 1:-1], rows[:, 2:]
    value = torch.zeros_like(rewards[:, 0])
    carried = torch.empty_like(value)
    step_rewards, step_conts = rewards.unbind(1), conts.unbind(1)  # one call for all steps
    for j in range(horizon, 0, -1):
        torch.mul(step_conts[j - 1], value, out=carried)
        carried.mul_(gamma)
        torch.add(step_rewards[j - 1], carried, out=backed)
        if j == 1:
            break
        torch.maximum(left, mid, out=rows)
        torch.maximum(rows, right, out=rows)
        torch.maximum(up, down, out=value)
        torch.maximum(value, below, out=value)
        cut = None if mask is None else mask[j]
        if cut is not None:  # some episodes end before step j
            value.mul_(cut)
    return backed


def _pooling_loop(rewards: np.ndarray, conts: np.ndarray, gamma: np.float32,
                  outside: np.float32, cuts: np.ndarray, applied: np.ndarray) -> np.ndarray:
    """:func:`_pooled_backups`' loop, inference only, compiled: ``(N, H, G, G)`` R_j and
    C_j -> ``M_1`` ``(N, G + 2, G + 2)`` bordered by ``outside``; ``cuts[j]`` ``(N,)``
    multiplies ``V_j`` where ``applied[j]``. The torch loop's operations one by one
    (products and sums rounded alike, a NaN carried as ``torch.maximum`` carries it), so
    ``M_1`` is the same to the bit on any CPU (a test, and ``bench_backups.py``)."""
    n, h, g = rewards.shape[0], rewards.shape[1], rewards.shape[-1]
    out = np.full((n, g + 2, g + 2), outside, np.float32)
    value = np.zeros((g, g), np.float32)
    rows = np.empty((g + 2, g), np.float32)  # max over each row's 3 neighbours
    for s in range(n):
        m = out[s]
        value[:] = 0.0
        for j in range(h, 0, -1):
            for r in range(g):
                for c in range(g):  # M_j = R_j + (C_j V_{j+1}) gamma
                    m[r + 1, c + 1] = rewards[s, j - 1, r, c] + (
                        conts[s, j - 1, r, c] * value[r, c]) * gamma
            if j == 1:
                break
            for r in range(g + 2):  # V_j = the 3x3 max of M_j (Eq. 3), rows then columns
                for c in range(g):
                    rows[r, c] = _nan_max(_nan_max(m[r, c], m[r, c + 1]), m[r, c + 2])
            for r in range(g):
                for c in range(g):
                    value[r, c] = _nan_max(_nan_max(rows[r, c], rows[r + 1, c]), rows[r + 2, c])
            if applied[j]:  # the episode has ended before step j: V_j = 0
                for r in range(g):
                    for c in range(g):
                        value[r, c] = value[r, c] * cuts[j, s]
    return out


_compiled_pooling: Any = None
if numba is not None and not numba.config.DISABLE_JIT:
    _compiled_pooling = compile_kernel(_pooling_loop)


def move_kernels(gamma: float) -> torch.Tensor:
    """VI kernels ``(9, 2, 3, 3)`` of the grid's deterministic moves: for action ``a`` with
    ``(dr, dc) = ACTION_DELTAS[a]``, ``Q(s, a) = R(s') + gamma * V(s')``, ``s' = s + (dr, dc)``.

    (``conv2d`` is a cross-correlation: output ``(i, j)`` reads input ``(i + u - 1, j + v - 1)``
    at kernel tap ``(u, v)``, so the move's tap is ``(1 + dr, 1 + dc)``.)
    """
    w = torch.zeros(N_ACTIONS, 2, 3, 3)
    for a, (dr, dc) in enumerate(ACTION_DELTAS):
        w[a, 0, 1 + dr, 1 + dc] = 1.0
        w[a, 1, 1 + dr, 1 + dc] = gamma
    return w


#: Where each action's kernel reads (:func:`move_kernels`) and its :func:`_shifts` tap.
_MOVE_TAPS = move_kernels(1.0) != 0
_ACTION_TAPS = [3 * (1 + int(dr)) + 1 + int(dc) for dr, dc in ACTION_DELTAS]


# --- observations --------------------------------------------------------------------
def model_input(obs: np.ndarray | torch.Tensor, config: DVINConfig,
                threshold: float) -> torch.Tensor:
    """Env observations ``(N, env_channels, G, G)`` -> model input ``(N, in_channels, G, G)``."""
    x = torch.as_tensor(obs, dtype=torch.float32)
    if x.shape[1] != config.env_channels:
        raise ValueError(f"DVIN expects {config.env_channels} observation channels "
                         f"(history={config.history}, fnc_field={config.fnc_field}, "
                         f"lookahead={config.lookahead}), "
                         f"got {x.shape[1]}")
    if config.field_channels:
        first = x.shape[1] - config.field_channels
        parts = [x[:, :first]]
        for i in range(first, x.shape[1]):
            field = x[:, i:i + 1]
            parts += [reaches_threshold(field, threshold).float(),  # a relay succeeds here
                      field - threshold]
        x = torch.cat(parts, dim=1)
    if config.coords:
        x = torch.cat([x, _coordinates(x)], dim=1)
    return x


def _coordinates(x: torch.Tensor) -> torch.Tensor:
    """``(N, 2, G, G)``: each cell's row and column scaled to [0, 1]."""
    g = x.shape[-1]
    ramp = torch.linspace(0.0, 1.0, g, dtype=x.dtype, device=x.device)
    grid = torch.stack([ramp[:, None].expand(g, g), ramp[None, :].expand(g, g)])
    return grid.expand(x.shape[0], 2, g, g)


def agent_cells(obs: np.ndarray | torch.Tensor) -> torch.Tensor:
    """``(N, 2)`` (row, col) of each observation's own cell (channel 3, ``self``)."""
    own = torch.as_tensor(obs)[:, 3]
    flat = own.flatten(1).argmax(dim=1)
    g = own.shape[-1]
    return torch.stack([flat // g, flat % g], dim=1)


def observe_for(world: Any, config: DVINConfig) -> np.ndarray:
    """``observe(world)`` with the channels ``config`` reads, whatever the env shows.

    The policy only changes which of the env's own observation channels are built (past
    node positions, the FNC field); everything comes from the current world state.
    """
    from uanet_swarm.observation import observe

    settings = config.env_settings()
    if all(getattr(world.config, k) == v for k, v in settings.items()):
        return observe(world)
    view = copy.copy(world)
    view.config = world.config.replace(**settings)
    return observe(view)


# --- Algorithm 1 ---------------------------------------------------------------------
def _check_decide(obs: np.ndarray, fnc: np.ndarray, threshold: float,
                  mask: np.ndarray | None, steps_left: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """:meth:`DVINPolicy.decide`'s arguments as arrays, or a ``ValueError`` naming the one
    whose shape, dtype or value does not fit ``N = len(obs)`` observations."""
    if getattr(obs, "ndim", None) != 4:
        raise ValueError(f"decide: obs must be (N, C, G, G), got shape "
                         f"{getattr(obs, 'shape', type(obs).__name__)}")
    n = len(obs)

    def fitting(name: str, value: Any, shape: tuple[int, ...], kinds: str,
                what: str) -> np.ndarray:
        array = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        if array.shape != shape or array.dtype.kind not in kinds:
            raise ValueError(f"decide: {name} must be {what} of shape {shape} for {n} "
                             f"observations, got {array.dtype} {array.shape}")
        return array

    fnc = fitting("fnc", fnc, (n,), "fiu", "numbers")
    if mask is not None:
        mask = fitting("mask", mask, (n, N_ACTIONS), "biu", "ints or bools")
    if steps_left is not None:
        steps_left = fitting("steps_left", steps_left, (n,), "iu", "ints")
    if not is_finite_real(threshold):
        raise ValueError(f"decide: threshold must be a finite number, got {threshold!r}")
    return fnc, mask, steps_left


def select_actions(q: torch.Tensor, reached: np.ndarray, config: DVINConfig, *,
                   epsilon: float | None = None, rng: np.random.Generator | None = None,
                   mask: np.ndarray | None = None) -> np.ndarray:
    """Algorithm 1 for ``N`` agents: pseudo action values ``(N, 9)`` -> actions ``(N,)``.

    ``reached``: bool ``(N,)``, FNC >= threshold (line 2): those agents stay (line 12).
    Training, when ``epsilon`` is given (lines 3-6): epsilon-greedy over all nine actions
    (Eq. 9; paper: epsilon = 0.2). Run time (lines
    8-9): the most probable action of the softmax of Eq. 8, over the moves ``mask``
    allows when ``config.respect_action_mask``.
    """
    if epsilon is not None:
        if rng is None:
            raise ValueError("training-phase action selection needs an rng")
        greedy = q.argmax(dim=1).cpu().numpy()
        explore = rng.random(len(greedy)) < epsilon
        actions = np.where(explore, rng.integers(0, N_ACTIONS, len(greedy)), greedy)
    else:  # the most probable action of Eq. 8 is the best allowed one, whatever tau
        actions = _allowed_values(q, config, mask).argmax(dim=1).cpu().numpy()
    return np.where(reached, STAY, actions).astype(np.int64)


def action_probabilities(q: torch.Tensor, config: DVINConfig,
                         mask: np.ndarray | None = None) -> torch.Tensor:
    """Eq. 8: ``softmax(V_poss / tau)``, masked moves given probability 0 (computed from
    ``q - max q``, so any tau > 0 gives finite probabilities)."""
    q = _allowed_values(q, config, mask)
    return torch.softmax((q - q.amax(dim=1, keepdim=True)) / config.temperature, dim=1)


def _allowed_values(q: torch.Tensor, config: DVINConfig,
                    mask: np.ndarray | None) -> torch.Tensor:
    """``q`` with the moves ``mask`` forbids at -inf (when ``respect_action_mask``)."""
    if mask is None or not config.respect_action_mask:
        return q
    allowed = torch.as_tensor(np.asarray(mask) > 0)
    allowed[~allowed.any(dim=1), STAY] = True  # a boxed-in agent may still stay
    return q.masked_fill(~allowed, float("-inf"))


# --- checkpoints ---------------------------------------------------------------------
def save_checkpoint(path: str | Path, model: DVIN, extra_tensors: dict[str, torch.Tensor]
                    | None = None, metadata: dict[str, Any] | None = None) -> None:
    """Write ``model`` (and e.g. optimizer state) atomically (``uanet_swarm.paths.atomic_write``):
    a crash mid-write leaves the previous file at ``path`` untouched, and so does a
    tensor with non-finite values (a diverged run), refused with a ``ValueError``.
    ``metadata["platform"]`` is this host's ``platform_info()`` unless given.
    """
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in
               model.state_dict().items()}
    for key, value in (extra_tensors or {}).items():
        if not isinstance(key, str) or key.startswith("model.") or not isinstance(
                value, torch.Tensor):
            raise ValueError(f"extra tensor {key!r} ({type(value).__name__}): extra tensors "
                             "are torch tensors under names not starting with 'model.' "
                             f"(the model's own); {path} is not written")
        tensors[key] = value.detach().cpu().contiguous()
    bad = nonfinite_tensor(tensors)
    if bad is not None:
        raise ValueError(f"training diverged: tensor {bad} has non-finite values; {path} "
                         "is not written (the last good file there, if any, is kept)")
    reserved = sorted(set(metadata or {}) & set(_RESERVED_METADATA))
    if reserved:
        raise ValueError(f"metadata keys {reserved} are written by save_checkpoint itself")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {k: v if isinstance(v, str) else strict_json(v)
              for k, v in (metadata or {}).items()}
    if "platform" not in header:  # the host, unless given
        header["platform"] = strict_json(platform_info())
    header.update({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                   "dvin_config": json.dumps(asdict(model.config))})
    header["sha256"] = checkpoint_digest(tensors, header)
    with atomic_write(path) as tmp:
        save_file(tensors, str(tmp), metadata=header)
        os.chmod(tmp, 0o644)


def nonfinite_tensor(tensors: dict[str, torch.Tensor]) -> str | None:
    """The name of the first tensor (in name order) with a NaN or infinite value, or None."""
    return next((k for k in sorted(tensors) if tensors[k].is_floating_point()
                 and not bool(torch.isfinite(tensors[k]).all())), None)


def checkpoint_digest(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> str:
    """SHA-256 over the metadata (all but ``sha256``, as sorted JSON) and the tensors'
    names, dtypes, shapes and bytes in name order: stored in a checkpoint, it catches a
    changed byte that still parses (safetensors checks only the layout)."""
    digest = hashlib.sha256()
    header = {k: v for k, v in metadata.items() if k != "sha256"}
    digest.update(json.dumps(header, sort_keys=True).encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        digest.update(f"{len(name)}:{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """All tensors and the metadata of a DVIN checkpoint, or :class:`CheckpointError`."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if path.is_dir():
        inside = sorted(p.name for p in path.glob("*.safetensors"))
        pick = "best.safetensors" if "best.safetensors" in inside else inside[0] if inside \
            else None
        hint = (f"; it holds {', '.join(inside)}: e.g. {path / pick}" if pick else
                " (a train run's folder holds best.safetensors)")
        raise FileNotFoundError(f"no DVIN checkpoint at {path}: a folder, not a weights "
                                f"file{hint}")
    if not path.is_file():
        raise FileNotFoundError(f"no DVIN checkpoint at {path}")
    with open(path, "rb") as f:
        head = f.read(9)  # safetensors: the header's length (it fits), then its "{"
    like = head[8:9] == b"{" or (
        len(head) >= 8 and int.from_bytes(head[:8], "little") + 8 <= path.stat().st_size)
    if not like and (head[:4] == b"PK\x03\x04" or head[:1] == b"\x80"):
        # torch.save's zip, or a bare pickle (protocol 2+)
        raise CheckpointError(f"{path} is a torch/pickle file (torch.save), not a "
                              "safetensors DVIN checkpoint; pickles can run code, so it is "
                              "not read (uanet-swarm train --export writes safetensors)")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path} is not a readable safetensors file (corrupted or "
                              f"truncated?): {err}") from err
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a DVIN checkpoint (metadata format="
                              f"{metadata.get('format')!r}, expected {CHECKPOINT_FORMAT!r})")
    version = metadata.get("version")
    if version not in (CHECKPOINT_VERSION, *_LEGACY_VERSIONS):
        raise CheckpointError(f"{path}: unsupported DVIN checkpoint version {version!r} "
                              f"(expected {CHECKPOINT_VERSION} or {_LEGACY_VERSIONS})")
    if version != CHECKPOINT_VERSION:
        warnings.warn(f"{path}: a version {version} checkpoint, written before checksums, "
                      "is loaded without its SHA-256 check; save it again to add one",
                      stacklevel=3)
    else:
        stored, found = metadata.get("sha256", ""), checkpoint_digest(tensors, metadata)
        if stored != found:
            raise CheckpointError(f"{path}: SHA-256 of the contents {found[:12]}... differs "
                                  f"from the one written with them {stored[:12]!r} (the file "
                                  f"was changed or corrupted after saving)")
    return tensors, metadata


def load_checkpoint(path: str | Path) -> tuple[DVIN, dict[str, str]]:
    """A :class:`DVIN` with the checkpoint's weights, and the checkpoint metadata.

    Everything is checked (format, config, tensor names, shapes, finiteness) before the
    model is returned; a bad file raises :class:`CheckpointError` and builds nothing.
    """
    tensors, metadata = read_checkpoint(path)
    try:
        config = DVINConfig.from_dict(json.loads(metadata["dvin_config"]))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: bad or missing dvin_config metadata: {err}") from err
    model = DVIN(config)
    found = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    check_model_tensors(path, model, found)
    model.load_state_dict(found)
    model.eval()
    return model, metadata


def check_model_tensors(path: str | Path, model: DVIN, found: dict[str, torch.Tensor]) -> None:
    """Raise :class:`CheckpointError` unless ``found`` is a full, finite state of ``model``,
    each tensor of the model's own shape and dtype (float32, as :func:`save_checkpoint`
    writes it)."""
    expected = model.state_dict()
    if set(found) != set(expected):
        raise CheckpointError(f"{path}: model tensors {sorted(found)} do not match a DVIN "
                              f"with this config ({sorted(expected)})")
    for key, want in expected.items():
        if found[key].shape != want.shape:
            raise CheckpointError(f"{path}: tensor {key} has shape {tuple(found[key].shape)}, "
                                  f"expected {tuple(want.shape)}")
        if found[key].dtype != want.dtype:
            raise CheckpointError(f"{path}: tensor {key} has dtype {found[key].dtype}, "
                                  f"expected {want.dtype}")
        if not torch.isfinite(found[key]).all():
            raise CheckpointError(f"{path}: tensor {key} has non-finite values")


# --- the planner ---------------------------------------------------------------------
class DVINPolicy(Policy):
    """The running phase (Section 3.2.4): the trained DVIN picks every agent's next move.

    ``DVINPolicy()`` loads the shipped weights. One forward pass serves all live agents of
    an env (:meth:`act`) or all agents of all worlds of a :class:`World` (:meth:`act_world`).
    If the env's observation is not what the model reads (history, FNC field, look-ahead
    fields and their source), it is built from the env's current world state
    (:func:`observe_for`).

    Algorithm 1, line 12: while FNC >= threshold an agent stays, "or performs its own
    task": ``task`` is that task's planner (anything ``compare`` takes: a ``Policy``, a
    registry name or ``module:Class``, a callable), asked every step for every live agent
    so that it can keep its own state, and played by the agents while the swarm is
    connected; DVIN moves them when it is not. It matters in continuous mode (otherwise
    success ends the episode). In the registry: ``dvin-tf[task=greedy]``.
    ``keep_planning=True`` drops line 12 instead: DVIN plans at every step, connected or
    not (not the paper's; in continuous mode it keeps the swarm at the threshold longer,
    docs/dvin.md).
    """

    name = "dvin"

    def __init__(self, weights: str | Path | None = None, *, model: DVIN | None = None,
                 temperature: float | None = None, respect_action_mask: bool | None = None,
                 threads: int | None = 1, task: Any = None, keep_planning: bool = False):
        """``threads``: torch's intra-op threads for the process (``None`` leaves them).
        One thread by default: a decision for a few agents is small, and two threads
        contending with the simulator on a 2-core machine were 20x slower on average
        (83 vs 3.8 ms per decision, measured on this project's VM). ``task``: the planner
        agents follow while FNC >= threshold (None: they stay); ``keep_planning``: DVIN
        moves them then too."""
        if threads is not None and (not is_int(threads) or threads < 1):
            raise ValueError(f"invalid DVINPolicy threads={threads!r}: must be None or an "
                             "int >= 1")
        if model is not None and weights is not None:
            raise ValueError(f"DVINPolicy takes weights or a model, not both (weights="
                             f"{weights!r})")
        if model is None:
            if weights is None:
                weights = self._default_weights()
            elif not isinstance(weights, (str, Path)) or not str(weights):
                raise ValueError(f"invalid DVINPolicy weights={weights!r}: must be a path to "
                                 "a .safetensors file (None: the shipped weights)")
            model, self.metadata = load_checkpoint(weights)
        elif isinstance(model, DVIN):
            self.metadata = {}
        else:
            raise ValueError(f"invalid DVINPolicy model={model!r}: must be a policies.dvin.DVIN")
        if not isinstance(keep_planning, (bool, np.bool_)):
            raise ValueError(f"invalid DVINPolicy keep_planning={keep_planning!r}: must be "
                             "True or False")
        if keep_planning and task is not None:
            raise ValueError(f"DVINPolicy takes a task or keep_planning=True, not both (task="
                             f"{task!r}): with a task the task flies the connected steps")
        self.keep_planning = bool(keep_planning)
        self.task = None if task is None else _task_planner(task)
        if self.task is not None:  # beside the plain planner in one table
            self.name = f"{type(self).name}[task={self.task.name}]"
        elif self.keep_planning:
            self.name = f"{type(self).name}[keep_planning=true]"
        changes = {k: v for k, v in (("temperature", temperature),
                                     ("respect_action_mask", respect_action_mask))
                   if v is not None}
        self.config = DVINConfig.from_dict({**asdict(model.config), **changes})
        self._check_model(self.config, weights)  # before any process-wide setting
        self.model = model.eval()
        #: True for a model that reads the replay's future (``lookahead_source="replay"``)
        self.privileged = bool(self.config.lookahead) and self.config.lookahead_source == "replay"
        if self.task is not None:  # a task that reads the future makes the pair privileged
            self.privileged = self.privileged or bool(getattr(self.task, "privileged", False))
        if threads is not None:
            torch.set_num_threads(threads)
        self.env: Any = None  # the env of the episode, set by reset
        self._warm: set[int] = set()

    def _default_weights(self) -> Path:
        """The weights ``DVINPolicy()`` loads (read when called, so a test may patch it)."""
        return DEFAULT_WEIGHTS

    def _check_model(self, config: DVINConfig, weights: str | Path | None) -> None:
        """Raise ``CheckpointError`` unless this planner can run a model of ``config``
        (any DVIN here; subclasses narrow it)."""

    def prepare(self, env: Any) -> None:
        """The first forward at the env's grid size: it sets up torch's CPU kernels and
        compiles (or loads) the VI loops, about 0.3 s, or several with an empty numba
        cache (``reset`` does it too, if it has not run)."""
        if self.task is not None:
            self.task.prepare(env)
        g = getattr(getattr(env, "config", None), "grid_size", None)
        if g is not None and g not in self._warm:
            self._warm.add(g)
            with torch.no_grad():
                self.model(torch.zeros(1, self.config.in_channels, g, g))

    def reset(self, env: Any) -> None:
        self.env = env
        g = getattr(getattr(env, "config", None), "grid_size", None)
        if g not in self._warm:
            self.prepare(env)  # not in the first timed decision; the task's too
        if self.task is not None:
            self.task.reset(env)

    @torch.no_grad()
    def decide(self, obs: np.ndarray, fnc: np.ndarray, threshold: float,
               mask: np.ndarray | None = None,
               steps_left: np.ndarray | None = None) -> np.ndarray:
        """Run-time Algorithm 1 for ``N`` agents: obs ``(N, C, G, G)``, fnc ``(N,)``;
        ``steps_left`` ``(N,)`` cuts the time-expanded module's plan at the episode's end;
        ``mask`` ``(N, 9)``: the env's action mask (1 or True: allowed). Shapes and the
        threshold are checked first (a ``ValueError`` naming the argument)."""
        fnc, mask, steps_left = _check_decide(obs, fnc, threshold, mask, steps_left)
        if len(obs) == 0:
            return np.zeros(0, np.int64)
        x = model_input(obs, self.config, threshold)
        q = self.model.q_values(x, agent_cells(obs), steps_left)
        reached = reaches_threshold(np.asarray(fnc), threshold) & (not self.keep_planning)
        return select_actions(q, reached, self.config, mask=mask)

    @torch.no_grad()
    def value_maps(self, obs: np.ndarray, threshold: float,
                   steps_left: np.ndarray | None = None) -> np.ndarray:
        """The state value maps V ``(N, G, G)`` (Fig. 3) of observations ``(N, C, G, G)``."""
        return self.model(model_input(obs, self.config, threshold), steps_left).numpy()

    def act_world(self, world: Any) -> np.ndarray:
        """Actions ``(B, k)`` for every agent of every world (one forward pass)."""
        if self.task is not None:
            raise ValueError(f"policy {self.name!r} has a task ({self.task.name!r}), which "
                             "plays through act(observations, infos), not act_world")
        obs = observe_for(world, self.config)
        b, k = obs.shape[:2]
        fnc = np.repeat(world.fnc, k)
        mask = world.action_mask().reshape(b * k, N_ACTIONS)
        left = np.full(b * k, world.config.max_steps - world.t)
        return self.decide(obs.reshape(b * k, *obs.shape[2:]), fnc, world.config.threshold,
                           mask, left).reshape(b, k)

    def act(self, observations: Observations, infos: Infos) -> Actions:
        agents = list(observations)
        if not agents:
            return {}
        obs = np.stack([observations[a]["observation"] for a in agents])
        config = getattr(self.env, "config", None)
        if config is not None:  # the same count of channels is not enough: same meaning
            stale = any(getattr(config, k, None) != v
                        for k, v in self.config.env_settings().items())
        else:
            stale = obs.shape[1] != self.config.env_channels
        if stale:
            obs = self._observe_from_env(agents)  # not the channels this model reads
        mask = np.stack([observations[a]["action_mask"] for a in agents])
        fnc = np.array([infos[a]["fnc"] for a in agents])
        threshold = self._threshold()
        actions = self.decide(obs, fnc, threshold, mask, self._steps_left(agents, infos))
        out = {a: int(x) for a, x in zip(agents, actions)}
        if self.task is not None:  # Algorithm 1, line 12: "or perform its own task"
            own = checked_actions(self.task, observations, infos)
            for a, reached in zip(agents, reaches_threshold(fnc, threshold)):
                if reached:
                    out[a] = own[a]
        return out

    def _steps_left(self, agents: list[str], infos: Infos) -> np.ndarray | None:
        """Steps left in the env's episode (the time-expanded module's horizon): from
        ``env.world``, else the infos' ``step`` and the env's ``max_steps``; None (plan
        ``K`` steps) for an env that tells neither."""
        world = getattr(self.env, "world", None)
        if world is not None:
            return np.full(len(agents), world.config.max_steps - world.t)
        max_steps = getattr(getattr(self.env, "config", None), "max_steps", None)
        if max_steps is None or not all("step" in infos[a] for a in agents):
            return None
        return np.array([max_steps - infos[a]["step"] for a in agents])

    def _threshold(self) -> float:
        config = getattr(self.env, "config", None)
        return float((config or _DEFAULT_ENV).threshold)  # no env yet: the default scenario's

    def _observe_from_env(self, agents: list[str]) -> np.ndarray:
        env = self.env
        world = getattr(env, "world", None)
        if env is None or world is None:
            raise ValueError(f"the observations have the wrong channels for this DVIN "
                             f"(needs {self.config.env_settings()}); build the env with these "
                             f"settings or call reset(env) first")
        index = {name: i for i, name in enumerate(env.possible_agents)}
        return observe_for(world, self.config)[0, [index[a] for a in agents]]


def _task_planner(task: Any) -> Policy:
    """``DVINPolicy``'s ``task`` as a planner (:func:`policies.registry.as_planner`), or a
    ``ValueError`` naming it."""
    from policies.registry import as_planner

    try:
        return as_planner(task)
    except ValueError as err:
        raise ValueError(f"invalid DVINPolicy task={task!r}: {err}") from None


def time_expanded_prior(lookahead: int = 4, source: str = "forecast",
                        horizon: int = 20, fnc_weight: float = 0.004, history: int = 0,
                        relay_forecast: float = 0.0, forecast_hidden: int = 16) -> DVIN:
    """The time-expanded DVIN with its hand-set relay prior (``init="relay"``, no
    training; docs/dvin.md): reward maps from the present FNC field and look-ahead fields
    ``1..lookahead`` steps ahead (forecast from the past, or ``source="replay"``: the true
    future, privileged), ``horizon`` steps planned, discount 0.99. Three hidden channels,
    all of them the prior's, so the model is the same on every machine. ``history``:
    past node positions in the input (read only by a relay forecast); ``relay_forecast``:
    its weight and ``forecast_hidden`` its channels (the forecast starts untrained:
    ``policies.train.train_relay_forecast``); ``lookahead=0``: the present only."""
    steps = as_int("time_expanded_prior lookahead", lookahead, minimum=0)
    return DVIN(DVINConfig(vi_iterations=horizon, hidden_channels=3, fnc_field=True,
                           time_expanded=True, lookahead=tuple(range(1, steps + 1)),
                           lookahead_source=source, init="relay", prior_discount=0.99,
                           prior_fnc_weight=fnc_weight, history=history,
                           relay_forecast=relay_forecast, forecast_hidden=forecast_hidden))


class TimeExpandedDVINPolicy(DVINPolicy):
    """``dvin-te`` in the registry: :func:`time_expanded_prior` as a planner."""

    name = "dvin-te"

    def __init__(self, lookahead: int = 4, source: str = "forecast", horizon: int = 20,
                 fnc_weight: float = 0.004, threads: int | None = 1, task: Any = None,
                 keep_planning: bool = False):
        super().__init__(model=time_expanded_prior(lookahead, source, horizon, fnc_weight),
                         threads=threads, task=task, keep_planning=keep_planning)


FORECAST_WEIGHTS = Path(__file__).with_name("weights") / "dvin_tf.safetensors"


class ForecastDVINPolicy(DVINPolicy):
    """``dvin-tf`` in the registry: the ``dvin-te`` prior with the shipped, trained relay
    forecast (``policies/weights/dvin_tf.safetensors``; docs/dvin.md)."""

    name = "dvin-tf"

    def _default_weights(self) -> Path:
        return FORECAST_WEIGHTS

    def __init__(self, weights: str | Path | None = None, *, threads: int | None = 1,
                 task: Any = None, keep_planning: bool = False):
        super().__init__(weights, threads=threads, task=task, keep_planning=keep_planning)

    def _check_model(self, config: DVINConfig, weights: str | Path | None) -> None:
        if not (config.time_expanded and config.relay_forecast > 0):
            raise CheckpointError(f"{weights}: not a time-expanded DVIN with a relay forecast "
                                  "(dvin-tf needs time_expanded and relay_forecast > 0); "
                                  "play other DVIN weights as dvin@FILE (DVINPolicy(FILE) "
                                  "in Python)")
