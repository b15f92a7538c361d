"""Names -> planners, so ``--planners exhaustive,dvin,my_module:MyPolicy`` works.

Built-ins are imported lazily from ``module:attribute`` strings; a user's planner is given
as ``module:Class`` (anything importable; a class or factory called with keyword options,
or a ``Policy`` instance), and a trained DVIN as ``dvin@WEIGHTS``. Plain callables are
wrapped in :class:`FunctionPolicy`.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from policies.base import FunctionPolicy, Policy

_BUILTINS: dict[str, str] = {
    "random": "baselines.heuristics:RandomPolicy",
    "stay": "baselines.heuristics:StayPolicy",
    "greedy": "baselines.heuristics:GreedyPolicy",
    "fnc-bfs": "baselines.heuristics:FncBfsPolicy",
    "fnc-predict": "baselines.predictive:PredictivePolicy",
    "exhaustive": "baselines.exhaustive:ExhaustivePolicy",
    "nsga2": "baselines.nsga2:NSGA2Policy",
    "nsga2-rh": "baselines.nsga2:RecedingNSGA2Policy",
    "dvin": "policies.dvin:DVINPolicy",
    "dvin-te": "policies.dvin:TimeExpandedDVINPolicy",
    "dvin-tf": "policies.dvin:ForecastDVINPolicy",
}


def register_policy(name: str, target: str) -> None:
    """Register ``name`` -> ``"module:attribute"``."""
    if ":" not in target:
        raise ValueError(f"target must be 'module:attribute', got {target!r}")
    _BUILTINS[name] = target


def available_policies() -> list[str]:
    return sorted(_BUILTINS)


def resolve_target(spec: str) -> Any:
    """Import the object a registry name or ``module:attribute`` spec points to."""
    target = _BUILTINS.get(spec, spec)
    if ":" not in target:
        raise ValueError(f"unknown planner {spec!r}: known {available_policies()} or "
                         f"'module:Class'")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"planner {spec!r}: cannot import module {module_name!r}: {err}") from err
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"planner {spec!r}: module {module_name!r} has no {attr!r}") from None


def make_policy(spec: str, **options: Any) -> Policy:
    """A ready policy from a registry name or ``module:Class`` spec.

    ``NAME@PATH`` builds ``NAME`` from a weights file, ``NAME(PATH)``: e.g.
    ``dvin@runs/dvin/best.safetensors`` (a DVIN you trained) or ``dvin-tf@my.safetensors``;
    the policy is named by the whole spec, so it can stand beside ``dvin`` in a table.
    """
    base, at, weights = spec.partition("@")
    if at:
        if not weights:
            raise ValueError(f"planner {spec!r}: no weights file after '@'")
        if "weights" in options:
            raise ValueError(f"planner {spec!r}: weights given twice (in the spec and as an "
                             "option)")
        factory = resolve_target(base)
        if not (isinstance(factory, type)
                and "weights" in inspect.signature(factory).parameters):
            raise ValueError(f"planner {spec!r}: {base!r} takes no weights file (the DVIN "
                             "planners dvin and dvin-tf do)")
        policy = factory(weights=weights, **options)
        policy.name = spec
        return policy
    obj = resolve_target(spec)
    if isinstance(obj, Policy):
        policy = obj
    elif isinstance(obj, type) or callable(obj) and options:
        policy = obj(**options)
    else:
        policy = obj
    if not isinstance(policy, Policy):
        if not callable(policy):
            raise ValueError(f"planner {spec!r} is not a Policy or callable: {policy!r}")
        policy = FunctionPolicy(policy, name=spec)
    if getattr(policy, "name", "policy") == "policy":
        policy.name = spec
    return policy
