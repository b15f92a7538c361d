"""Baseline planners: the exhaustive oracle, NSGA-II and heuristics."""
