"""The paper's DVIN figures with matplotlib: Fig. 6 (loss), Fig. 7 (reward), Fig. 3
(value map), Fig. 8 (success rate against threshold and communication range)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from uanet_swarm.core import is_int
from uanet_swarm.paths import writable_path


@contextmanager
def _figure(figsize: tuple[float, float] = (5.0, 3.6)) -> Iterator[tuple[Any, Any]]:
    """A new pyplot figure and its axes, closed when the block ends, even on an error (no
    open figure is left behind by a failed plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    try:
        yield fig, ax
    finally:
        plt.close(fig)


def figure_path(out: str | Path) -> Path:
    """``out`` once it is known to be a writable path in a format matplotlib writes (by
    its suffix: ``.png``, ``.pdf``, ``.svg``, ...), else a ``ValueError`` naming it."""
    _check_suffix(out)
    return writable_path(out)


def _check_suffix(out: str | Path) -> None:
    """Refuse (naming it) an ``out`` whose suffix is no format matplotlib writes; nothing
    is made on disk."""
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    if Path(out).suffix.lower().lstrip(".") not in formats:
        raise ValueError(f"figure path {str(out)!r} must end in one of "
                         f"{sorted('.' + f for f in formats)}")


def _save(fig: Any, out: str | Path) -> Path:
    """Write ``fig`` (its parent folders made); :func:`_figure` closes it."""
    out = figure_path(out)
    fig.savefig(out, dpi=150)
    return out


def _check_columns(rows: Sequence[dict[str, Any]], what: str, *columns: str) -> None:
    """Every row has each of ``columns``; else a ``ValueError`` naming the missing one and
    the columns all rows have."""
    known = set(rows[0]).intersection(*rows[1:])
    for column in columns:
        if column not in known:
            raise ValueError(f"{what} must be a column of every row, one of "
                             f"{sorted(known)}, got {column!r}")


def _points(name: str, value: Any, min_rows: int) -> np.ndarray:
    """``value`` as an array of numeric (row, col) points ``(n, 2)``, ``n >= min_rows``."""
    a = np.asarray(value)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < min_rows or a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be numeric (row, col) points of shape (n, 2) with "
                         f"n >= {min_rows}, got shape {a.shape} ({a.dtype})")
    return a


def plot_training_curve(rows: Sequence[dict[str, float]], column: str, ylabel: str,
                        title: str, out: str | Path, eval_column: str | None = None) -> Path:
    """One metric of ``log.csv`` per epoch (Fig. 6: ``loss``; Fig. 7: ``mean_reward``).

    A column missing from the rows or a suffix matplotlib does not write is a
    ``ValueError`` naming it, before anything is drawn or made on disk."""
    if not rows:
        raise ValueError("the training log has no epochs yet")
    _check_columns(rows, "epoch", "epoch")
    _check_columns(rows, "column", column)
    if eval_column:
        _check_columns(rows, "eval_column", eval_column)
    _check_suffix(out)
    from matplotlib.ticker import MaxNLocator

    with _figure() as (fig, ax):
        epochs = [r["epoch"] for r in rows]
        ax.plot(epochs, [r[column] for r in rows], marker="o", ms=3,
                label="training episodes")
        if eval_column and not all(np.isnan(r[eval_column]) for r in rows):
            ax.plot(epochs, [r[eval_column] for r in rows], marker="s", ms=3,
                    label="held-out episodes (run-time policy)")
            ax.legend(frameon=False)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        return _save(fig, out)


def plot_value_map(value: np.ndarray, obstacles: np.ndarray, nodes: np.ndarray,
                   path: np.ndarray, out: str | Path, title: str = "",
                   value_label: str = "state value V", step: int = 0) -> Path:
    """Fig. 3: the value map V ``(G, G)`` as a heat map, obstacles, other nodes ``(m, 2)``
    and the agent's path ``(T + 1, 2)`` (start green, end red); V and the nodes as at
    ``step``, where the agent is marked too when that is neither the start nor the end.

    Shapes (``obstacles`` a bool array of V's shape, a path of at least one cell), ``step``
    (an int in ``0..T``) and the suffix of ``out`` are checked first: a ``ValueError``
    naming the argument, before anything is drawn or made on disk."""
    value = np.asarray(value)
    if value.ndim != 2 or value.size == 0 or value.dtype.kind not in "iuf":
        raise ValueError(f"value must be a non-empty numeric (G, G) array, got shape "
                         f"{value.shape} ({value.dtype})")
    obstacles = np.asarray(obstacles)
    if obstacles.shape != value.shape or obstacles.dtype != bool:
        raise ValueError(f"obstacles must be a bool array of value's shape {value.shape}, "
                         f"got shape {obstacles.shape} ({obstacles.dtype})")
    nodes = _points("nodes", nodes, 0)
    path = _points("path", path, 1)
    if not is_int(step) or not 0 <= step < len(path):
        raise ValueError(f"step must be an int in 0..{len(path) - 1} (the path's steps), "
                         f"got {step!r}")
    _check_suffix(out)
    with _figure((5.4, 4.6)) as (fig, ax):
        masked = np.ma.masked_where(obstacles, value)
        im = ax.imshow(masked, cmap="viridis", origin="upper")
        fig.colorbar(im, ax=ax, label=value_label)
        oy, ox = np.nonzero(obstacles)
        ax.scatter(ox, oy, marker="s", s=18, c="black", label="obstacle")
        ax.scatter(nodes[:, 1], nodes[:, 0], s=14, c="#3b82f6", edgecolors="white",
                   linewidths=0.5, label="nodes")
        ax.plot(path[:, 1], path[:, 0], c="white", lw=1.8)
        ax.scatter(path[0, 1], path[0, 0], s=50, c="#22c55e", edgecolors="black",
                   label="start", zorder=3)
        ax.scatter(path[-1, 1], path[-1, 0], s=50, c="#ef4444", edgecolors="black",
                   label="end", zorder=3)
        if 0 < step < len(path) - 1:
            ax.scatter(path[step, 1], path[step, 0], s=60, c="white", edgecolors="black",
                       marker="D", label=f"agent at step {step}", zorder=4)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title, fontsize=8)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=6, fontsize=7,
                  frameon=False)
        return _save(fig, out)


def plot_sweep(results: Sequence[dict[str, float]], out: str | Path) -> Path:
    """Fig. 8: success rate against threshold, one line per communication range."""
    if not results:
        raise ValueError("no sweep results to plot")
    _check_columns(results, "sweep column", "comm_range", "threshold", "success_rate")
    _check_suffix(out)
    with _figure() as (fig, ax):
        for comm in sorted({r["comm_range"] for r in results}):
            pts = sorted((r["threshold"], r["success_rate"]) for r in results
                         if r["comm_range"] == comm)
            ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], marker="o", ms=3,
                    label=f"range {comm:g}")
        ax.set_xlabel("FNC threshold")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-3, 103)  # one scale for every sweep
        ax.set_title("Fig. 8: DVIN success rate by threshold and range", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(frameon=False, fontsize=8)
        return _save(fig, out)
