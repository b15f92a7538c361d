"""Constants of the grid world: the nine actions of the paper's ``poss`` set, and outcomes;
the small checks and helpers every module shares."""

from __future__ import annotations

import math
import numbers
from typing import Any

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

#: The largest seed torch takes (``torch.manual_seed``); numpy's take any size.
MAX_TORCH_SEED = 2**64 - 1

#: FNC is a mean of fractions: thresholds are met with this much slack, everywhere.
FNC_EPS = 1e-9


def reaches_threshold(fnc: Any, threshold: float) -> Any:
    """``fnc >= threshold`` up to :data:`FNC_EPS`, elementwise for a numpy array or torch
    tensor (of the same kind), a bool for a float."""
    return fnc >= threshold - FNC_EPS


def as_action(value: Any) -> int:
    """``value`` as an action index, or ``ValueError`` naming it (ints only, no bools)."""
    if isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "iu":
        value = value.reshape(()).item()
    if not is_int(value):
        raise ValueError(f"must be an int in [0, {N_ACTIONS}), got {value!r} "
                         f"({type(value).__name__})")
    if not 0 <= int(value) < N_ACTIONS:
        raise ValueError(f"action {int(value)} is outside Discrete({N_ACTIONS})")
    return int(value)


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to about ``limit`` characters with the length of a long
    sequence, so an error message naming a huge value stays one readable line."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = f", {len(value)} items" if hasattr(value, "__len__") else ""
    return f"{text[:limit - 20]}...{text[-1]} ({type(value).__name__}{size})"


def is_int(value: Any) -> bool:
    """``value`` is a Python or numpy integer and not a bool (so not 1.5, "3" or True)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def as_bool(name: str, value: Any) -> bool:
    """``value`` as a bool (a Python or numpy bool, so not ``"no"`` or 0); else a
    ``ValueError`` naming ``name`` and the value."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def as_int(name: str, value: Any, minimum: int | None = None) -> int:
    """``value`` as an int (a Python or numpy integer, not a bool, 1.5 or "3"), at least
    ``minimum``; else a ``ValueError`` naming ``name`` and the value."""
    if not is_int(value):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def is_finite_real(value: Any) -> bool:
    """``value`` is a finite real number (a Python or numpy int or float, not a bool)."""
    return (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
            and math.isfinite(value))


def as_real(name: str, value: Any, low: float, high: float) -> float:
    """``value`` as a finite float in ``[low, high]`` (an int or float, not a bool); else
    a ``ValueError`` naming ``name`` and the value."""
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not low <= float(value) <= high:  # NaN fails too
        raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def king_max(values: np.ndarray) -> np.ndarray:
    """The max of ``values`` ``(..., G, G)`` over each cell's king neighbours and itself,
    within the map (separable: over the rows, then the columns)."""
    out = values.copy()
    np.maximum(out[..., 1:, :], values[..., :-1, :], out=out[..., 1:, :])
    np.maximum(out[..., :-1, :], values[..., 1:, :], out=out[..., :-1, :])
    rows = out.copy()
    np.maximum(out[..., :, 1:], rows[..., :, :-1], out=out[..., :, 1:])
    np.maximum(out[..., :, :-1], rows[..., :, 1:], out=out[..., :, :-1])
    return out


def king_dilate(mask: np.ndarray) -> np.ndarray:
    """Cells one king move (or stay) from ``mask``: bool ``(..., G, G)``, within the map."""
    return king_max(mask)


def compile_kernel(fn: Any, **options: Any) -> Any:
    """``numba.njit(cache=True, nogil=True, **options)(fn)``: compiled on first use and
    cached on disk. Where numba finds no writable cache location it is compiled afresh
    in each process instead, and with ``NUMBA_DISABLE_JIT=1`` numba gives back ``fn``
    itself. Without numba (a dependency, so only in a broken install) ``fn`` itself as
    well: the loops run as Python, slowly, with the same results; callers with a numpy
    path of their own check for numba and take it."""
    try:
        import numba
    except ImportError:
        return fn
    try:
        return numba.njit(cache=True, nogil=True, **options)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(nogil=True, **options)(fn)
