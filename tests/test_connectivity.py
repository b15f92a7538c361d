"""NC/FNC (Eqs. 6-7) against networkx, and the FNC field against brute-force relays."""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uanet_swarm import connectivity
from uanet_swarm.connectivity import (
    DiskLinks,
    LogDistanceLinks,
    adjacency,
    component_labels,
    components,
    fnc_field,
    network_connectivity,
)


def reference_connectivity(pos: np.ndarray, comm_range: float,
                           active: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """NC_i = (|component(i)| - 1) / (n - 1) over active nodes, by networkx."""
    n = len(pos)
    active = np.ones(n, bool) if active is None else active
    graph = nx.Graph()
    nodes = [i for i in range(n) if active[i]]
    graph.add_nodes_from(nodes)
    for i in nodes:
        for j in nodes:
            if i < j and np.hypot(*(pos[i] - pos[j]).astype(float)) <= comm_range + 1e-12:
                graph.add_edge(i, j)
    nc = np.zeros(n)
    n_act = len(nodes)
    for comp in nx.connected_components(graph):
        for i in comp:
            nc[i] = (len(comp) - 1) / max(n_act - 1, 1)
    fnc = nc.sum() / n_act if n_act > 1 else 1.0
    return nc, fnc


positions = st.integers(2, 40).flatmap(
    lambda n: arrays(np.int16, (n, 2), elements=st.integers(0, 31)))
# beyond the map: negative and wide coordinates take the int64 path of the distances
wide_positions = st.integers(2, 30).flatmap(
    lambda n: arrays(np.int32, (n, 2), elements=st.integers(-300, 300)))


@settings(max_examples=1500, deadline=None)
@given(pos=positions, comm_range=st.sampled_from([1.0, 1.5, 2.0, 3.0, 6.0, 9.5]))
def test_network_connectivity_matches_networkx(pos, comm_range):
    nc, fnc = network_connectivity(pos, comm_range)
    ref_nc, ref_fnc = reference_connectivity(pos, comm_range)
    np.testing.assert_allclose(nc, ref_nc, atol=1e-12)
    assert fnc == pytest.approx(ref_fnc, abs=1e-12)
    assert 0.0 <= fnc <= 1.0
    graph_connected = np.allclose(ref_nc, 1.0)
    assert (fnc == 1.0) == graph_connected


@settings(max_examples=300, deadline=None)
@given(pos=wide_positions, comm_range=st.sampled_from([6.0, 60.0, 250.0]))
def test_wide_and_negative_coordinates(pos, comm_range):
    nc, fnc = network_connectivity(pos, comm_range)
    ref_nc, ref_fnc = reference_connectivity(pos, comm_range)
    np.testing.assert_allclose(nc, ref_nc, atol=1e-12)
    assert fnc == pytest.approx(ref_fnc, abs=1e-12)
    assert network_connectivity(np.array([[-100, 0], [100, 0]]), 6.0)[1] == 0.0


@settings(max_examples=300, deadline=None)
@given(pos=positions, data=st.data())
def test_inactive_nodes_leave_the_network(pos, data):
    active = np.array(data.draw(st.lists(st.booleans(), min_size=len(pos),
                                         max_size=len(pos))))
    nc, fnc = network_connectivity(pos, 4.0, active=active)
    ref_nc, ref_fnc = reference_connectivity(pos, 4.0, active)
    np.testing.assert_allclose(nc, ref_nc, atol=1e-12)
    assert fnc == pytest.approx(ref_fnc, abs=1e-12)


def test_batch_equals_one_world_at_a_time():
    rng = np.random.default_rng(0)
    batch = rng.integers(0, 32, (64, 50, 2))
    nc, fnc = network_connectivity(batch, 6.0)
    assert nc.shape == (64, 50) and fnc.shape == (64,)
    for b in range(64):
        nc_b, fnc_b = network_connectivity(batch[b], 6.0)
        np.testing.assert_array_equal(nc[b], nc_b)
        assert fnc[b] == fnc_b


batches = st.tuples(st.integers(1, 6), st.integers(1, 40)).flatmap(
    lambda bn: st.tuples(
        st.one_of(arrays(np.int16, (*bn, 2), elements=st.integers(0, 31)),
                  arrays(np.int64, (*bn, 2), elements=st.integers(-30000, 30000)),
                  arrays(np.float64, (*bn, 2), elements=st.floats(-50, 50))),
        arrays(bool, bn)))


@settings(max_examples=500, deadline=None)
@given(batch=batches, links=st.sampled_from([DiskLinks(1.0), DiskLinks(6.0), DiskLinks(2.5),
                                              DiskLinks(9000.0), LogDistanceLinks()]))
def test_compiled_labels_equal_the_dense_path(batch, links):
    """The numba CSR pass and the dense link matrix give csgraph the same graph."""
    pos, active = batch
    want = components(adjacency(pos, links, active))
    np.testing.assert_array_equal(component_labels(pos, links, active), want)
    np.testing.assert_array_equal(component_labels(pos, links),
                                  components(adjacency(pos, links)))


def test_compiled_path_is_in_use():
    assert connectivity.numba is not None, "numba is a dependency: the fast path must load"
    assert connectivity._disk_radius(DiskLinks(6.0)) == 6.0
    assert connectivity._disk_radius(LogDistanceLinks()) == LogDistanceLinks().max_range


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    """Where numba finds no cache location (it raises at decoration), a kernel is
    compiled per process instead of failing the import."""
    import numba

    from uanet_swarm.core import compile_kernel

    njit = numba.njit

    def no_cache_dir(*args, **options):
        if options.get("cache"):
            raise RuntimeError("cannot cache function 'total': no locator available")
        return njit(*args, **options)

    monkeypatch.setattr(numba, "njit", no_cache_dir)

    def total(x):
        s = 0
        for v in x:
            s += v
        return s

    kernel = compile_kernel(total)
    assert kernel(np.arange(5)) == 10 and kernel is not total


def test_without_numba_the_dense_path_gives_the_same_connectivity(monkeypatch):
    rng = np.random.default_rng(3)
    batch = rng.integers(0, 32, (16, 50, 2)).astype(np.int16)
    want = network_connectivity(batch, 6.0)
    monkeypatch.setattr(connectivity, "numba", None)
    got = network_connectivity(batch, 6.0)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_labels_are_world_local_components():
    rng = np.random.default_rng(1)
    batch = rng.integers(0, 20, (8, 30, 2))
    labels = components(adjacency(batch, DiskLinks(4.0)))
    for b in range(8):
        assert np.all(labels[b] >= 0)
        others = np.delete(labels, b, axis=0)
        assert not np.isin(labels[b], others).any()  # no component spans two worlds


def test_connected_line_and_split_pair():
    line = np.array([[0, 0], [0, 6], [0, 12], [0, 18]])
    assert network_connectivity(line, 6.0)[1] == 1.0
    nc, fnc = network_connectivity(line, 5.9)
    assert fnc == 0.0 and np.all(nc == 0)
    pair = np.array([[0, 0], [3, 0]])  # 3 cells apart: range 2.9 squared is 8.41 < 9
    for positions in (pair, pair.astype(float)):  # integer cells take the compiled path
        assert network_connectivity(positions, 2.9)[1] == 0.0
        assert network_connectivity(positions, 3.0)[1] == 1.0
    two_pairs = np.array([[0, 0], [0, 1], [20, 20], [20, 21]])
    nc, fnc = network_connectivity(two_pairs, 2.0)
    np.testing.assert_allclose(nc, 1 / 3)
    assert fnc == pytest.approx(1 / 3)


def test_a_link_exactly_at_the_range_holds_for_lattice_ranges():
    """Linked when the distance is at most the range, also where ``range ** 2`` rounds
    below the lattice distance (``math.sqrt(13) ** 2`` is 12.999999999999998)."""
    import math

    checked = 0
    for k in range(1, 200):
        for a in range(math.isqrt(k) + 1):
            b = math.isqrt(k - a * a)
            if b * b != k - a * a:
                continue
            for comm_range in {math.sqrt(k), math.hypot(a, b)}:
                pair = np.array([[0, 0], [a, b]])
                far = np.array([[0, 0], [a, b + 1]])  # farther than the range
                for dtype in (np.int16, np.int64, np.float64):
                    assert network_connectivity(pair.astype(dtype), comm_range)[1] == 1.0, (
                        k, a, comm_range, dtype)
                    assert network_connectivity(far.astype(dtype), comm_range)[1] == 0.0
                field = fnc_field(pair[:1], comm_range, 16)
                assert field[a, b] == 1.0 and field[a, b + 1] == 0.0, (k, a, comm_range)
                checked += 1
            break
    assert checked > 50


def test_the_squared_bound_is_exact_for_float32_and_huge_ranges():
    """``DiskLinks.linked`` on float32 squared distances links exactly where
    ``sqrt(d2) <= range``; a range beyond every int64 distance links all, and one below
    a far pair's distance does not (no endless stepping at huge ranges)."""
    rng = np.random.default_rng(0)
    for _ in range(2000):  # float32 squared distances at the rounding boundary of r ** 2
        r = float(rng.uniform(0.5, 50))
        near = np.float32(r * r)
        d2 = np.array([np.nextafter(near, np.float32(0)), near,
                       np.nextafter(near, np.float32(np.inf))], np.float32)
        np.testing.assert_array_equal(DiskLinks(r).linked(d2),
                                      np.sqrt(d2.astype(np.float64)) <= r)
    assert DiskLinks(1000).linked(np.array([100, 40000], np.uint32)).all()  # unsigned too
    far = np.array([[0, 0], [2**30, 0]], np.int64)
    assert network_connectivity(far, 2.0**28)[1] == 0.0
    assert network_connectivity(far, 2.0**31)[1] == 1.0
    for r in (1e9, 1e13, 1e30):
        assert network_connectivity(np.array([[0, 0], [3, 4]]), r)[1] == 1.0
    with warnings.catch_warnings():  # beyond float32's range: no overflow in the bound
        warnings.simplefilter("error")
        top = np.finfo(np.float32).max
        d2 = np.array([0, 1e30, top, np.inf], np.float32)
        assert DiskLinks(1e20).linked(d2).tolist() == [True, True, True, False]


def test_bad_positions_rejected():
    with pytest.raises(ValueError, match="shape"):
        network_connectivity(np.zeros((3, 3)), 6.0)
    with pytest.raises(ValueError, match="comm_range"):
        network_connectivity(np.zeros((3, 2)), -1.0)


def brute_field(others: np.ndarray, comm_range: float, g: int,
                active: np.ndarray | None = None) -> np.ndarray:
    out = np.zeros((g, g))
    act = np.ones(len(others), bool) if active is None else active
    for r in range(g):
        for c in range(g):
            pos = np.vstack([others, [[r, c]]])
            out[r, c] = network_connectivity(pos, comm_range, active=np.r_[act, True])[1]
    return out


@pytest.mark.parametrize("seed", range(12))
def test_fnc_field_equals_brute_force_relay(seed):
    rng = np.random.default_rng(seed)
    g = 12
    others = rng.integers(0, g, (int(rng.integers(1, 25)), 2))
    active = rng.random(len(others)) > 0.15
    comm_range = float(rng.choice([1.5, 2.0, 3.0, 4.5]))
    field = fnc_field(others, comm_range, g, active=active)
    np.testing.assert_allclose(field, brute_field(others, comm_range, g, active), atol=1e-12)


def test_an_inactive_node_does_not_bridge_the_field():
    """Node 2 sits between nodes 0 and 1 but has crashed: the field is the one without
    it (a relay far away leaves FNC 0, where a bridge through node 2 would give 1/3)."""
    pos = np.array([[0, 0], [0, 4], [0, 2]])
    for positions in (pos, pos.astype(float)):
        field = fnc_field(positions, 2.0, 10, active=np.array([True, True, False]))
        np.testing.assert_array_equal(field, fnc_field(positions[:2], 2.0, 10))
        assert field[9, 9] == 0.0 and field[0, 2] == 1.0


@pytest.mark.parametrize("links", [2.5, LogDistanceLinks(cell_size_m=125.0)],
                         ids=["disk", "log-distance"])
def test_fnc_field_of_a_batch_with_its_own_inactive_nodes_and_float_positions(links):
    """Each world of a batch has its own inactive (crashed) nodes; positions off the cell
    grid; a link model as well as a range: every world's field is its brute force."""
    rng = np.random.default_rng(7)
    g, b, n = 10, 4, 14
    others = rng.uniform(0, g - 1, (b, n, 2))
    active = rng.random((b, n)) > 0.3
    active[0] = True  # one world with every node present
    assert len({tuple(a) for a in active}) == b
    field = fnc_field(others, links, g, active=active)
    assert all(len(np.unique(f)) > 3 for f in field)  # the relay's cell matters in each
    for w in range(b):
        np.testing.assert_allclose(field[w], brute_field(others[w], links, g, active[w]),
                                   atol=1e-12)


int_batches = st.tuples(st.integers(1, 5), st.integers(0, 30)).flatmap(
    lambda bn: st.tuples(
        st.one_of(arrays(np.int16, (*bn, 2), elements=st.integers(0, 15)),
                  arrays(np.int64, (*bn, 2), elements=st.integers(-40, 60))),
        arrays(bool, bn)))


@settings(max_examples=300, deadline=None)
@given(batch=int_batches, grid=st.integers(1, 16), given_labels=st.booleans(),
       links=st.sampled_from([DiskLinks(1.0), DiskLinks(2.5), DiskLinks(6.0),
                              DiskLinks(40.0), LogDistanceLinks(cell_size_m=125.0)]))
def test_compiled_fnc_field_equals_the_numpy_path_to_the_bit(batch, grid, given_labels,
                                                             links):
    """The compiled field (integer cells, disk links) against the numpy path: worlds with
    no node, no active node, nodes off the grid, the caller's labels or its own."""
    pos, active = batch
    labels = component_labels(pos, links, active) if given_labels else None
    if pos.shape[1] == 0:  # no other node: a relay alone is a network of one
        want = np.ones((pos.shape[0], grid, grid))
    else:
        reach = connectivity._integer_reach(pos, grid)
        want = connectivity._field_numpy(pos, links, grid, active, labels, reach)
    np.testing.assert_array_equal(fnc_field(pos, links, grid, active, labels), want)
    np.testing.assert_array_equal(fnc_field(pos.astype(float), links, grid, active, labels),
                                  want)  # the numpy path itself, on float positions


@pytest.mark.parametrize("pos, comm_range, grid", [
    ([[50_000, 0], [0, 0]], 1.0, 3),  # far off the grid: int32 squares would overflow
    ([[1, 1], [2, 2], [0, 3]], 1e10, 4),  # a range past int64's squares
    ([[-(2**20), 0], [0, 0]], 2.0, 5),  # the furthest coordinate allowed
])
def test_fnc_field_far_cells_and_huge_ranges_are_exact(pos, comm_range, grid):
    pos = np.array(pos, np.int64)
    want = brute_field(pos, comm_range, grid)
    np.testing.assert_allclose(fnc_field(pos, comm_range, grid), want, atol=1e-12)
    np.testing.assert_allclose(fnc_field(pos.astype(float), comm_range, grid), want,
                               atol=1e-12)


def test_fnc_field_refuses_what_it_cannot_compute_exactly():
    ok = np.zeros((2, 2), np.int64)
    for far in (np.array([[2**20 + 1, 0], [0, 0]]), np.array([[0, 0], [2**63, 0]], np.uint64)):
        with pytest.raises(ValueError, match=r"within ±2\*\*20 cells, got"):
            fnc_field(far, 6.0, 4)
    with pytest.raises(ValueError, match="labels must be integers, got dtype float64"):
        fnc_field(ok, 6.0, 4, labels=np.array([0.2, 0.7]))
    with pytest.raises(ValueError, match=r"labels must be in 0..1 \(B \* n\), got 5"):
        fnc_field(ok, 6.0, 4, labels=np.array([0, 5]))
    with pytest.raises(ValueError, match="one entry per node"):
        fnc_field(ok, 6.0, 4, labels=np.array([0, 0, 1]))
    empty = fnc_field(np.zeros((2, 0, 2), np.int16), 6.0, 3, labels=np.zeros((2, 0), int))
    np.testing.assert_array_equal(empty, np.ones((2, 3, 3)))  # no node, no label: fine


def test_fnc_field_reads_labels_it_may_not_write():
    pos = np.array([[0, 0], [1, 0], [5, 5]])
    labels = np.array([0, 0, 2], np.int64)
    labels.setflags(write=False)  # e.g. a view of another array
    want = fnc_field(pos, 6.0, 4)
    np.testing.assert_array_equal(fnc_field(pos, 6.0, 4, labels=labels), want)
    np.testing.assert_array_equal(labels, [0, 0, 2])


def test_fnc_field_of_cells_takes_the_compiled_path(monkeypatch):
    def numpy_path(*args):
        raise AssertionError("the numpy path ran")

    monkeypatch.setattr(connectivity, "_field_numpy", numpy_path)
    fnc_field(np.zeros((3, 2), np.int16), 6.0, 8)  # no AssertionError
    with pytest.raises(AssertionError, match="numpy path"):
        fnc_field(np.zeros((3, 2)), 6.0, 8)  # float positions: numpy


def test_fnc_field_batched_and_default_size():
    rng = np.random.default_rng(5)
    batch = rng.integers(0, 32, (3, 49, 2))
    field = fnc_field(batch, 6.0, 32)
    assert field.shape == (3, 32, 32)
    for b in range(3):
        np.testing.assert_array_equal(field[b], fnc_field(batch[b], 6.0, 32))
    spot = [(0, 0), (31, 31), (15, 16)]
    for r, c in spot:
        pos = np.vstack([batch[1], [[r, c]]])
        assert field[1, r, c] == pytest.approx(network_connectivity(pos, 6.0)[1], abs=1e-12)


def _received_dbm(d_m: float, exponent: float = 3.0) -> float:
    """Mininet-WiFi's logDistance model at its station defaults, written out: 14 dBm, two
    5 dBi antennas, 2.412 GHz, free-space loss at d0 = 1 m, then ``10 n log10(d / d0)``."""
    if d_m == 0.0:
        return np.inf  # two nodes on one cell
    wavelength = 299_792_458.0 / 2.412e9
    return 14.0 + 5.0 + 5.0 - (20.0 * np.log10(4.0 * np.pi / wavelength)
                               + 10.0 * exponent * np.log10(d_m))


def test_log_distance_links_reduce_to_a_disk():
    links = LogDistanceLinks()  # 25 m cells
    # 24 dBm + 91 dB of sensitivity - 40.09 dB at 1 m = 74.9 dB = 30 log10(313.9 m)
    assert links.max_range == pytest.approx(313.92 / 25.0, abs=1e-3)
    assert _received_dbm(25.0 * links.max_range) == pytest.approx(-91.0, abs=1e-9)
    r = int(np.floor(links.max_range))  # 12
    for gap, fnc in ((r, 1.0), (r + 1, 0.0)):  # the range's edge, both sides
        assert network_connectivity(np.array([[0, 0], [gap, 0]]), links)[1] == fnc
        assert network_connectivity(np.array([[3, 3], [3 + gap, 3]]), links)[1] == fnc
    # NC of random swarms: links where the received power reaches the sensitivity
    rng = np.random.default_rng(0)
    for exponent in (2.8, 3.0, 3.5):  # ranges of 19, 12.6 and 5.5 cells
        model = LogDistanceLinks(exponent=exponent)
        for _ in range(20):
            pos = rng.integers(0, 60, (25, 2))
            graph = nx.Graph()
            graph.add_nodes_from(range(len(pos)))
            graph.add_edges_from(
                (i, j) for i in range(len(pos)) for j in range(i + 1, len(pos))
                if _received_dbm(25.0 * np.hypot(*(pos[i] - pos[j]).astype(float)),
                                 exponent) >= -91.0 - 1e-9)
            expected = np.zeros(len(pos))
            for comp in nx.connected_components(graph):
                expected[list(comp)] = (len(comp) - 1) / (len(pos) - 1)
            np.testing.assert_allclose(network_connectivity(pos, model)[0], expected)
    with pytest.raises(ValueError, match="exponent"):
        LogDistanceLinks(exponent=0)
