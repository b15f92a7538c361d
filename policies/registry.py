"""Names -> planners, so ``--planners exhaustive,dvin,my_module:MyPolicy`` works.

Built-ins are imported lazily from ``module:attribute`` strings; a user's planner is given
as ``module:Class`` (anything importable: a class; a factory, called with the keyword
options in brackets, ``module:make[]`` for none, or without brackets when it cannot take
a positional argument; or a ``Policy`` instance), and a trained DVIN as ``dvin@WEIGHTS``.
Keyword options follow in brackets: ``nsga2[pop_size=40,n_gen=60]``,
``dvin-te[lookahead=8]``. Other callables are wrapped in :class:`FunctionPolicy`.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path
from typing import Any

from policies.base import FunctionPolicy, Policy, n_positional_args
from uanet_swarm.config import parse_key_values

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


_BUILT_IN_NAMES = frozenset(_BUILTINS)
_NOT_IN_NAMES = set(",[]@: \t\n")  # what a --planners spec would read differently


def register_policy(name: str, target: str) -> None:
    """Register ``name`` -> ``"module:attribute"``, so ``--planners name`` works.

    Raises ``ValueError`` for a built-in name (a table row would show another planner
    under it), a name ``--planners`` cannot read (empty, or with ``, [ ] @ :`` or
    spaces), or a target that is not a ``"module:attribute"`` string. Registering one of
    your own names again replaces it. The planners it makes are called ``name`` (a
    ready ``Policy`` object keeps its own name: it is shared, not renamed).
    """
    if not isinstance(name, str) or not name or _NOT_IN_NAMES & set(name):
        raise ValueError(f"planner name must be a non-empty string without spaces or any "
                         f"of ', [ ] @ :', got {name!r}")
    if name in _BUILT_IN_NAMES:
        raise ValueError(f"planner name {name!r} is a built-in planner; choose another name")
    if not isinstance(target, str) or not all(target.partition(":")[::2]):
        raise ValueError(f"target must be a 'module:attribute' string, got {target!r}")
    _BUILTINS[name] = target


def available_policies() -> list[str]:
    return sorted(_BUILTINS)


def _check_spec(what: str, value: Any) -> str:
    """``value`` if it is a str; else a ``ValueError`` naming it and its type."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {value!r} ({type(value).__name__})")
    return value


def resolve_target(spec: str) -> Any:
    """Import the object a registry name or ``module:attribute`` spec points to."""
    _check_spec("planner spec", spec)
    target = _BUILTINS.get(spec, spec)
    if ":" not in target:
        raise ValueError(f"unknown planner {spec!r}: known {available_policies()} or "
                         f"'module:Class'")
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ValueError(f"planner {spec!r}: expected 'module:attribute', with both parts")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"planner {spec!r}: cannot import module {module_name!r}: {err}"
                         f"{_path_hint(module_name)}") from err
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"planner {spec!r}: module {module_name!r} has no {attr!r}") from None


def _path_hint(module_name: str) -> str:
    """A hint when the module is a file here but this directory is not on ``sys.path``
    (the ``uanet-swarm`` command does not add it, unlike ``python -m``)."""
    top, here = module_name.split(".")[0], Path.cwd()
    if not ((here / f"{top}.py").is_file() or (here / top).is_dir()):
        return ""
    if here.resolve() in {Path(p or ".").resolve() for p in sys.path}:
        return ""
    return " (it is in the current directory, which is not on sys.path: run with PYTHONPATH=.)"


def split_specs(text: str) -> list[str]:
    """``"nsga2[pop_size=40,n_gen=60],dvin"`` -> ``["nsga2[pop_size=40,n_gen=60]", "dvin"]``:
    the commas inside brackets belong to a planner's options."""
    _check_spec("planners", text)
    specs, depth, start = [], 0, 0
    for i, char in enumerate(text):
        depth += {"[": 1, "]": -1}.get(char, 0)
        if depth < 0 or depth > 1:
            raise ValueError(f"unbalanced or nested brackets in planners {text!r}")
        if char == "," and depth == 0:
            specs.append(text[start:i])
            start = i + 1
    if depth:
        raise ValueError(f"unbalanced brackets in planners {text!r}: a '[' is not closed")
    specs.append(text[start:])
    specs = [s.strip() for s in specs]
    if not all(specs):
        raise ValueError(f"planners {text!r}: planner {specs.index('') + 1} is empty (a "
                         "stray comma?); give names separated by single commas")
    return specs


