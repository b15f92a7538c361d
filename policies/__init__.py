"""Planners that act in the swarm: the policy interface, the registry, and DVIN."""

from policies.base import FunctionPolicy, Policy, PolicyError
from policies.registry import available_policies, make_policy, register_policy

__all__ = [
    "FunctionPolicy",
    "Policy",
    "PolicyError",
    "available_policies",
    "make_policy",
    "register_policy",
]
