"""The exhaustive method (EM): the best the agents can do, knowing the replay's future.

The paper uses EM as the upper bound of Table 1: the highest FNC an agent can reach in an
episode. Here it is exact and takes milliseconds, because the replayed nodes move
independently of the agents. With one agent, the FNC after step ``h`` with the agent at
cell ``c`` is ``fnc_field(trajectories[h])[c]``, so the search is over (step, cell) states:

* ``reach[h]``: cells the agent can be on after ``h`` crash-free king moves (stay
  included), a dilation of ``reach[h - 1]`` masked by the obstacles;
* success: the earliest ``h`` with a reachable cell of field >= threshold; the plan is a
  shortest path there (move first, then wait), and no earlier step can succeed;
* otherwise: the highest FNC reached on any step (the *peak*), and among the plans
  reaching it, the one with the highest FNC after the last step (the *final* FNC).

That is the optimum of all ``9 ** T`` action sequences under the order "success earlier,
else higher peak, else higher final FNC"; :func:`brute_force_plan` enumerates them
literally for small ``T`` and the tests check both agree.

Several agents (``n_agents = 2`` with ``agent_collision="allow"``): an exact joint search.
The agents' reachable sets are independent, so the joint states at step ``h`` are pairs
of cells from ``reach_1[h] x reach_2[h]``; the FNC of every pair is computed from the
replayed nodes' component sizes and coverage (two matrix products per step, no graph
search). Up to ``G**4`` pairs per step: about 0.1-0.5 s per episode on the default 32x32
grid. It also counts one agent *sacrificing* itself (a crash takes it out of the network,
which can lift FNC over the threshold sooner); the environment scores that a success.
Without success it maximises the peak FNC and then stays; the final FNC is not optimised.

Three or more agents, or ``agent_collision="block"``: best-response rounds (each agent in
turn gets the exact single-agent plan with the others' planned paths treated as replayed
nodes, and, under "block", their cells as forbidden). Each round never makes the plan
worse, but the joint optimum is not guaranteed: ``Plan.exact`` is False.

Continuous mode (``continuous=True``, the running phase: success does not end the
episode): the most steps that end at/above the threshold. One agent: exact, by backward
induction over (step, cell) (:func:`steps_above_plans`; the tests check it against every
action sequence). Two agents that may share a cell: exact among the plans where neither
crashes, by the same induction over pairs of cells (about 1.7 s per default episode).
Otherwise best-response rounds with that objective (each agent in turn gets the exact
one-agent plan with the others' planned paths as nodes), not guaranteed optimal
(``Plan.exact`` False).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from policies.base import Actions, Infos, Observations, WorldPolicy
from uanet_swarm.config import EnvConfig
from uanet_swarm.connectivity import LinkModel, component_labels, fnc_field
from uanet_swarm.core import (
    ACTION_DELTAS,
    FNC_EPS,
    N_ACTIONS,
    as_real,
    king_dilate,
    king_max,
    reaches_threshold,
)
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.scenario import Episode
from uanet_swarm.world import World

__all__ = ["ExhaustivePolicy", "Plan", "brute_force_plan", "fnc_fields", "is_exact",
           "optimal_action_values", "optimal_plan", "optimal_plans", "single_agent_plans",
           "steps_above_plans", "why_not_exact"]

_CHUNK = 1  # worlds per fnc_field call: its cost per world grows with the batch (cache)
#: Most (step, cell pair) entries of the exact two-agent continuous-mode table (one byte
#: each, two past 126 steps); larger grids or horizons use best-response rounds.
_PAIR_TABLE_CELLS = 200_000_000


@dataclass(frozen=True)
class Plan:
    """An action sequence and what it achieves, counted from the world's current step.

    Attributes:
        actions: int64 ``(H, k)``, one row per step; rows after a success are not needed
            (the episode ends there) and are absent, except in continuous mode, where
            every step is kept.
        success_step: steps until FNC >= threshold (1-based), or None.
        peak_fnc: highest FNC after any step of the plan.
        final_fnc: FNC after the plan's last step.
        exact: True when the plan is provably optimal (see the module docstring).
    """

    actions: np.ndarray
    success_step: int | None
    peak_fnc: float
    final_fnc: float
    exact: bool = True

    def key(self) -> tuple:
        """Sort key, smaller is better: earlier success, else higher peak, else final.

        FNC values are rounded to 9 decimals: the same network reached by different
        paths can differ in the last bits of its mean.
        """
        if self.success_step is not None:
            return (0, self.success_step, 0.0, 0.0)
        return (1, 0, -round(self.peak_fnc, 9), -round(self.final_fnc, 9))


# --- grid helpers -----------------------------------------------------------------------
def _reach_layers(start: np.ndarray, free: np.ndarray, horizon: int,
                  forbidden: np.ndarray | None = None) -> np.ndarray:
    """bool ``(B, H + 1, G, G)``: cells reachable after ``h`` crash-free moves.

    ``start`` int ``(B, 2)``; ``free`` bool ``(B, G, G)``; ``forbidden`` optional bool
    ``(B, H + 1, G, G)`` of cells that may not be entered at step ``h``.
    """
    b, g, _ = free.shape
    reach = np.zeros((b, horizon + 1, g, g), bool)
    reach[np.arange(b), 0, start[:, 0], start[:, 1]] = True
    for h in range(1, horizon + 1):
        reach[:, h] = king_dilate(reach[:, h - 1]) & free
        if forbidden is not None:  # never share a cell, so no move of anyone is cancelled
            reach[:, h] &= ~forbidden[:, h]
    return reach


def _backtrack(layers: np.ndarray, h: int, cell: tuple[int, int],
               path: list[tuple[int, int]], actions: list[int],
               stop: Callable[[int, tuple[int, int]], bool] | None = None) -> int:
    """Walk back from ``(h, cell)`` through ``layers`` (``(H + 1, G, G)``), stay first.

    Prepends cells to ``path`` and actions to ``actions``; stops at step 0, or earlier
    where ``stop(h, cell)`` is True. Returns the step it stopped at.
    """
    g = layers.shape[-1]
    r, c = cell
    while h > 0 and not (stop is not None and stop(h, (r, c))):
        for a in range(N_ACTIONS):
            pr, pc = r - int(ACTION_DELTAS[a, 0]), c - int(ACTION_DELTAS[a, 1])
            if 0 <= pr < g and 0 <= pc < g and layers[h - 1, pr, pc]:
                break
        else:  # pragma: no cover - the layers are built so a predecessor exists
            raise RuntimeError("no predecessor in the reachable set")
        actions.insert(0, a)
        path.insert(0, (pr, pc))
        r, c, h = pr, pc, h - 1
    return h


# --- one agent --------------------------------------------------------------------------
def single_agent_plans(fields: np.ndarray, free: np.ndarray, start: np.ndarray,
                       threshold: float, forbidden: np.ndarray | None = None) -> list[Plan]:
    """Exact plans for B worlds; ``fields`` ``(B, H, G, G)`` is the FNC after steps 1..H."""
    b, horizon, g, _ = fields.shape
    if horizon == 0:
        return [Plan(np.zeros((0, 1), np.int64), None, float("nan"), float("nan"))] * b
    reach = _reach_layers(start, free, horizon, forbidden)
    masked = np.where(reach[:, 1:], fields, -np.inf)  # (B, H, G, G)
    ok = np.asarray(reaches_threshold(masked, threshold).reshape(b, horizon, -1).any(axis=2))
    plans = []
    for w in range(b):
        steps = np.flatnonzero(ok[w])
        if steps.size:
            h = int(steps[0]) + 1
            cell = divmod(int(np.argmax(masked[w, h - 1])), g)
            path, actions = [cell], list[int]()
            _backtrack(reach[w], h, cell, path, actions)
            fnc = [fields[w, s, r, c] for s, (r, c) in enumerate(path[1:])]
            plans.append(Plan(np.array(actions, np.int64)[:, None], h, float(max(fnc)),
                              float(fnc[-1])))
            continue
        plans.append(_best_peak_plan(fields[w], masked[w], reach[w], free[w],
                                     None if forbidden is None else forbidden[w]))
    return plans


def steps_above_plans(fields: np.ndarray, free: np.ndarray, start: np.ndarray,
                      threshold: float, forbidden: np.ndarray | None = None) -> list[Plan]:
    """Continuous mode: for B worlds, the plan with the most steps that end with FNC >=
    threshold; ``fields`` ``(B, H, G, G)`` is the FNC after steps 1..H.

    ``A_h(c)``, the most such steps from step ``h + 1`` on for an agent that ends step
    ``h + 1`` on ``c``, is ``hit_h(c) + max A_{h+1}`` over the king neighbours of ``c``
    (stay included; obstacles and the map's edge excluded), from ``A_H = 0``. The plan
    takes, step by step, the move to the neighbour of highest ``A`` (stay first, then the
    lowest action, among equals), for all H steps: nothing ends at the threshold here.
    ``forbidden`` optional bool ``(B, H + 1, G, G)``: cells that may not be entered at
    step ``h`` (as :func:`single_agent_plans`)."""
    b, horizon, g, _ = fields.shape
    if horizon == 0:
        return [Plan(np.zeros((0, 1), np.int64), None, float("nan"), float("nan"))] * b
    hit = np.asarray(reaches_threshold(fields, threshold))
    best = np.empty((b, horizon, g, g))
    later = np.zeros((b, g, g))
    for h in range(horizon - 1, -1, -1):
        allowed = free if forbidden is None else free & ~forbidden[:, h + 1]
        best[:, h] = np.where(allowed, hit[:, h] + later, -np.inf)
        later = king_max(best[:, h])
    plans = []
    for w in range(b):
        cell, actions, fnc, first = np.asarray(start[w]), [], [], None
        for h in range(horizon):
            target = cell + ACTION_DELTAS
            inside = np.all((target >= 0) & (target < g), axis=1)
            value = np.full(N_ACTIONS, -np.inf)
            value[inside] = best[w, h, target[inside, 0], target[inside, 1]]
            a = int(np.argmax(value))  # the first of the best: stay (0) first
            cell = target[a]
            actions.append(a)
            fnc.append(float(fields[w, h, cell[0], cell[1]]))
            if first is None and hit[w, h, cell[0], cell[1]]:
                first = h + 1
        plans.append(Plan(np.array(actions, np.int64)[:, None], first, max(fnc), fnc[-1]))
    return plans


def _best_peak_plan(field: np.ndarray, masked: np.ndarray, reach: np.ndarray,
                    free: np.ndarray, forbidden: np.ndarray | None) -> Plan:
    """No success: highest peak FNC, then highest final FNC among plans reaching it."""
    horizon, g, _ = field.shape
    peak = float(masked.max())
    at_peak = masked >= peak - FNC_EPS  # (H, G, G) reachable states at the peak
    after = np.zeros((horizon + 1, g, g), bool)  # states reachable after a peak state
    for h in range(1, horizon + 1):
        after[h] = king_dilate(after[h - 1]) & free | at_peak[h - 1]
        if forbidden is not None:
            after[h] &= ~forbidden[h] | at_peak[h - 1]
    final_masked = np.where(after[horizon], field[horizon - 1], -np.inf)
    cell = divmod(int(np.argmax(final_masked)), g)
    path, actions = [cell], list[int]()
    h = _backtrack(after, horizon, cell, path, actions,
                   stop=lambda s, rc: bool(at_peak[s - 1, rc[0], rc[1]]))
    _backtrack(reach, h, path[0], path, actions)
    fnc = [field[s, r, c] for s, (r, c) in enumerate(path[1:])]
    return Plan(np.array(actions, np.int64)[:, None], None, float(max(fnc)), float(fnc[-1]))


def fnc_fields(others: np.ndarray, links: LinkModel, grid_size: int) -> np.ndarray:
    """FNC field after each step: ``others`` ``(B, H, m, 2)`` -> ``(B, H, G, G)``."""
    b, horizon, m, _ = others.shape
    if horizon == 0:
        return np.zeros((b, 0, grid_size, grid_size))
    flat = fnc_field(others.reshape(b * horizon, m, 2), links, grid_size)
    return flat.reshape(b, horizon, grid_size, grid_size)


# --- two agents, exact ------------------------------------------------------------------
def _coverage(positions: np.ndarray, links: LinkModel,
              grid_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Component sizes ``s`` ``(n_comp,)`` of the nodes and coverage ``(n_comp, G*G)``."""
    m = positions.shape[0]
    cells = np.stack(np.divmod(np.arange(grid_size * grid_size), grid_size), axis=1)
    if m == 0:
        return np.zeros(0), np.zeros((0, cells.shape[0])), cells
    lab = component_labels(positions[None].astype(np.int32), links)[0]
    _, comp = np.unique(lab, return_inverse=True)
    sizes = np.bincount(comp).astype(np.float64)
    d = positions[:, None, :].astype(np.int32) - cells[None]
    in_range = links.linked((d * d).sum(axis=-1))  # (m, G*G)
    cover = np.zeros((sizes.size, cells.shape[0]), bool)
    np.logical_or.at(cover, comp, in_range)
    return sizes, cover.astype(np.float64), cells


def _pair_fnc(positions: np.ndarray, links: LinkModel, grid_size: int,
              cells1: np.ndarray, cells2: np.ndarray) -> np.ndarray:
    """FNC ``(|cells1|, |cells2|)`` with two relays at every pair of flat cells.

    Relay 1 joins the components it covers (set A), relay 2 those of set B. If the relays
    are linked, or A and B share a component, everything becomes one component of size
    ``2 + sum(A | B)``; otherwise two, of sizes ``1 + sum(A)`` and ``1 + sum(B)``.
    """
    m = positions.shape[0]
    s, cover, cells = _coverage(positions, links, grid_size)
    q = s * (s - 1)
    base = q.sum()
    a, bm = cover[:, cells1].T, cover[:, cells2].T  # (n1, nc), (n2, nc)
    sum1, sum2 = a @ s, bm @ s
    pair1, pair2 = a @ q, bm @ q
    inter_s = (a * s) @ bm.T
    inter_q = (a * q) @ bm.T
    d = cells[cells1][:, None, :] - cells[cells2][None, :, :]
    joint = links.linked((d * d).sum(axis=-1)) | (inter_s > 0)
    size = 2 + sum1[:, None] + sum2[None, :] - inter_s
    merged = base - (pair1[:, None] + pair2[None, :] - inter_q) + size * (size - 1)
    s1, s2 = 1 + sum1[:, None], 1 + sum2[None, :]
    apart = base - pair1[:, None] - pair2[None, :] + s1 * (s1 - 1) + s2 * (s2 - 1)
    return np.where(joint, merged, apart) / ((m + 2) * (m + 1))


def _crash_step(reach: np.ndarray, free: np.ndarray) -> tuple[int, tuple[int, int], int]:
    """Earliest step an agent can crash: (step, cell it leaves from, action), or (0, ...)."""
    horizon_plus, g, _ = reach.shape
    padded = np.zeros((g + 2, g + 2), bool)
    padded[1:-1, 1:-1] = free
    for h in range(1, horizon_plus):
        for r, c in zip(*np.nonzero(reach[h - 1])):
            for a in range(1, N_ACTIONS):
                if not padded[r + 1 + ACTION_DELTAS[a, 0], c + 1 + ACTION_DELTAS[a, 1]]:
                    return h, (int(r), int(c)), a
    return 0, (0, 0), 0


def _two_agent_plan(world: World, w: int) -> Plan:
    cfg, t0 = world.config, world.t
    horizon = cfg.max_steps - t0
    g, links, thr = cfg.grid_size, cfg.link_model, cfg.threshold
    replay = world.trajectories[w, t0 + 1:]  # (H, m, 2)
    free = ~world.obstacles[w]
    starts = world.agent_pos[w].astype(np.int64)
    reach = _reach_layers(starts, np.broadcast_to(free, (2, g, g)), horizon)
    solo = fnc_fields(replay[None], links, g)[0]  # (H, G, G) with the other agent crashed
    crash = [_crash_step(reach[j], free) for j in range(2)]

    # each agent's target cell at step h (None: it crashes on the way)
    best: tuple[int, list[int | None]] | None = None  # (h, targets)
    peak_best: tuple[float, int, list[int | None]] | None = None
    for h in range(1, horizon + 1):
        c1, c2 = np.flatnonzero(reach[0, h]), np.flatnonzero(reach[1, h])
        pair = _pair_fnc(replay[h - 1], links, g, c1, c2)
        i1, i2 = np.unravel_index(int(np.argmax(pair)), pair.shape)
        value = float(pair[i1, i2])
        if peak_best is None or value > peak_best[0] + FNC_EPS:
            peak_best = (value, h, [int(c1[i1]), int(c2[i2])])
        if reaches_threshold(value, thr):
            best = (h, [int(c1[i1]), int(c2[i2])])
            break
        for j in range(2):  # agent j crashed at or before step h; agent 1 - j survives
            step, _, _ = crash[j]
            if step == 0 or step > h:
                continue
            i = 1 - j
            masked = np.where(reach[i, h], solo[h - 1], -np.inf)
            cell = int(np.argmax(masked))
            if peak_best is None or masked.flat[cell] > peak_best[0] + FNC_EPS:
                peak_best = (float(masked.flat[cell]), h, _survivor(i, j, cell))
            if reaches_threshold(masked.flat[cell], thr):
                best = (h, _survivor(i, j, cell))
                break
        if best is not None:
            break
    if best is not None:
        h, targets = best
        success = h
    else:
        assert peak_best is not None  # set at step 1
        _, h, targets = peak_best
        success = None
    actions = np.zeros((h if success else horizon, 2), np.int64)
    for j, target in enumerate(targets):
        if target is None:  # agent j is sacrificed: go to its crash cell, then crash
            step, leave, a = crash[j]
            path, acts = [leave], [a]
            _backtrack(reach[j], step - 1, leave, path, acts)
            actions[:step, j] = acts
        else:
            path, acts = [divmod(target, g)], list[int]()
            _backtrack(reach[j], h, path[0], path, acts)
            actions[:h, j] = acts
    return _evaluate(world, w, actions, exact=True)[0]


def _survivor(i: int, j: int, cell: int) -> list[int | None]:
    """Targets of a two-agent plan where agent ``j`` crashes and ``i`` goes to ``cell``."""
    targets: list[int | None] = [None, None]
    targets[i] = cell
    return targets


# --- many agents: best-response rounds --------------------------------------------------
def _best_response_plan(world: World, w: int, rounds: int = 3) -> Plan:
    """Each live agent in turn gets the exact one-agent plan with the others' planned
    paths as nodes (under "block", their cells forbidden), kept when the joint plan gets
    better: earlier success, else higher peak (:meth:`Plan.key`), or in continuous mode
    more steps at the threshold."""
    cfg, t0 = world.config, world.t
    horizon = cfg.max_steps - t0
    g, k = cfg.grid_size, cfg.n_agents
    alive = world.alive[w]
    free = ~world.obstacles[w]
    replay = world.trajectories[w, t0:]  # (H + 1, m, 2)
    paths = np.repeat(world.agent_pos[w][None], horizon + 1, axis=0).astype(np.int64)
    actions = np.zeros((horizon, k), np.int64)
    planner = steps_above_plans if cfg.continuous else single_agent_plans

    def judged(trial: np.ndarray) -> tuple[Plan, tuple]:
        plan, count = _evaluate(world, w, trial, exact=False)
        return plan, (-count,) if cfg.continuous else plan.key()

    best, best_key = judged(actions)
    for _ in range(rounds):
        improved = False
        for i in np.flatnonzero(alive):
            others = [j for j in np.flatnonzero(alive) if j != i]
            nodes = np.concatenate([paths[:, others], replay], axis=1)  # (H + 1, n', 2)
            forbidden = None
            if cfg.agent_collision == "block" and others:
                forbidden = np.zeros((1, horizon + 1, g, g), bool)
                for j in others:
                    forbidden[0, np.arange(horizon + 1), paths[:, j, 0], paths[:, j, 1]] = True
            field = fnc_fields(nodes[None, 1:], cfg.link_model, g)
            plan = planner(field, free[None], paths[0, i][None], cfg.threshold, forbidden)[0]
            trial = actions.copy()
            trial[:, i] = 0
            trial[:len(plan.actions), i] = plan.actions[:, 0]
            result, key = judged(trial)
            if key < best_key:
                best, best_key, actions, improved = result, key, trial, True
                paths[:, i] = paths[0, i] + np.cumsum(
                    np.concatenate([[[0, 0]], ACTION_DELTAS[trial[:, i]]]), axis=0)
        if not improved:
            break
    return best


def _two_agent_steps_above_plan(world: World, w: int) -> Plan:
    """Continuous mode, two agents, ``agent_collision="allow"``: the plan with the most
    steps at the threshold among those where neither agent crashes, exact. Backward
    induction over pairs of cells, ``A_h(c1, c2) = hit_h(c1, c2) + max A_{h+1}`` over both
    agents' king neighbours (the max splits: agent 2's neighbours, then agent 1's), with
    ``hit`` from :func:`_pair_fnc`; then the best joint move step by step."""
    cfg, t0 = world.config, world.t
    horizon, g = cfg.max_steps - t0, cfg.grid_size
    replay = world.trajectories[w, t0 + 1:]  # (H, m, 2)
    free = ~world.obstacles[w]
    cells = np.arange(g * g)
    valid = free.ravel()[:, None] & free.ravel()[None, :]  # (G*G, G*G)
    dtype = np.int8 if horizon < 127 else np.int16
    best = np.empty((horizon, g * g, g * g), dtype)  # -1: a cell no agent may be on
    later = np.zeros((g * g, g * g), dtype)
    for h in range(horizon - 1, -1, -1):
        hit = np.asarray(reaches_threshold(_pair_fnc(replay[h], cfg.link_model, g, cells,
                                                     cells), cfg.threshold))
        best[h] = np.where(valid, hit + later, -1)
        later = _pair_dilate(best[h], g)
    actions = np.zeros((horizon, 2), np.int64)
    pos = world.agent_pos[w].astype(np.int64)
    moves = np.array([(a1, a2) for a1 in range(N_ACTIONS) for a2 in range(N_ACTIONS)])
    for h in range(horizon):
        t1, t2 = pos[0] + ACTION_DELTAS[moves[:, 0]], pos[1] + ACTION_DELTAS[moves[:, 1]]
        inside = np.all((t1 >= 0) & (t1 < g) & (t2 >= 0) & (t2 < g), axis=1)
        value = np.full(len(moves), -2)
        value[inside] = best[h, t1[inside, 0] * g + t1[inside, 1],
                             t2[inside, 0] * g + t2[inside, 1]]
        a = int(np.argmax(value))  # the first of the best: both stay first
        actions[h] = moves[a]
        pos = np.stack([t1[a], t2[a]])
    return _evaluate(world, w, actions, exact=True)[0]


def _pair_dilate(values: np.ndarray, g: int) -> np.ndarray:
    """``(G*G, G*G)`` -> the max over both agents' king moves (stay included) from each
    pair of cells, within the map: agent 2's neighbours, then agent 1's."""
    v = king_max(values.reshape(g, g, g, g))  # agent 2's cell: the last two axes
    v = np.moveaxis(king_max(np.moveaxis(v, (0, 1), (2, 3))), (2, 3), (0, 1))
    return v.reshape(g * g, g * g)


# --- checking a plan by simulation ------------------------------------------------------
def _evaluate(world: World, w: int, actions: np.ndarray, exact: bool) -> tuple[Plan, int]:
    """Replay ``actions`` in a copy of world ``w``: what they achieve, and their steps at
    the threshold. The plan ends at its success, except in continuous mode, where every
    row is kept and its success is the first of its own steps at the threshold (the
    world's ``success`` may be set by an earlier one)."""
    continuous = world.config.continuous
    sim = world.clone()
    peak, final, success = -np.inf, float(sim.fnc[w]), None
    used = 0
    for row in actions:
        if sim.done[w]:
            break
        full = np.zeros((sim.batch_size, sim.config.n_agents), np.int64)
        full[w] = row
        before = int(sim.steps_above[w])
        sim.step(full)
        used += 1
        if sim.alive[w].any():
            peak = max(peak, float(sim.fnc[w]))
            final = float(sim.fnc[w])
        reached = sim.steps_above[w] > before if continuous else sim.success[w]
        if reached and success is None:
            success = used
    if success is not None and not continuous:
        actions = actions[:success]
    count = int(sim.steps_above[w]) - int(world.steps_above[w])
    return Plan(np.asarray(actions, np.int64), success, float(peak), final, exact), count


# --- public entry points ----------------------------------------------------------------
def is_exact(config: EnvConfig) -> bool:
    """Whether :func:`optimal_plans` finds the joint optimum in ``config``'s scenario: one
    agent, or two that may share a cell (in continuous mode among the plans where neither
    crashes, while its pair table fits); otherwise it plans by best-response rounds
    (:func:`why_not_exact` says why)."""
    return why_not_exact(config) is None


def why_not_exact(config: EnvConfig) -> str | None:
    """None where :func:`optimal_plans` finds the joint optimum in ``config``'s scenario,
    else why it plans by best-response rounds there: ``"n_agents=3"``,
    ``"agent_collision='block'"`` or the two-agent continuous-mode pair table's size."""
    k = config.n_agents
    if k == 1:
        return None
    if k > 2:
        return f"n_agents={k}"
    if config.agent_collision != "allow":
        return f"agent_collision={config.agent_collision!r}"
    if config.continuous and config.grid_size ** 4 * config.max_steps > _PAIR_TABLE_CELLS:
        return f"a {config.grid_size}-grid x {config.max_steps}-step pair table too large"
    return None


def optimal_plans(world: World) -> list[Plan]:
    """The EM plan of every world of ``world`` from its current step (worlds batched).

    One agent: exact, the FNC fields computed world by world (``_CHUNK``). Two agents with
    ``agent_collision="allow"``: exact joint search, world by world. Otherwise:
    best-response rounds (``exact=False``). Continuous mode: the plan of most steps at the
    threshold, exact for one agent (:func:`steps_above_plans`) and for two that may share
    a cell (among plans where neither crashes; a table of ``G**4`` cell pairs per step, up
    to ``_PAIR_TABLE_CELLS`` entries), else best-response rounds on that objective. Ended
    worlds get an empty plan.
    """
    cfg = world.config
    b, k, t0 = world.batch_size, cfg.n_agents, world.t
    horizon = cfg.max_steps - t0
    empty = Plan(np.zeros((0, k), np.int64), None, float("nan"), float("nan"))
    plans: list[Plan] = [empty] * b
    running = np.flatnonzero(~world.done & world.alive.any(axis=1))
    if running.size == 0 or horizon <= 0:
        return plans
    if k == 1:
        for part in np.array_split(running, -(-running.size // _CHUNK)):
            fields = fnc_fields(world.trajectories[part, t0 + 1:], cfg.link_model, cfg.grid_size)
            planner = steps_above_plans if cfg.continuous else single_agent_plans
            found = planner(fields, ~world.obstacles[part],
                            world.agent_pos[part, 0].astype(np.int64), cfg.threshold)
            for w, plan in zip(part, found):
                plans[w] = plan
        return plans
    for w in map(int, running):
        pair = k == 2 and cfg.agent_collision == "allow" and world.alive[w].all()
        if pair and not cfg.continuous:
            plans[w] = _two_agent_plan(world, w)
        elif pair and cfg.grid_size ** 4 * horizon <= _PAIR_TABLE_CELLS:
            plans[w] = _two_agent_steps_above_plan(world, w)
        else:
            plans[w] = _best_response_plan(world, w)
    return plans


def success_maps(world: World) -> np.ndarray:
    """bool ``(B, H, G, G)``: where one agent arriving after step ``world.t + h + 1`` would
    reach the threshold, the replayed nodes where the replay puts them (privileged)."""
    cfg = world.config
    future = world.trajectories[:, world.t + 1:]
    return np.concatenate([  # a world at a time (see _CHUNK)
        reaches_threshold(fnc_fields(future[w:w + _CHUNK], cfg.link_model, cfg.grid_size),
                          cfg.threshold)
        for w in range(0, world.batch_size, _CHUNK)])


def optimal_action_values(world: World, gamma: float) -> np.ndarray:
    """The EM's search as backward induction: ``Q*_h(c, a)`` float32 ``(B, H, 9, G, G)``.

    The return (Eq. 12's ``R_t``, the env's rewards, discount ``gamma``) of taking action
    ``a`` at cell ``c`` after ``world.t + h`` steps and playing optimally from then on,
    knowing the replay's future: time-expanded value iteration from ``V_H = 0``. A move
    onto an obstacle or off the map earns the crash reward and ends the episode; arriving
    where the field reaches the threshold earns the success reward and ends it (in
    continuous mode it goes on: ``reward_success + gamma V_{h+1}``); otherwise the step
    reward and ``gamma V_{h+1}``.

    One agent only: with more, the others' future cells depend on their policy. Unlike
    the EM's plan (earliest success, else highest peak FNC), this maximises the return,
    so where the step rewards of a whole failed episode add up to less than the crash
    reward (the default rewards with ``gamma = 0.99`` and ``max_steps >= 23``), crashing
    is the optimum of a hopeless episode. With the defaults (20 steps: -0.91 against -1)
    it never is, and ``max_a Q*_0(start, a)`` is the return of the EM's plan.

    ``gamma`` must be a number in [0, 1] (0: only the next reward counts; 1: none is
    discounted, finite as the horizon is), as ``TrainConfig.gamma``.
    """
    gamma = as_real("optimal_action_values gamma", gamma, 0.0, 1.0)
    cfg = world.config
    if cfg.n_agents != 1:
        raise ValueError(f"optimal_action_values needs n_agents=1, got {cfg.n_agents}")
    b, g, t0 = world.batch_size, cfg.grid_size, world.t
    horizon = cfg.max_steps - t0
    success = success_maps(world)
    free = ~world.obstacles
    q = np.empty((b, horizon, N_ACTIONS, g, g), np.float32)
    value = np.zeros((b, g, g))
    padded = np.full((b, g + 2, g + 2), cfg.reward_crash)  # off the map: a crash
    for h in range(horizon - 1, -1, -1):
        if cfg.continuous:  # success pays every step above the threshold, nothing ends
            arrive = np.where(success[:, h], cfg.reward_success, cfg.reward_step)
            arrive += gamma * value
        else:
            arrive = np.where(success[:, h], cfg.reward_success,
                              cfg.reward_step + gamma * value)
        padded[:, 1:-1, 1:-1] = np.where(free, arrive, cfg.reward_crash)
        for a, (dr, dc) in enumerate(ACTION_DELTAS):
            q[:, h, a] = padded[:, 1 + dr:1 + dr + g, 1 + dc:1 + dc + g]
        value = q[:, h].max(axis=1)
    return q


def optimal_plan(config: EnvConfig, episode: Episode) -> Plan:
    """The EM plan of one episode from its start."""
    return optimal_plans(World(config, [episode]))[0]


def brute_force_plan(config: EnvConfig, episode: Episode, max_sequences: int = 600_000,
                     chunk: int = 8192) -> Plan:
    """The best of all ``9 ** (max_steps * n_agents)`` action sequences, simulated literally.

    Same order as :meth:`Plan.key`. Sequences that lose every agent are discarded. For
    checking :func:`optimal_plan` on small episodes only.
    """
    from baselines.nsga2 import rollout  # the batched rollout NSGA-II evaluates with

    k, horizon = config.n_agents, config.max_steps
    n_var = k * horizon
    total = N_ACTIONS ** n_var
    if total > max_sequences:
        raise ValueError(f"{total} sequences exceed max_sequences={max_sequences}")
    best: Plan | None = None
    codes = itertools.product(range(N_ACTIONS), repeat=n_var)
    while True:
        batch = np.array(list(itertools.islice(codes, chunk)), np.int64)
        if batch.size == 0:
            break
        seqs = batch.reshape(-1, horizon, k)
        done = rollout(config, episode, seqs)
        for i in np.flatnonzero(done.crashes < k):  # an agent is left
            first = int(done.steps[i]) if done.steps[i] <= horizon else None
            plan = Plan(seqs[i, :first or horizon], first, float(done.peak[i]),
                        float(done.final[i]))
            if best is None or plan.key() < best.key():
                best = plan
    if best is None:
        raise ValueError("every action sequence crashes")
    return best


class ExhaustivePolicy(WorldPolicy):
    """Plays the EM plan, computed at ``reset`` from the replay's future (privileged)."""

    name = "exhaustive"
    privileged = True

    def __init__(self) -> None:
        self._plan: Plan | None = None
        self._t0 = 0

    def reset(self, env: UanetParallelEnv) -> None:
        super().reset(env)
        self._t0 = self.world.t
        self._plan = optimal_plans(self.world)[0]

    @property
    def plan(self) -> Plan | None:
        return self._plan

    def act(self, observations: Observations, infos: Infos) -> Actions:
        h = self.world.t - self._t0  # before reset(env): WorldPolicy's RuntimeError
        plan = self._plan
        assert plan is not None  # made by reset, with the env that self.world reads
        row = plan.actions[h] if h < len(plan.actions) else None
        return {a: 0 if row is None else int(row[self._index[a]]) for a in observations}
