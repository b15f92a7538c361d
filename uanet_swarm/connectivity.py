"""Links and network connectivity: NC and FNC (paper Eqs. 6-7) and the FNC field.

Everything here takes a leading batch dimension: positions ``(B, n, 2)`` (or ``(n, 2)``
for one world). One ``scipy.sparse.csgraph.connected_components`` call labels the
components of all B worlds at once, on their block-diagonal graph. For disk links the
CSR arrays of that graph come straight from the positions in one compiled pass (numba);
without numba, or for other link models, from a dense ``(B, n, n)`` link matrix. The FNC
field of cells and disk links is one compiled pass too (``_field_disk``), else numpy.

NC and FNC (our reading of Eqs. 6-7; see docs/connectivity.md). The paper writes
``NC = con_count / n`` with con_count the nodes a node reaches, itself excluded; that can
never reach its own 100 % threshold. We divide by the n - 1 other nodes instead::

    NC_i = (|component(i)| - 1) / (n - 1),    FNC = mean_i NC_i,

so FNC is in [0, 1] and equals 1 exactly when the network is connected. Inactive nodes
(crashed agents) leave the network: they get NC = 0 and n counts only active nodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import DTypeLike
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from uanet_swarm.core import compile_kernel

try:  # the kernel behind connected_components; the public call is the fallback
    from scipy.sparse.csgraph._traversal import (
        _connected_components_undirected as _cc_undirected,
    )
except ImportError:  # pragma: no cover - depends on the scipy version
    _cc_undirected = None

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps a bare numpy path
    numba = None

__all__ = [
    "DiskLinks",
    "LinkModel",
    "LogDistanceLinks",
    "components",
    "fnc_field",
    "component_labels",
    "network_connectivity",
]


@runtime_checkable
class LinkModel(Protocol):
    """Decides which node pairs are linked, from their squared distance in cells.

    Isotropic models only: a link depends on distance alone, which is what lets
    ``fnc_field`` place a relay anywhere without a graph search.
    """

    def linked(self, d2: np.ndarray) -> np.ndarray:
        """Boolean array, True where squared distance ``d2`` (cells²) gives a link."""
        ...

    @property
    def max_range(self) -> float:
        """Largest distance (cells) at which a link can exist."""
        ...


_INT16_MAX = int(np.iinfo(np.int16).max)
_INT_MAX: dict[np.dtype, int] = {np.dtype(t): int(np.iinfo(t).max) for t in (
    np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64)}


def _limit(radius: float, dtype: DTypeLike) -> float | int | np.floating:
    """The largest squared distance of ``dtype`` within ``radius``: ``d2 <= bound``
    exactly when ``sqrt(d2) <= radius``, the documented rule (a distance equal to the
    range links). ``radius * radius`` alone can round below a lattice distance:
    ``math.sqrt(13) ** 2`` is 12.999999999999998, which would drop a link 13 ** 0.5
    cells long at ``comm_range=math.sqrt(13)``. An int for integer ``d2`` (comparing
    int16 with an int skips a float conversion of the whole array), a float32 for float32
    ``d2`` (a Python float would be rounded to float32, maybe up)."""
    bound = radius * radius
    dt = np.dtype(dtype)
    if dt.kind in "iu":
        cap = _INT_MAX[dt] if dt in _INT_MAX else int(np.iinfo(dt).max)
        if bound >= cap:
            return cap
        k = math.floor(bound)
        if k > 2**52:  # floats are whole numbers here: nothing to round, and k + 1 == k
            return k
        while math.sqrt(k + 1) <= radius:  # at most a step or two: the rounding of bound
            k += 1
        while k > 0 and math.sqrt(k) > radius:
            k -= 1
        return k
    while math.sqrt(math.nextafter(bound, math.inf)) <= radius:
        bound = math.nextafter(bound, math.inf)
    while bound > 0 and math.sqrt(bound) > radius:
        bound = math.nextafter(bound, 0.0)
    if dt == np.float32:  # the largest float32 not above the float64 bound
        top = np.finfo(np.float32).max
        if bound >= float(top):  # every finite float32 distance is in range
            return top
        narrow = np.float32(bound)
        return narrow if float(narrow) <= bound else np.nextafter(narrow, np.float32(0))
    return bound


@dataclass(frozen=True)
class DiskLinks:
    """Unit-disk links: linked when Euclidean distance <= ``comm_range`` cells (paper: 6)."""

    comm_range: float = 6.0

    def __post_init__(self) -> None:
        if not (self.comm_range > 0 and math.isfinite(self.comm_range)):
            raise ValueError(f"comm_range must be a positive number, got {self.comm_range!r}")

    def linked(self, d2: np.ndarray) -> np.ndarray:
        return d2 <= _limit(self.comm_range, d2.dtype)

    @property
    def max_range(self) -> float:
        return float(self.comm_range)


@dataclass(frozen=True)
class LogDistanceLinks:
    """Log-distance path loss, as Mininet-WiFi's ``logDistance`` propagation model.

    Received power ``P_rx = P_tx + G_tx + G_rx - PL(d)`` with
    ``PL(d) = PL(d0) + 10 * exp * log10(d / d0)`` and ``PL(d0)`` the free-space loss at
    ``d0 = 1 m``; a link exists when ``P_rx >= sensitivity``. Defaults are Mininet-WiFi's
    station defaults (14 dBm, 5 dBi antennas, 2.412 GHz, exponent 3, -91 dBm);
    ``cell_size_m`` maps cells to metres. Deterministic, so it reduces to a disk of radius
    ``max_range`` cells; it is here so users can set radio parameters instead of a range.
    """

    cell_size_m: float = 25.0
    tx_power_dbm: float = 14.0
    antenna_gain_dbi: float = 5.0
    frequency_ghz: float = 2.412
    exponent: float = 3.0
    sensitivity_dbm: float = -91.0

    def __post_init__(self) -> None:
        for name in ("cell_size_m", "frequency_ghz", "exponent"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive number, got {value!r}")

    @property
    def max_range(self) -> float:
        wavelength = 0.299792458 / self.frequency_ghz
        pl_d0 = 20.0 * math.log10(4.0 * math.pi / wavelength)  # free space at d0 = 1 m
        budget = self.tx_power_dbm + 2 * self.antenna_gain_dbi - self.sensitivity_dbm - pl_d0
        return 10.0 ** (budget / (10.0 * self.exponent)) / self.cell_size_m

    def linked(self, d2: np.ndarray) -> np.ndarray:
        return d2 <= _limit(self.max_range, d2.dtype)


def _links(comm_range: float | LinkModel) -> LinkModel:
    # duck typing: isinstance() on a runtime Protocol costs ~50 us, a step's whole budget
    if hasattr(comm_range, "linked"):
        return cast("LinkModel", comm_range)
    return DiskLinks(float(cast(float, comm_range)))


def _as_batch(positions: np.ndarray) -> tuple[np.ndarray, bool]:
    pos = np.asarray(positions)
    if pos.ndim == 2 and pos.shape[-1] == 2:
        return pos[None], True
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must be (n, 2) or (B, n, 2), got shape {pos.shape}")
    return pos, False


def adjacency(positions: np.ndarray, links: LinkModel,
              active: np.ndarray | None = None, span: int | None = None) -> np.ndarray:
    """Boolean ``(B, n, n)`` link matrix, no self-loops; inactive nodes have no links.

    ``span``: the caller's bound on ``max - min`` of integer coordinates (the grid side),
    which saves a pass over them.
    """
    dtype: DTypeLike = np.float64
    # integers: int16 when 2 * span^2 fits, the (B, n, n) temporaries dominate the cost
    if positions.dtype.kind != "f":
        if span is None:
            span = int(positions.max(initial=0)) - int(positions.min(initial=0))
        dtype = np.int16 if 2 * span * span <= _INT16_MAX else np.int64
    x: np.ndarray = positions[..., 0].astype(dtype)
    y: np.ndarray = positions[..., 1].astype(dtype)
    dx = x[:, :, None] - x[:, None, :]
    dy = y[:, :, None] - y[:, None, :]
    np.multiply(dx, dx, out=dx)
    np.multiply(dy, dy, out=dy)
    dx += dy
    adj = np.ascontiguousarray(links.linked(dx))  # the diagonal below is written via a view
    n = positions.shape[1]
    adj.reshape(adj.shape[0], n * n)[:, ::n + 1] = False  # the diagonal, as a strided view
    if active is not None and not active.all():
        wb, wi = np.nonzero(~active)  # few nodes: clear their rows and columns only
        adj[wb, wi, :] = False
        adj[wb, :, wi] = False
    return adj


def components(adj: np.ndarray) -> np.ndarray:
    """Component labels ``(B, n)`` of B graphs, numbered ``0..B*n-1`` globally.

    Builds the block-diagonal CSR arrays straight from the nonzeros (already in row
    order) and labels all worlds in one csgraph call.
    """
    b, n, _ = adj.shape
    itype = np.int32 if b * n * n < 2**31 else np.int64
    flat = np.flatnonzero(adj).astype(itype)  # (w*n + i)*n + j, sorted by row w*n + i
    rows, cols = np.divmod(flat, itype(n))  # global row, local column j
    counts = np.bincount(rows, minlength=b * n)
    if b > 1:
        world_edges = counts.reshape(b, n).sum(axis=1)
        cols += np.repeat(np.arange(0, b * n, n, dtype=itype), world_edges)  # node w*n + j
    indptr = np.zeros(b * n + 1, itype)
    indptr[1:] = counts.cumsum()
    if _cc_undirected is not None and itype is np.int32:
        # csgraph's own kernel, given the graph as its own transpose (it is symmetric):
        # skips the three CSR constructions of the public call, ~4x faster for one world.
        labels = np.empty(b * n, np.int32)
        _cc_undirected(cols, indptr, cols, indptr, labels)
    else:
        graph = csr_matrix((np.ones(cols.size), cols, indptr), shape=(b * n, b * n))
        _, labels = connected_components(graph, directed=False)
    return labels.reshape(b, n)


def _csr_disk(x: np.ndarray, y: np.ndarray,  # pragma: no cover - compiled
              active: np.ndarray, bound: float, indices: np.ndarray, indptr: np.ndarray) -> int:
    """CSR arrays of B disk graphs, block-diagonal: node ``w*n + j`` is j of world w.

    Row by row: a vectorisable pass marks the nodes in range, a branch-free pass appends
    them (a branch per pair costs more in mispredictions than the whole distance test).
    """
    b, n = x.shape
    e = 0
    indptr[0] = 0
    near = np.empty(n, np.int32)
    for w in range(b):
        off = w * n
        for i in range(n):
            if active[w, i]:
                xi = x[w, i]
                yi = y[w, i]
                for j in range(n):
                    dx = x[w, j] - xi
                    dy = y[w, j] - yi
                    near[j] = (dx * dx + dy * dy <= bound) & active[w, j]
                near[i] = 0
                for j in range(n):
                    indices[e] = off + j
                    e += near[j]
            indptr[off + i + 1] = e
    return e


if numba is not None:
    _csr_disk = compile_kernel(_csr_disk, boundscheck=False)


def _disk_radius(links: LinkModel) -> float | None:
    """The radius of a disk link model (ours), else None: the fast path needs a disk."""
    if type(links) is DiskLinks:
        return links.comm_range
    if type(links) is LogDistanceLinks:
        return links.max_range
    return None


def component_labels(positions: np.ndarray, links: LinkModel,
                     active: np.ndarray | None = None,
                     span: int | None = None) -> np.ndarray:
    """Component labels ``(B, n)`` of the link graphs of ``positions`` ``(B, n, 2)``.

    The same labels as ``components(adjacency(...))``: numbered ``0..B*n-1`` globally, in
    csgraph's order. Disk links with numba build the CSR arrays in one compiled pass,
    with no ``(B, n, n)`` temporaries (about 2x faster, batched or not); anything else goes
    through ``adjacency``.
    """
    radius = _disk_radius(links)
    b, n, _ = positions.shape
    if numba is None or _cc_undirected is None or radius is None or b * n * n >= 2**31:
        return components(adjacency(positions, links, active, span))
    if positions.dtype.kind == "f":
        x = positions[..., 0].astype(np.float64)
        y = positions[..., 1].astype(np.float64)
        bound: float | int = float(_limit(radius, np.float64))
    else:
        if span is None:
            span = int(positions.max(initial=0)) - int(positions.min(initial=0))
        dtype = np.int32 if 2 * span * span < 2**31 else np.int64
        x, y = positions[..., 0].astype(dtype), positions[..., 1].astype(dtype)
        bound = int(_limit(radius, dtype))
    act = np.ones((b, n), np.int32) if active is None else active.astype(np.int32)
    indices = np.empty(b * n * n, np.int32)
    indptr = np.empty(b * n + 1, np.int32)
    edges = _csr_disk(x, y, act, bound, indices, indptr)
    out = np.empty(b * n, np.int32)
    cols = indices[:edges]
    _cc_undirected(cols, indptr, cols, indptr, out)
    return out.reshape(b, n)


def connectivity_from_labels(labels: np.ndarray,
                             active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """NC ``(B, n)`` and FNC ``(B,)`` from component labels (Eqs. 6-7, n - 1 convention).

    ``labels`` as :func:`component_labels` gives them: non-negative, and equal only
    within a world. A world with at most one active node has FNC 1.
    """
    b, n = labels.shape
    act = np.ones((b, n), bool) if active is None else np.asarray(active, bool)
    nc = np.empty((b, n))
    n_active = np.empty(b, np.int64)
    _nc_from_labels(labels, act, nc, n_active)
    fnc = nc.sum(axis=1) / np.maximum(n_active, 1)  # numpy's (pairwise) sum, as always
    return nc, np.where(n_active <= 1, 1.0, fnc)


def _nc_from_labels(labels: np.ndarray, active: np.ndarray,  # pragma: no cover - compiled
                    nc: np.ndarray, n_active: np.ndarray) -> None:
    """Eq. 6 for every node: ``NC_i = (|component(i)| - 1) / (n_active - 1)`` (0 for an
    inactive node; the denominator at least 1), and each world's active count."""
    b, n = labels.shape
    top = -1
    for w in range(b):
        for i in range(n):
            top = max(top, labels[w, i])
    sizes = np.zeros(top + 1, np.int64)
    for w in range(b):
        for i in range(n):
            sizes[labels[w, i]] += 1
    for w in range(b):
        count = 0
        for i in range(n):
            count += active[w, i]
        n_active[w] = count
        denom = max(count - 1, 1)
        for i in range(n):
            nc[w, i] = (sizes[labels[w, i]] - 1) / denom if active[w, i] else 0.0