def make_policy(spec: str, **options: Any) -> Policy:
    """A ready policy from a registry name or ``module:Class`` spec.

    ``NAME@PATH`` builds ``NAME`` from a weights file, ``NAME(PATH)``: e.g.
    ``dvin@runs/dvin/best.safetensors`` (a DVIN you trained) or ``dvin-tf@my.safetensors``.
    ``SPEC[key=value,...]`` at the end passes keyword options (values read as by
    ``--env``), e.g. ``nsga2[pop_size=40]``. A policy built from weights or bracketed
    options is named by the spec exactly as written, so it can stand beside ``dvin`` or
    ``nsga2`` in a table.
    """
    spec = _check_spec("planner spec", spec).strip()
    base, brackets = spec, "[" in spec or "]" in spec
    if brackets:
        if not (spec.endswith("]") and spec.count("[") == 1 and spec.count("]") == 1):
            raise ValueError(f"planner {spec!r}: options go in one pair of brackets at the "
                             "end, as NAME[key=value,...] or NAME@WEIGHTS[key=value,...]")
        base, _, inside = spec[:-1].partition("[")
        base = base.strip()
        given = parse_key_values([s for s in inside.split(",") if s.strip()],
                                 f"planner {spec!r} option")
        twice = sorted(set(given) & set(options))
        if twice:
            raise ValueError(f"planner {spec!r}: option(s) {twice} given twice (in the spec "
                             "and as keywords)")
        options = {**options, **given}
    name, at, weights = base.partition("@")
    if at:
        if not weights:
            raise ValueError(f"planner {spec!r}: no weights file after '@'")
        if "weights" in options:
            raise ValueError(f"planner {spec!r}: weights given twice (in the spec and as an "
                             "option)")
        factory = resolve_target(name)
        if not (isinstance(factory, type)
                and "weights" in inspect.signature(factory).parameters):
            raise ValueError(f"planner {spec!r}: {name!r} takes no weights file (the DVIN "
                             "planners dvin and dvin-tf do)")
        policy = _call(spec, factory, options, weights=weights)
        policy.name = spec
        return policy
    obj = resolve_target(base)
    if isinstance(obj, Policy):
        if brackets or options:  # a shared object: neither configured nor renamed here
            raise ValueError(f"planner {spec!r} is a ready Policy object; it takes no options")
        policy = obj
    elif isinstance(obj, type) or callable(obj) and (brackets or options
                                                     or n_positional_args(obj) == 0):
        # a callable that cannot take the observations positionally (no parameters,
        # keyword-only ones, **options, a partial of a class) is a factory: a policy
        # function needs them; one that could take them needs brackets (module:make[])
        policy = _call(spec, obj, options)
    else:
        policy = obj
    if not isinstance(policy, Policy):
        if not callable(policy):
            raise ValueError(f"planner {spec!r} gave a {type(policy).__name__}, which is "
                             f"neither a Policy (subclass policies.Policy, define act) nor "
                             f"a callable f(observations, infos) -> actions")
        policy = FunctionPolicy(policy, name=spec)
    registered = base in _BUILTINS and base not in _BUILT_IN_NAMES  # by register_policy
    if brackets or registered and obj is not policy or \
            getattr(policy, "name", "policy") == "policy":
        policy.name = spec  # a name you registered is the table's name for your planner
    return policy


def _call(spec: str, factory: Any, options: dict[str, Any], **fixed: Any) -> Any:
    """``factory(**fixed, **options)``; options it does not take, a required argument
    missing, or values it refuses are a ``ValueError`` naming ``spec`` (with no options,
    errors of the call itself, e.g. a damaged weights file, pass unchanged)."""
    _check_options(spec, factory, options, fixed)
    if not options:
        return factory(**fixed)
    try:
        return factory(**fixed, **options)
    except (TypeError, ValueError, AttributeError, RuntimeError) as err:  # seed=none, model=x
        raise ValueError(f"planner {spec!r}: options {options}: {type(err).__name__}: "
                         f"{err}") from err


def _check_options(spec: str, factory: Any, options: dict[str, Any],
                   fixed: dict[str, Any]) -> None:
    """Raise ``ValueError`` naming ``spec`` if ``factory`` does not take ``options``, or
    cannot be called with them (a required argument missing)."""
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # no signature to check: let the call decide
        return
    params = signature.parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    if not takes_any and set(options) - set(params):
        known = [n for n, p in params.items() if p.kind in (
            inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)]
        takes = [n for n in known if n != "weights"]
        raise ValueError(f"planner {spec!r}: unknown option(s) "
                         f"{sorted(set(options) - set(known))}; "
                         + (f"it takes {takes}" if takes else "it takes no options"))
    try:
        signature.bind(**fixed, **options)
    except TypeError as err:
        raise ValueError(f"planner {spec!r}: cannot build it: {err} (arguments go in "
                         "brackets: NAME[key=value,...])") from None


def as_planner(spec: Any) -> Policy:
    """A planner from a registry name or ``module:Class`` spec (:func:`make_policy`), a
    Policy, or what :func:`policies.adapters.as_policy` takes (a callable, an SB3 model, a
    TorchRL module): how ``compare`` and ``record_episode`` read their planners.

    Raises ``ValueError`` for a class (pass an instance), anything else that is not a
    planner, or a planner whose name is not a non-empty str (it names a table's row)."""
    from policies.adapters import as_policy

    if isinstance(spec, str):
        planner = make_policy(spec)
    elif isinstance(spec, type):
        raise ValueError(f"planner {spec.__name__} is a class: pass an instance "
                         f"({spec.__name__}()) or its spec '{spec.__module__}:{spec.__name__}'")
    else:
        try:
            planner = as_policy(spec)
        except TypeError as err:
            raise ValueError(f"planner {spec!r}: {err}") from None
    name = getattr(planner, "name", None)
    if not isinstance(name, str) or not name.strip():
        what = repr(spec) if isinstance(spec, str) else f"({type(spec).__name__} object)"
        raise ValueError(f"planner {what}: its name must be a non-empty str (it names "
                         f"the table's row), got {name!r}")
    return planner
