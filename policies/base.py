"""The one policy interface used by DVIN, the baselines, ``compare``, ``record`` and ``demo``.

A policy sees the live agents' observations and infos (what ``ParallelEnv.reset/step``
return) and answers one action per live agent. ``reset(env)`` is called after every
``env.reset``; planners with privileged knowledge (the exhaustive oracle knows the
replay's future) read it from ``env`` there, and declare ``privileged = True``.
``prepare(env)``, optional, is one-time set-up (compiling kernels) that ``compare`` runs
before its clock starts.
"""

from __future__ import annotations

import inspect
import random
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from uanet_swarm.core import as_action

if TYPE_CHECKING:
    from uanet_swarm.env import UanetParallelEnv
    from uanet_swarm.scenario import Episode
    from uanet_swarm.world import World

Observations = dict[str, dict[str, np.ndarray]]
Infos = dict[str, dict[str, Any]]
Actions = dict[str, int]


class PolicyError(RuntimeError):
    """A policy raised, or answered with invalid actions or the wrong agents."""


class Policy:
    """Base class: override :meth:`act`; :meth:`reset` if the policy keeps episode state."""

    name: str = "policy"
    #: True when the policy uses more than the observations (e.g. the replay's future).
    privileged: bool = False

    def prepare(self, env: UanetParallelEnv) -> None:
        """One-time set-up, such as compiling kernels or a first forward pass, called by
        ``compare`` once before the policy's first episode (after ``env.reset``) and not
        timed: a machine's first run then does not count it as the planner's time.
        ``record`` and ``demo`` (``play_episode``) call it before their episode. Never
        required: ``reset`` and ``act`` must work without it (a PettingZoo loop of your
        own need not call it)."""

    def reset(self, env: UanetParallelEnv) -> None:
        """Called after ``env.reset``; ``env`` is the :class:`UanetParallelEnv`."""

    def act(self, observations: Observations, infos: Infos) -> Actions:
        raise NotImplementedError

    def __call__(self, observations: Observations, infos: Infos) -> Actions:
        return self.act(observations, infos)


class WorldPolicy(Policy):
    """A planner that reads the env's simulator state (``env.world``) rather than the
    observations: ``reset`` keeps the env and each agent's node index."""

    def prepare(self, env: UanetParallelEnv) -> None:
        """Compiles (or loads from numba's disk cache) the FNC field that these planners
        read (``World.relay_field``)."""
        if env.world is not None:
            env.world.relay_field(0)

    def reset(self, env: UanetParallelEnv) -> None:
        self._env = env
        self._index = {name: i for i, name in enumerate(env.possible_agents)}

    @property
    def world(self) -> World:
        """The simulator state of the running episode (``env.world``)."""
        return self._of_env("world")

    @property
    def episode(self) -> Episode:
        """The running episode (``env.episode``)."""
        return self._of_env("episode")

    def _of_env(self, name: str) -> Any:
        value = getattr(getattr(self, "_env", None), name, None)
        if value is None:
            raise RuntimeError(f"policy {self.name!r}: call reset(env) after env.reset() "
                               f"first")
        return value


class FunctionPolicy(Policy):
    """Wrap any callable ``f(observations, infos) -> actions`` (or ``f(observations)``)."""

    def __init__(self, fn: Callable[..., Actions], name: str | None = None):
        check_callable(fn, "FunctionPolicy")
        if name is not None:
            check_name(name, "FunctionPolicy name")
        self.fn = fn
        self.name = name or str(getattr(fn, "__name__", "function"))
        self._with_infos = n_positional_args(fn) >= 2

    def act(self, observations: Observations, infos: Infos) -> Actions:
        return self.fn(observations, infos) if self._with_infos else self.fn(observations)


def check_name(name: Any, what: str = "name") -> str:
    """``name`` if it is a non-empty str; else a ``ValueError`` naming it."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what} must be a non-empty str, got {name!r}")
    return name


def check_callable(fn: Any, who: str) -> None:
    """A ``ValueError`` naming ``fn`` unless it is callable (checked when a wrapper is
    built, not at the first episode)."""
    if not callable(fn):
        raise ValueError(f"{who} needs a callable f(observations, infos) -> actions, got "
                         f"{fn!r} ({type(fn).__name__})")


def n_positional_args(fn: Callable[..., Any]) -> int:
    """How many positional arguments ``fn`` takes (2 if it takes ``*args`` or its signature
    cannot be read): keyword-only parameters do not count."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return 2
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in params):
        return 2
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(p.kind in kinds for p in params)


def checked_actions(policy: Policy, observations: Observations, infos: Infos) -> Actions:
    """Call ``policy`` and validate its answer, raising :class:`PolicyError` naming it."""
    name = getattr(policy, "name", type(policy).__name__)
    try:
        actions = policy.act(observations, infos)
    except (Exception, SystemExit) as err:  # a user's policy may raise anything
        raise PolicyError(f"policy {name!r} raised {type(err).__name__}: {err}") from err
    if isinstance(actions, Policy):
        hint = (": to call a factory, give it with brackets (module:f[] or "
                "module:f[option=value])" if isinstance(policy, FunctionPolicy) else "")
        raise PolicyError(f"policy {name!r} returned a planner ({type(actions).__name__}) "
                          f"instead of actions{hint}")
    if not isinstance(actions, dict):
        raise PolicyError(f"policy {name!r} returned {type(actions).__name__}, expected a dict "
                          f"agent -> action")
    missing, extra = sorted(set(observations) - set(actions)), sorted(set(actions) -
                                                                       set(observations))
    if missing or extra:
        parts = ([f"no action for live agent(s) {missing}"] if missing else []) + \
                ([f"actions for agent(s) not live {extra}"] if extra else [])
        raise PolicyError(f"policy {name!r} answered for the wrong agents: {'; '.join(parts)} "
                          f"(live agents: {sorted(observations)})")
    out = {}
    for agent, action in actions.items():
        try:
            out[agent] = as_action(action)
        except ValueError as err:
            raise PolicyError(f"policy {name!r} returned invalid action {action!r} for agent "
                              f"{agent!r}: {err}") from None
    return out


