"""Constants of the grid world: the nine actions of the paper's ``poss`` set, and outcomes."""

from __future__ import annotations

import numpy as np

#: Action ``a`` moves an agent by ``ACTION_DELTAS[a]`` = (d_row, d_col); row 0 is north.
#: 0 is "stay" (the agent's own cell); 1-8 are the eight neighbours clockwise from north.
ACTION_DELTAS = np.array(
    [(0, 0), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)],
    dtype=np.int16,
)
ACTION_NAMES = ("stay", "N", "NE", "E", "SE", "S", "SW", "W", "NW")
N_ACTIONS = len(ACTION_DELTAS)
STAY = 0

#: Episode outcomes reported in ``infos[agent]["outcome"]``.
OUTCOMES = ("running", "success", "crash", "timeout")

#: FNC is a mean of fractions: thresholds are met with this much slack, everywhere.
FNC_EPS = 1e-9


def reaches_threshold(fnc, threshold: float):
    """``fnc >= threshold`` up to :data:`FNC_EPS` (array or float)."""
    return fnc >= threshold - FNC_EPS
