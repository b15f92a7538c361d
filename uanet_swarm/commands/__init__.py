"""Subcommands of ``uanet-swarm``: one module each, discovered by ``uanet_swarm.cli``.

Keep imports of heavy modules (torch, pymoo, matplotlib) inside each command's ``func`` so
that ``uanet-swarm --help`` stays fast.
"""