def decide(policy: Policy, env: UanetParallelEnv, observations: Observations,
           infos: Infos) -> Actions:
    """The live agents' actions: ``policy`` sees only agents still in ``env.agents``.

    ``env.step`` returns observations for every agent that acted, including those it just
    terminated; a policy is asked only about the agents that act next.
    """
    live = env.agents
    world = env.world
    t = None if world is None else world.t
    actions = checked_actions(policy, {a: observations[a] for a in live},
                              {a: infos[a] for a in live})
    check_env_untouched(policy, env, world, t, "act")
    return actions


def check_env_untouched(policy: Policy, env: UanetParallelEnv, world: World | None,
                        t: int | None, hook: str) -> None:
    """Raise :class:`PolicyError` if ``policy`` stepped or reset ``env`` in ``hook``
    (``env.world`` was ``world`` at step ``t`` before the call): the episode being played
    is then no longer the one asked for. A planner that looks ahead must do it on a copy."""
    if env.world is world and (world is None or world.t == t):
        return
    name = getattr(policy, "name", type(policy).__name__)
    raise PolicyError(f"policy {name!r} stepped or reset the env it plays in {hook}: look "
                      "ahead on a copy (env.world.clone() or copy.deepcopy(env)), never "
                      "on the env itself")


class TorchThreads:
    """Torch's intra-op threads while planners run (``compare``, ``record_episode``):
    ``wanted`` (None: left as they are) as soon as torch is loaded, before the run or by a
    planner that imports it in ``prepare``, ``reset`` or ``act`` (call :meth:`take` after
    each), and the count torch had then given back by :meth:`give_back`."""

    def __init__(self, wanted: int | None):
        self.wanted, self.saved = wanted, 0
        self.torch: Any = None  # the torch module, once loaded

    def take(self, again: bool = False) -> None:
        """Set ``wanted`` if torch is loaded and this is its first sight (or ``again``)."""
        if self.torch is None:
            torch = sys.modules.get("torch")
            if torch is None:
                return
            self.torch, self.saved, again = torch, torch.get_num_threads(), True
        if again and self.wanted is not None:
            self.torch.set_num_threads(self.wanted)

    @property
    def count(self) -> int | None:
        """Torch's threads now (None: torch not loaded)."""
        return None if self.torch is None else int(self.torch.get_num_threads())

    def give_back(self) -> None:
        if self.torch is not None:
            self.torch.set_num_threads(self.saved)


def seed_global_rngs(seed: int) -> None:
    """Seed Python's ``random``, numpy's global RNG and torch's (when torch is loaded)
    from an episode's seed. ``compare``, ``record`` and ``demo`` call it before each
    (planner, episode), after ``prepare``: a planner that samples from those global
    generators (``SB3Policy(deterministic=False)``, a TorchRL actor that explores, a
    ``np.random`` call of your own) plays each episode the same way in every run,
    whatever other planners share the table and whichever ``--seed`` the episode is
    reached from, and every planner of a table draws the same numbers on the same
    episode (paired, as the McNemar test assumes). Torch is seeded only if it is loaded
    by then, CUDA's generators only once CUDA runs: a planner that first imports torch,
    or first uses CUDA, inside ``act`` draws its first episode unseeded (do it at module
    level or in ``prepare``)."""
    words = np.random.SeedSequence(int(seed)).generate_state(4, np.uint32)
    random.seed(int(words[0]) | int(words[1]) << 32)
    np.random.seed(words)  # noqa: NPY002 - the global RNG user code draws from
    torch = sys.modules.get("torch")
    if torch is not None:  # the CPU generator, and CUDA's only once CUDA is running (not
        seed = int(words[2]) | int(words[3]) << 32  # torch.manual_seed: it would queue a
        torch.default_generator.manual_seed(seed)  # seed that replaces the caller's)
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            torch.cuda.manual_seed_all(seed)
        if torch.backends.mps.is_available():
            torch.mps.manual_seed(seed)


@contextmanager
def global_rngs_kept() -> Iterator[None]:
    """Give Python's, numpy's and torch's global RNG states back as they were on entry
    (torch's only if it was loaded then) once the block ends, however it ends."""
    python_state, numpy_state = random.getstate(), np.random.get_state()  # noqa: NPY002
    torch: Any = sys.modules.get("torch")
    torch_state = None if torch is None else torch.get_rng_state()
    cuda = torch is not None and torch.cuda.is_available() and torch.cuda.is_initialized()
    cuda_states = torch.cuda.get_rng_state_all() if cuda else None  # manual_seed sets them
    mps_state = (torch.mps.get_rng_state() if torch is not None
                 and torch.backends.mps.is_available() else None)
    try:
        yield
    finally:
        random.setstate(python_state)
        np.random.set_state(numpy_state)  # noqa: NPY002
        if torch is not None:
            torch.set_rng_state(torch_state)
        if cuda_states is not None:
            torch.cuda.set_rng_state_all(cuda_states)
        if mps_state is not None:
            torch.mps.set_rng_state(mps_state)