_nc_from_labels = compile_kernel(_nc_from_labels)


def network_connectivity(
    positions: np.ndarray,
    comm_range: float | LinkModel = 6.0,
    active: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | float]:
    """Per-node NC and the swarm's FNC (Eqs. 6-7).

    Args:
        positions: ``(n, 2)`` or ``(B, n, 2)`` node coordinates in cells.
        comm_range: link range in cells (disk links), or any ``LinkModel``.
        active: optional bool ``(n,)`` / ``(B, n)``; inactive nodes are out of the network.

    Returns:
        ``(nc, fnc)``: ``nc`` shaped like ``positions[..., 0]``; ``fnc`` a float for one
        world, a ``(B,)`` array for a batch.
    """
    pos, single = _as_batch(positions)
    links = _links(comm_range)
    act = None
    if active is not None:
        act = np.asarray(active, bool).reshape(pos.shape[:2])
    nc, fnc = connectivity_from_labels(component_labels(pos, links, act), act)
    if single:
        return nc[0], float(fnc[0])
    return nc, fnc


def fnc_field(
    positions: np.ndarray,
    comm_range: float | LinkModel,
    grid_size: int,
    active: np.ndarray | None = None,
    labels: np.ndarray | None = None,
) -> np.ndarray:
    """FNC the swarm would have with one more node (a relay) at each cell.

    ``positions`` are the *other* nodes; the relay makes ``n + 1`` nodes. A relay at cell c
    joins every component with a node in range of c into one of size ``1 + sum s_k``; the
    others keep their sizes. With ``sum_i (|comp(i)| - 1) = sum_k s_k (s_k - 1)``::

        FNC(c) = [sum_k s_k (s_k - 1) + (1 + S_c) S_c - sum_{k touched} s_k (s_k - 1)]
                 / ((n + 1) n),        S_c = sum_{k touched by c} s_k

    Component sizes and distances only: no graph search per cell.

    Args:
        positions: ``(n, 2)`` or ``(B, n, 2)``; integer coordinates within ``±2**20``.
        active: optional bool ``(n,)`` / ``(B, n)``; inactive nodes are out of the network.
        labels: optional component labels ``(B, n)`` of the active nodes' link graph, as
            :func:`component_labels` gives them (integers in ``0..B*n-1``; nodes of a world
            with one label are one component); found here when not given.

    Returns:
        float64 ``(H, W)`` for ``(n, 2)`` input, ``(B, H, W)`` for a batch.
    """
    pos, single = _as_batch(positions)
    links = _links(comm_range)
    b, n, _ = pos.shape
    act = np.ones((b, n), bool) if active is None else np.asarray(active, bool).reshape(b, n)
    if labels is not None:
        labels = _checked_labels(labels, b, n)
    integer, radius = pos.dtype.kind in "iu", _disk_radius(links)
    if n == 0:
        field = np.ones((b, grid_size, grid_size))  # a relay alone is a network of one
    elif numba is not None and radius is not None and integer:
        # disk links on cells (the env's case): one compiled pass, 7-19x faster
        field = np.empty((b, grid_size, grid_size))
        find = labels is None  # the kernel labels the components itself
        lab = np.empty((b, n), np.int64) if labels is None else labels
        if _field_disk(pos[..., 0].astype(np.int64), pos[..., 1].astype(np.int64),
                       act.astype(np.int64), lab, find, int(_limit(radius, np.int64)),
                       _MAX_COORDINATE, field):
            raise _too_far(pos)  # the kernel checks the bound, the message names the value
    else:
        reach = _integer_reach(pos, grid_size) if integer else None
        field = _field_numpy(pos, links, grid_size, act, labels, reach)
    return field[0] if single else field


