"""NSGA-II (Deb et al., 2002) over action sequences, with pymoo doing the optimisation.

:class:`ConnectivityProblem` is a thin pymoo ``Problem`` over the simulator:

* variables: every agent's action at every step, integers 0-8 (``x[h * k + i]``);
* objectives (minimised): ``-max_h discount**(h-1) * FNC_h`` (the best FNC reached) and
  the steps to reach the threshold (``H + 1`` when it is never reached); in continuous
  mode, where an episode is judged by how many of its steps end at the threshold, minus
  that count instead of the steps to the first;
* constraint: the number of agents that crash must be 0 (pymoo's ``G <= 0``). The
  exhaustive method also searches plans that sacrifice an agent (a crash takes it out of
  the network); NSGA-II does not.

The whole population is evaluated at once: one batched :class:`World` holding
``pop_size`` copies of the episode, stepped ``H`` times. The chosen plan is the best
feasible member of the final population: earliest success (in continuous mode: most
steps at the threshold), then highest FNC reached, then highest FNC at the end (as the
exhaustive method breaks its ties).

Two modes:

* open loop (default, ``privileged``): one optimisation at ``reset`` over the whole
  episode with the replay's future known, as the paper's NSGA-II baseline must have had
  (it optimises a path offline). Defaults ``pop_size=48``, ``n_gen=30``: 0.3-0.5 s per
  default episode on one core of our 2-core machine (docs/baselines.md).
* receding horizon (``receding=True``): re-plans every step over ``horizon`` steps with
  only what is known then: the nodes' current cells, extrapolated at their mean velocity
  over the last 4 steps (``uanet_swarm.mobility.forecast``, as ``fnc-predict``).
  Defaults ``pop_size=12``, ``n_gen=8``, ``horizon=6``.

The initial population is random plus one "always stay" member (always crash-free), so
the feasible set is never empty. Seeds are derived from ``(seed, episode seed, step)``:
the same seed gives the same plan whatever order the episodes run in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.core.problem import Problem
from pymoo.operators.crossover.sbx import SBX
from pymoo.operators.mutation.pm import PM
from pymoo.operators.repair.rounding import RoundingRepair
from pymoo.optimize import minimize

from policies.base import Actions, Infos, Observations, WorldPolicy
from uanet_swarm.config import EnvConfig
from uanet_swarm.core import N_ACTIONS, STAY, as_bool, as_int, as_real
from uanet_swarm.env import UanetParallelEnv
from uanet_swarm.mobility import MobilityEpisode
from uanet_swarm.mobility.forecast import forecast
from uanet_swarm.scenario import Episode
from uanet_swarm.world import World

__all__ = ["ConnectivityProblem", "NSGA2Policy", "Rollouts", "best_member", "nsga2_plan",
           "nsga2_population", "rollout"]


@dataclass(frozen=True)
class Rollouts:
    """What each of P action sequences achieves (arrays ``(P,)``)."""

    peak: np.ndarray  # best (discounted) FNC after any step with an agent alive
    final: np.ndarray  # FNC after the last such step (0 if none)
    steps: np.ndarray  # steps to reach the threshold; H + 1 if never
    crashes: np.ndarray  # agents lost
    above: np.ndarray  # steps that ended at/above the threshold (World.steps_above)


def rollout(config: EnvConfig, episode: Episode, actions: np.ndarray,
            discount: float = 1.0) -> Rollouts:
    """Play ``actions`` int ``(P, H, k)`` in P copies of ``episode``, all at once."""
    pop, horizon, k = actions.shape
    world = World(config, [episode] * pop)
    peak, final = np.zeros(pop), np.zeros(pop)
    steps = np.full(pop, horizon + 1)
    for h in range(horizon):
        running = ~world.done
        world.step(actions[:, h])
        counted = running & world.alive.any(axis=1)
        peak = np.where(counted, np.maximum(peak, discount ** h * world.fnc), peak)
        final = np.where(counted, world.fnc, final)
        steps = np.where((steps > horizon) & world.success, h + 1, steps)
        if world.done.all():
            break
    return Rollouts(peak, final, steps, (~world.alive).sum(axis=1), world.steps_above.copy())


class ConnectivityProblem(Problem):
    """Maximise the FNC reached, minimise the steps to the threshold (continuous mode:
    maximise the steps at it), never crash."""

    def __init__(self, config: EnvConfig, episode: Episode, discount: float = 1.0):
        self.config, self.episode, self.discount = config, episode, discount
        self.horizon, self.k = config.max_steps, config.n_agents
        super().__init__(n_var=self.horizon * self.k, n_obj=2, n_ieq_constr=1, xl=0,
                         xu=N_ACTIONS - 1, vtype=int)

    def _evaluate(self, x: np.ndarray, out: dict[str, Any], *args: Any, **kwargs: Any) -> None:
        actions = np.rint(x).astype(np.int64).reshape(-1, self.horizon, self.k)
        result = rollout(self.config, self.episode, actions, self.discount)
        timing = -result.above if self.config.continuous else result.steps
        out["F"] = np.column_stack([-result.peak, timing.astype(np.float64)])
        out["G"] = result.crashes[:, None].astype(np.float64)
        out["final"] = result.final  # kept on the population for the tie-break


def _check_search(what: str, pop_size: Any, n_gen: Any, seed: Any,
                 discount: Any) -> tuple[int, int, int, float]:
    """``(pop_size, n_gen, seed, discount)`` checked (ints >= 2, >= 1, >= 0; a number in
    [0, 1]), or a ``ValueError`` naming ``what`` (the caller), the argument and value."""
    return (as_int(f"{what} pop_size", pop_size, minimum=2),
            as_int(f"{what} n_gen", n_gen, minimum=1),
            as_int(f"{what} seed", seed, minimum=0),
            as_real(f"{what} discount", discount, 0.0, 1.0))


def nsga2_population(config: EnvConfig, episode: Episode, pop_size: int = 48,
                     n_gen: int = 30, seed: int = 0, discount: float = 1.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """NSGA-II's final population for ``episode`` from its start: plans int
    ``(P, H, k)``, their objectives ``F`` ``(P, 2)``, crash counts ``(P,)`` and final
    FNC ``(P,)`` (:attr:`Rollouts.final`, from the same evaluation).

    ``pop_size`` >= 2, ``n_gen`` >= 1, ``seed`` >= 0 (ints) and ``discount`` in [0, 1]
    are checked first, as by :class:`NSGA2Policy`."""
    pop_size, n_gen, seed, discount = _check_search("nsga2_plan", pop_size, n_gen, seed,
                                                   discount)
    problem = ConnectivityProblem(config, episode, discount)
    rng = np.random.default_rng(seed)
    initial = rng.integers(0, N_ACTIONS, (pop_size, problem.n_var)).astype(np.float64)
    initial[0] = STAY
    algorithm = NSGA2(
        pop_size=pop_size,
        sampling=initial,
        crossover=SBX(prob=0.9, eta=15, vtype=float, repair=RoundingRepair()),
        mutation=PM(eta=20, vtype=float, repair=RoundingRepair()),
        eliminate_duplicates=True,
    )
    result = minimize(problem, algorithm, ("n_gen", n_gen), seed=int(seed), verbose=False)
    x, f, g, final = (result.pop.get(key) for key in ("X", "F", "G", "final"))
    plans = np.rint(x).astype(np.int64).reshape(-1, problem.horizon, problem.k)
    return plans, f, g[:, 0], np.asarray(final, np.float64)


def best_member(objectives: np.ndarray, crashes: np.ndarray, final: np.ndarray) -> int:
    """The chosen member: crash-free first, then the timing objective (earliest success,
    or most steps at the threshold), then the highest FNC reached, then the highest final
    FNC (``final``, as the exhaustive method breaks ties; not an objective)."""
    return int(np.lexsort((-final, objectives[:, 0], objectives[:, 1], crashes > 0))[0])


def nsga2_plan(config: EnvConfig, episode: Episode, pop_size: int = 48, n_gen: int = 30,
               seed: int = 0, discount: float = 1.0) -> np.ndarray:
    """The best action sequence ``(H, k)`` NSGA-II finds for ``episode`` from its start
    (:func:`nsga2_population`, then :func:`best_member`)."""
    plans, f, crashes, final = nsga2_population(config, episode, pop_size, n_gen, seed,
                                                discount)
    if not (crashes <= 0).any():  # pragma: no cover - "stay" is feasible, elitism keeps it
        return np.zeros(plans.shape[1:], np.int64)
    return plans[best_member(f, crashes, final)]


def _sub_episode(world: World, positions: np.ndarray) -> tuple[EnvConfig, Episode]:
    """The rest of world 0 as a fresh episode: replay ``positions`` ``(H + 1, m, 2)``.

    Crashed agents are dropped (they are out of the network), so the live agents are the
    new episode's agents, in order.
    """
    cfg = world.config
    alive = world.alive[0]
    sub = cfg.replace(max_steps=positions.shape[0] - 1, n_agents=int(alive.sum()),
                      n_nodes=cfg.n_nodes - int((~alive).sum()))
    mobility = MobilityEpisode(positions.astype(np.int16),
                               np.zeros(positions.shape[1], np.int8))
    episode = Episode(world.episodes[0].seed, mobility, world.obstacles[0],
                      world.agent_pos[0, alive].astype(np.int16), float(world.fnc[0]))
    return sub, episode


def _predict(world: World, horizon: int) -> np.ndarray:
    """Rows ``t..t + horizon`` ``(horizon + 1, m, 2)``: now, then the constant-velocity
    forecast of ``fnc-predict`` (``uanet_swarm.mobility.forecast``) from the past only."""
    t, g = world.t, world.config.grid_size
    ahead = forecast(world.trajectories[0, :t + 1], horizon, g, world.max_speed)
    return np.concatenate([world.trajectories[0, t:t + 1], ahead])


class NSGA2Policy(WorldPolicy):
    """NSGA-II planner; see the module docstring for the two modes and their defaults."""

    name = "nsga2"

    def __init__(self, pop_size: int | None = None, n_gen: int | None = None,
                 receding: bool = False, horizon: int = 6, seed: int = 0,
                 discount: float = 1.0):
        self.receding = as_bool("NSGA2Policy receding", receding)
        self.pop_size, self.n_gen, self.seed, self.discount = _check_search(
            "NSGA2Policy",
            pop_size if pop_size is not None else (12 if receding else 48),
            n_gen if n_gen is not None else (8 if receding else 30), seed, discount)
        self.horizon = as_int("NSGA2Policy horizon", horizon, minimum=1)
        self.privileged = not self.receding
        if self.receding:
            self.name = "nsga2-rh"
        self._plan = np.zeros((0, 1), np.int64)

    def _seed(self, t: int) -> int:
        seq = np.random.SeedSequence([self.seed, int(self.episode.seed), t])
        return int(seq.generate_state(1)[0])

    def reset(self, env: UanetParallelEnv) -> None:
        super().reset(env)
        world = self.world
        self._t0 = world.t
        if not self.receding:
            config, episode = _sub_episode(world, world.trajectories[0, world.t:])
            plan = nsga2_plan(config, episode, self.pop_size, self.n_gen,
                              self._seed(world.t), self.discount)
            self._plan = self._full_rows(plan)

    def _full_rows(self, plan: np.ndarray) -> np.ndarray:
        """Map a plan over the live agents back to one column per agent."""
        world = self.world
        rows = np.zeros((plan.shape[0], world.config.n_agents), np.int64)
        rows[:, world.alive[0]] = plan
        return rows

    def act(self, observations: Observations, infos: Infos) -> Actions:
        world = self.world
        if self.receding:
            horizon = min(self.horizon, world.config.max_steps - world.t)
            guess = _predict(world, horizon)
            config, episode = _sub_episode(world, guess)
            plan = nsga2_plan(config, episode, self.pop_size, self.n_gen,
                              self._seed(world.t), self.discount)
            row = self._full_rows(plan)[0]
        else:
            h = world.t - self._t0
            row = self._plan[h] if h < len(self._plan) else np.zeros(world.config.n_agents)
        return {a: int(row[self._index[a]]) for a in observations}


class RecedingNSGA2Policy(NSGA2Policy):
    """``nsga2-rh``: NSGA-II re-planning every step from current positions only."""

    def __init__(self, pop_size: int | None = None, n_gen: int | None = None,
                 horizon: int = 6, seed: int = 0, discount: float = 1.0):
        super().__init__(pop_size, n_gen, receding=True, horizon=horizon, seed=seed,
                         discount=discount)