_MAX_COORDINATE = 2**20  # squared distances stay far inside int64, the disk table small


def _integer_reach(pos: np.ndarray, grid_size: int) -> int:
    """The largest row or column offset from a node at integer ``pos`` to a cell of the
    grid; coordinates beyond ``±2**20`` are refused."""
    if pos.size == 0:
        return grid_size
    far = max(int(pos.max()), -int(pos.min()))
    if far > _MAX_COORDINATE:
        raise _too_far(pos)
    return far + grid_size


def _too_far(pos: np.ndarray) -> ValueError:
    """The error for integer ``pos`` with a coordinate beyond ``±2**20``, naming it."""
    low, high = int(pos.min()), int(pos.max())
    return ValueError(f"integer positions must be within ±2**20 cells, got "
                      f"{low if -low > high else high}")


def _checked_labels(labels: np.ndarray, b: int, n: int) -> np.ndarray:
    """The caller's component labels as a fresh int64 ``(B, n)`` array, checked."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "iu":
        raise ValueError(f"labels must be integers, got dtype {lab.dtype}")
    if lab.size != b * n:
        raise ValueError(f"labels must have one entry per node, shape ({b}, {n}), "
                         f"got shape {lab.shape}")
    out = lab.astype(np.int64).reshape(b, n)  # a copy: the kernel may write its own
    if out.size:
        low, high = int(out.min()), int(out.max())
        if low < 0 or high >= b * n:
            raise ValueError(f"labels must be in 0..{b * n - 1} (B * n), got "
                             f"{low if low < 0 else high}")
    return out


def _field_numpy(pos: np.ndarray, links: LinkModel, grid_size: int, act: np.ndarray,
                 labels: np.ndarray | None, reach: int | None) -> np.ndarray:
    """``fnc_field`` of ``(B, n, 2)`` positions (n >= 1) with numpy: any link model, any
    dtype; ``reach``: :func:`_integer_reach` of integer positions, else None."""
    b, n, _ = pos.shape
    if labels is None:
        labels = component_labels(pos, links, act)
    else:
        labels = np.asarray(labels).reshape(b, n)
    # Group nodes by component (sorted by world, then label) and OR their coverage disks.
    key = (np.arange(b)[:, None] * (b * n) + labels).ravel()
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    comp_world = order[starts] // n
    act_flat = act.ravel()[order]
    s = np.add.reduceat(act_flat.astype(np.float64), starts)  # active nodes per component

    cells = np.arange(grid_size, dtype=np.int32)
    # integers: int32 distances while their squares fit, the (B*n, H, W) sums dominate
    pi = pos if reach is None else pos.astype(np.int32 if 2 * reach**2 < 2**31 else np.int64)
    dr = (pi[..., 0, None] - cells).reshape(b * n, grid_size)[order]
    dc = (pi[..., 1, None] - cells).reshape(b * n, grid_size)[order]
    in_range = links.linked(dr[:, :, None] ** 2 + dc[:, None, :] ** 2)  # (B*n, H, W)
    in_range &= act_flat[:, None, None]
    touched = np.logical_or.reduceat(in_range, starts, axis=0)  # (n_comp, H, W)

    base = np.bincount(comp_world, weights=s * (s - 1), minlength=b)  # (B,)
    world_starts = np.searchsorted(comp_world, np.arange(b))
    s_touch = np.add.reduceat(touched * s[:, None, None], world_starts, axis=0)
    pair_touch = np.add.reduceat(touched * (s * (s - 1))[:, None, None], world_starts, axis=0)
    n_act = act.sum(axis=1).astype(np.float64)  # the others; the relay makes n_act + 1
    total = base[:, None, None] + (1 + s_touch) * s_touch - pair_touch
    with np.errstate(invalid="ignore", divide="ignore"):
        field = total / ((n_act + 1) * n_act)[:, None, None]
    field[n_act == 0] = 1.0  # a relay alone is a connected network of one
    return field


def _field_disk(x: np.ndarray, y: np.ndarray,  # pragma: no cover - compiled
                active: np.ndarray, labels: np.ndarray, find: bool, bound: int,
                limit: int, out: np.ndarray) -> bool:
    """``fnc_field`` of B worlds of disk links, integer positions, into ``out`` (B, G, G).

    The same sums as the numpy path, world by world. With ``find`` the components are
    found here (union-find over the pairs with squared distance ``<= bound``, written into
    ``labels``), else ``labels`` are the caller's. Returns True, having done nothing, if a
    coordinate is beyond ``±limit``. Each component stamps the disks of its active nodes
    once per cell (``mark`` holds the last component that touched a cell; a world's nodes
    are visited grouped by component), so a cell adds ``s_k`` and ``s_k (s_k - 1)`` of
    every component in range of it. Integers throughout, so the field is the numpy path's
    to the bit.
    """
    b, n = x.shape
    g = out.shape[1]
    far = 0
    for w in range(b):
        for i in range(n):
            if min(x[w, i], y[w, i]) < -limit or max(x[w, i], y[w, i]) > limit:
                return True
            far = max(far, abs(x[w, i]), abs(y[w, i]))
    reach = far + g  # the largest offset from a node to a cell
    half = np.empty(reach + 1, np.int64)  # half[d]: min(isqrt(bound - d * d), reach)
    rad = -1
    for d in range(reach + 1):
        if d * d > bound:
            break
        rem = bound - d * d
        h = min(int(np.sqrt(rem)), reach + 1)  # exact below: h * h stays small
        while h * h > rem:
            h -= 1
        while h < reach and (h + 1) * (h + 1) <= rem:
            h += 1
        half[d] = min(h, reach)
        rad = d
    order = np.empty(n, np.int64)
    touch = np.empty((g, g), np.int64)
    pairs = np.empty((g, g), np.int64)
    mark = np.full((g, g), -1, np.int64)  # never cleared: components are numbered anew
    run = 0  # the component being stamped, counted over all worlds
    for w in range(b):
        touch[:] = 0
        pairs[:] = 0
        if find:  # labels[w, i]: the root of node i, linking each root to the smaller one
            for i in range(n):
                labels[w, i] = i
            for i in range(n):
                if active[w, i] == 0:
                    continue
                for j in range(i + 1, n):
                    dx = x[w, j] - x[w, i]
                    dy = y[w, j] - y[w, i]
                    if active[w, j] != 0 and dx * dx + dy * dy <= bound:
                        ri = i
                        while labels[w, ri] != ri:
                            ri = labels[w, ri]
                        rj = j
                        while labels[w, rj] != rj:
                            rj = labels[w, rj]
                        if ri != rj:
                            labels[w, max(ri, rj)] = min(ri, rj)
            for i in range(n):  # roots have smaller indices: one pass resolves them all
                labels[w, i] = labels[w, labels[w, i]]
        for i in range(n):  # nodes grouped by label: an insertion sort (n is small)
            node = i
            j = i
            while j > 0 and labels[w, order[j - 1]] > labels[w, node]:
                order[j] = order[j - 1]
                j -= 1
            order[j] = node
        base = 0
        n_act = 0
        i = 0
        while i < n:
            label = labels[w, order[i]]
            j = i
            s = 0
            while j < n and labels[w, order[j]] == label:
                s += active[w, order[j]]
                j += 1
            base += s * (s - 1)
            n_act += s
            for q in range(i, j):
                node = order[q]
                if active[w, node] == 0:
                    continue
                xi = x[w, node]
                yi = y[w, node]
                for r in range(max(0, xi - rad), min(g - 1, xi + rad) + 1):
                    h = half[abs(r - xi)]
                    for c in range(max(0, yi - h), min(g - 1, yi + h) + 1):
                        if mark[r, c] != run:
                            mark[r, c] = run
                            touch[r, c] += s
                            pairs[r, c] += s * (s - 1)
            run += 1
            i = j
        if n_act == 0:
            out[w] = 1.0  # a relay alone is a connected network of one
            continue
        denom = float((n_act + 1) * n_act)
        for r in range(g):
            for c in range(g):
                t = touch[r, c]
                out[w, r, c] = float(base + (1 + t) * t - pairs[r, c]) / denom
    return False


if numba is not None:
    _field_disk = compile_kernel(_field_disk, boundscheck=False)
