"""Replay of real flight tracks as the swarm's motion (paper, Section 4).

Processing, from position reports (``adsb.Reports``) to a ``ReplayTracks`` dataset:

1. drop on-ground reports (a landed aircraft leaves the swarm) and altitude glitches;
2. project latitude/longitude onto a local plane around the region's centre;
3. per aircraft, drop position spikes (implied speed over ``max_speed_kt`` both into and
   out of a report) and split the track at gaps longer than ``gap_s``;
4. resample every flight at the env's step interval ``step_s`` on one shared time grid;
5. keep the parts inside the square region (``side_km`` around the centre), each one a
   *track*, labelled with one of the paper's four patterns (Fig. 4, ``label_track``);
6. cut the time line into blocks of ``block_s``; every ``test_every``-th block is test
   time, the others training time, and the first ``guard_s`` of every run of same-split
   blocks is dropped, so no test frame is within ``guard_s`` of a training frame.

``ReplayMobility`` turns a dataset into episodes on any grid: coordinates in the region
scale onto the ``grid_size`` x ``grid_size`` map, and a node that would move more than
``max_speed`` cells in a step lags behind its track until it catches up. An episode starts
at a random frame of its split's time line: the slots replay the tracks flying at that
frame; when there are fewer than ``n_nodes`` (at the default 49 there always are: the data has 1-12
aircraft at a time in the region, 6.1 on average), the other slots replay tracks of the same split
time-shifted, from a random point of their flight (the paper "rescaled the number of
nodes"). When a slot's flight leaves the region or lands, the slot is handed over to a
real flight of that moment not yet replayed, or else to another track from its start.
"""

from __future__ import annotations

import heapq
import json
import zipfile
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from uanet_swarm.core import is_finite_real
from uanet_swarm.mobility.adsb import Reports
from uanet_swarm.mobility.base import PATTERNS, SPLITS, MobilityEpisode, Split

EARTH_RADIUS_KM = 6371.0
KT_TO_KMS = 1.852 / 3600.0
#: Airports drawn on the map (name, latitude, longitude).
AIRPORTS = (("LFPG", 49.0097, 2.5479), ("LFPO", 48.7233, 2.3794), ("LFPB", 48.9694, 2.4414))
SHIPPED = Path(__file__).resolve().parent.parent / "data" / "paris_tracks.npz"
#: The same reports built with ``ReplayConfig(stale_s=20)`` (``paris-v2``, docs/mobility.md).
SHIPPED_V2 = SHIPPED.with_name("paris_tracks_v2.npz")
#: Reports spanning more than this are refused: the time line has a frame per step of
#: the span, so one wrong timestamp (0, or 1e30) would make it decades long.
MAX_SPAN_S = 31 * 86400.0


@dataclass(frozen=True)
class ReplayConfig:
    """How position reports become replayed tracks."""

    centre_lat: float = 49.0097
    """Region centre latitude (deg): Paris-Charles de Gaulle (LFPG), as in the paper."""
    centre_lon: float = 2.5479
    """Region centre longitude (deg)."""
    side_km: float = 50.0
    """Side of the square region mapped onto the grid (km; 32 cells of 1.56 km)."""
    step_s: float = 6.0
    """Seconds of real time per env step (the fastest 1 % of moves: 0.8-1 cell per step)."""
    gap_s: float = 60.0
    """A track is split where reports are further apart than this (s)."""
    max_speed_kt: float = 700.0
    """Reports implying a faster jump both in and out are glitches and dropped (kt)."""
    max_altitude_ft: float = 60000.0
    """Altitudes above this are glitches (set to unknown)."""
    low_ft: float = 2500.0
    """A track end below this altitude is at an airport (landing or take-off)."""
    edge_frac: float = 0.06
    """A track end within this fraction of the side from the border enters/leaves there."""
    min_steps: int = 6
    """Tracks shorter than this many steps are dropped."""
    block_s: float = 300.0
    """Length of the time blocks assigned to the train or test split (s)."""
    test_every: int = 4
    """Every ``test_every``-th block is test time (paper: 1615 test vs 4440 train)."""
    guard_s: float = 60.0
    """Dropped at the start of every run of same-split blocks (s)."""
    stale_s: float | None = None
    """Reports of an aircraft that stays at exactly one position this long (s) or longer
    are treated as on the ground: stale state vectors after touchdown, sent airborne
    (docs/mobility.md, Known limits). None (the default, and the shipped replay's
    setting): kept."""

    def __post_init__(self) -> None:
        for name in ("side_km", "step_s", "gap_s", "max_speed_kt", "block_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"invalid {name}={getattr(self, name)!r}: must be > 0")
        if not -90 <= self.centre_lat <= 90 or not -180 <= self.centre_lon <= 180:
            raise ValueError("region centre is not a latitude/longitude")
        if self.test_every < 2 or self.min_steps < 2:
            raise ValueError("test_every and min_steps must be >= 2")
        if not 0 <= self.guard_s < self.block_s:
            raise ValueError("guard_s must be in [0, block_s)")
        if self.stale_s is not None and not (is_finite_real(self.stale_s)
                                             and self.stale_s > 0):
            raise ValueError(f"invalid stale_s={self.stale_s!r}: must be None or a number > 0")


@dataclass(frozen=True)
class ReplayTracks:
    """Resampled tracks in region coordinates, ready to replay.

    Attributes:
        uv: float32 ``(n_points, 2)`` (row, col) position as a fraction of the region
            side, row 0 at the north edge, in [0, 1).
        start: int32 ``(n_tracks,)`` first frame of each track on its split's time line.
        length: int32 ``(n_tracks,)`` frames of each track; track k's points are
            ``uv[offset[k]:offset[k] + length[k]]``.
        split: int8 ``(n_tracks,)`` 0 train, 1 test.
        pattern: int8 ``(n_tracks,)`` index into ``PATTERNS``.
        flight: int32 ``(n_tracks,)`` the region pass (before block cutting) it belongs to.
        epoch: float64 ``(n_tracks,)`` real time (s since the epoch) of each first frame.
        frames: int32 ``(2,)`` frames on the train and test time lines.
        airports: float32 ``(n_airports, 2)`` airport (row, col) fractions in the region.
        config: the ``ReplayConfig`` that built it.
    """

    uv: np.ndarray
    start: np.ndarray
    length: np.ndarray
    split: np.ndarray
    pattern: np.ndarray
    flight: np.ndarray
    epoch: np.ndarray
    frames: np.ndarray
    airports: np.ndarray
    config: ReplayConfig

    def __post_init__(self) -> None:
        """Check the arrays agree with each other (a file is replayed by index, so a
        damaged one would fail far from here or replay nonsense): ``ValueError`` naming
        the array."""
        def fail(name: str, why: str) -> None:
            raise ValueError(f"array {name!r} {why}")

        def kind(name: str, kinds: str, shape: tuple[int | None, ...]) -> np.ndarray:
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype.kind not in kinds or \
                    value.ndim != len(shape) or any(
                        want is not None and got != want for got, want in zip(value.shape,
                                                                              shape)):
                fail(name, f"must be {'a float' if kinds == 'f' else 'an int'} array of shape "
                           f"{tuple('n' if d is None else d for d in shape)}, got "
                           f"{getattr(value, 'dtype', type(value).__name__)} "
                           f"{getattr(value, 'shape', '')}")
            return value

        n = kind("length", "iu", (None,)).shape[0]
        for name in ("start", "split", "pattern", "flight"):
            kind(name, "iu", (n,))
        uv, epoch = kind("uv", "f", (None, 2)), kind("epoch", "f", (n,))
        frames, airports = kind("frames", "iu", (2,)), kind("airports", "f", (None, 2))
        if n == 0:
            fail("length", "is empty: no tracks")
        if (self.length < 1).any() or int(self.length.sum()) != len(uv):
            fail("length", f"must be >= 1 and sum to the {len(uv)} points of 'uv'")
        if not (np.isfinite(uv).all() and (uv >= 0).all() and (uv <= 1).all()):
            fail("uv", "must hold region fractions in [0, 1]")
        if not (np.isfinite(airports).all() and (airports >= 0).all() and
                (airports <= 1).all()):
            fail("airports", "must hold region fractions in [0, 1]")
        if not np.isfinite(epoch).all():
            fail("epoch", "must be finite")
        if not np.isin(self.split, (0, 1)).all():
            fail("split", "must be 0 (train) or 1 (test)")
        if ((self.pattern < 0) | (self.pattern >= len(PATTERNS))).any():
            fail("pattern", f"must index PATTERNS {PATTERNS}")
        if (frames < 0).any() or (self.start < 0).any() or \
                (self.start + self.length > frames[self.split]).any():
            fail("start", "must place every track within its split's frames")

    @property
    def offset(self) -> np.ndarray:
        return np.r_[0, np.cumsum(self.length)[:-1]].astype(np.int64)

    def flight_patterns(self) -> np.ndarray:
        """Pattern of every region pass (one per flight, before block cutting)."""
        _, first = np.unique(self.flight, return_index=True)
        return self.pattern[first]

    def flying(self, split: Split) -> np.ndarray:
        """Tracks flying at each frame of the split's time line (real concurrency)."""
        m = self.split == SPLITS.index(split)
        frames = np.arange(self.frames[SPLITS.index(split)])[:, None]
        start = self.start[m][None]
        return ((start <= frames) & (frames < start + self.length[m][None])).sum(axis=1)

    def save(self, path: str | Path) -> None:
        config = asdict(self.config)
        if config["stale_s"] is None:  # a later setting, off: files as before it came
            del config["stale_s"]
        np.savez_compressed(
            path, uv=self.uv, start=self.start, length=self.length, split=self.split,
            pattern=self.pattern, flight=self.flight, epoch=self.epoch, frames=self.frames,
            airports=self.airports, config=np.array(json.dumps(config)))

    @classmethod
    def load(cls, path: str | Path) -> ReplayTracks:
        """A dataset written by :meth:`save`; anything else raises ``ValueError`` naming
        the file (arrays are read without pickle)."""
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such replay dataset")
        try:
            if not zipfile.is_zipfile(path):
                raise ValueError("not a zip archive")
            with np.load(path, allow_pickle=False) as z:
                config = ReplayConfig(**json.loads(str(z["config"])))
                return cls(uv=z["uv"], start=z["start"], length=z["length"], split=z["split"],
                           pattern=z["pattern"], flight=z["flight"], epoch=z["epoch"],
                           frames=z["frames"],
                           airports=z["airports"], config=config)
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: not a replay dataset (.npz written by `uanet-swarm "
                             f"data build`): {type(e).__name__}: {e}") from None


# -- processing --------------------------------------------------------------------------------

def project(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Equirectangular projection to km east/north of (lat0, lon0); exact enough at 100 km."""
    x = EARTH_RADIUS_KM * np.radians(lon - lon0) * np.cos(np.radians(lat0))
    y = EARTH_RADIUS_KM * np.radians(lat - lat0)
    return np.stack([x, y], axis=-1)


def drop_glitches(t: np.ndarray, xy: np.ndarray, max_kms: float) -> np.ndarray:
    """Mask of the reports to keep: drops spikes, reports too fast both in and out."""
    keep = np.ones(t.size, bool)
    for _ in range(3):  # a spike of two reports needs two passes
        idx = np.flatnonzero(keep)
        if idx.size < 3:
            break
        d = np.hypot(*np.diff(xy[idx], axis=0).T)
        v = d / np.maximum(np.diff(t[idx]), 1e-3)
        fast = v > max_kms
        spike = np.r_[fast[0] & ~fast[1], fast[:-1] & fast[1:], fast[-1] & ~fast[-2]]
        if not spike.any():
            break
        keep[idx[spike]] = False
    return keep


def label_track(xy_frac: np.ndarray, altitude: np.ndarray, cfg: ReplayConfig) -> int:
    """One of the paper's four patterns (Fig. 4) for a track in the region.

    ``xy_frac`` are (row, col) region fractions, ``altitude`` feet (NaN unknown). A track
    that ends low inside the region lands; one that starts low inside it and climbs takes
    off; one that enters and leaves at the border on a near-straight path goes straight
    through; any other flies in without landing (holds, turns back, or ends in the air).
    """
    def near_edge(p: np.ndarray) -> bool:
        return bool(min(p.min(), 1.0 - p.max()) < cfg.edge_frac)

    alt = altitude[np.isfinite(altitude)]
    start_alt = alt[0] if alt.size else np.nan
    end_alt = alt[-1] if alt.size else np.nan
    enters, leaves = near_edge(xy_frac[0]), near_edge(xy_frac[-1])
    if not leaves and end_alt < cfg.low_ft and not end_alt > start_alt:
        return PATTERNS.index("land")
    if not enters and start_alt < cfg.low_ft and end_alt > start_alt:
        return PATTERNS.index("take_off")
    path = np.hypot(*np.diff(xy_frac, axis=0).T).sum()
    chord = np.hypot(*(xy_frac[-1] - xy_frac[0]))
    if enters and leaves and chord >= 0.85 * path:
        return PATTERNS.index("straight")
    return PATTERNS.index("fly_in")


def _runs(mask: ArrayLike) -> list[tuple[int, int]]:
    """(start, stop) of the runs of True in a 1-D mask."""
    d = np.diff(np.r_[0, np.asarray(mask, np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _check_span(reports: Reports) -> None:
    """``ValueError`` naming the earliest and latest reports if they are further apart than
    :data:`MAX_SPAN_S` (one of them has a wrong timestamp)."""
    lo, hi = int(np.argmin(reports.timestamp)), int(np.argmax(reports.timestamp))
    span = float(reports.timestamp[hi] - reports.timestamp[lo])
    if span <= MAX_SPAN_S:
        return

    def report(i: int) -> str:
        t = float(reports.timestamp[i])
        try:
            when = datetime.fromtimestamp(t, timezone.utc).isoformat()
        except (OverflowError, OSError, ValueError):
            when = f"{t:g} s since the epoch"
        return f"aircraft {reports.icao24_names[reports.aircraft[i]]} at {when}"

    raise ValueError(f"the position reports span {span / 86400:.4g} days, more than "
                     f"{MAX_SPAN_S / 86400:g}: the earliest ({report(lo)}) or the latest "
                     f"({report(hi)}) has a wrong timestamp")


def stale_reports(reports: Reports, stale_s: float) -> np.ndarray:
    """bool per report: part of a run of one aircraft's reports at exactly one position
    that lasts ``stale_s`` seconds or more (an aircraft in flight never holds still)."""
    ac, t = reports.aircraft, reports.timestamp
    same = np.r_[False, (ac[1:] == ac[:-1]) & (reports.latitude[1:] == reports.latitude[:-1])
                 & (reports.longitude[1:] == reports.longitude[:-1])]
    run = np.cumsum(~same)  # one id per run of identical positions (reports are sorted)
    first = np.flatnonzero(~same)
    last = np.r_[first[1:], len(t)] - 1
    lasting = t[last] - t[first] >= stale_s
    return lasting[run - 1]


def build_tracks(reports: Reports, cfg: ReplayConfig | None = None) -> ReplayTracks:
    """Process position reports into replayable tracks (steps 1-6 of the module doc)."""
    cfg = cfg or ReplayConfig()
    if len(reports) == 0:
        raise ValueError("no position reports to build tracks from")
    _check_span(reports)
    airborne = reports.onground != 1
    if cfg.stale_s is not None:
        airborne &= ~stale_reports(reports, cfg.stale_s)
    t_all = reports.timestamp[airborne]
    alt_all = np.where(reports.altitude[airborne] > cfg.max_altitude_ft, np.nan,
                       reports.altitude[airborne])
    xy_all = project(reports.latitude[airborne], reports.longitude[airborne],
                     cfg.centre_lat, cfg.centre_lon)
    ac = reports.aircraft[airborne]
    t0 = np.floor(reports.timestamp.min() / cfg.step_s) * cfg.step_s
    n_frames = int(np.floor((reports.timestamp.max() - t0) / cfg.step_s)) + 1
    half = cfg.side_km / 2

    # Block of every frame, its split, and the frame's place on its split's time line.
    frame_t = t0 + cfg.step_s * np.arange(n_frames)
    block = ((frame_t - t0) // cfg.block_s).astype(np.int64)
    frame_split = (block % cfg.test_every == cfg.test_every - 1).astype(np.int8)
    run_start = np.r_[True, frame_split[1:] != frame_split[:-1]]
    run_t0 = frame_t[np.maximum.accumulate(np.where(run_start, np.arange(n_frames), 0))]
    usable = frame_t - run_t0 >= cfg.guard_s
    timeline = np.full(n_frames, -1, np.int64)
    frames = np.zeros(2, np.int32)
    for s in (0, 1):
        m = usable & (frame_split == s)
        timeline[m] = np.arange(m.sum())
        frames[s] = m.sum()

    uv_parts, start, length, split, pattern, flight, epoch = [], [], [], [], [], [], []
    n_flight = 0
    bounds = np.flatnonzero(np.r_[True, ac[1:] != ac[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        t, xy, alt = t_all[a:b], xy_all[a:b], alt_all[a:b]
        keep = drop_glitches(t, xy, cfg.max_speed_kt * KT_TO_KMS)
        t, xy, alt = t[keep], xy[keep], alt[keep]
        cuts = np.flatnonzero(np.diff(t) > cfg.gap_s) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, t.size], strict=True):
            if hi - lo < 2:
                continue
            k = np.arange(np.ceil((t[lo] - t0) / cfg.step_s), np.floor((t[hi - 1] - t0)
                                                                       / cfg.step_s) + 1)
            k = k.astype(np.int64)
            if k.size < cfg.min_steps:
                continue
            tk = t0 + cfg.step_s * k
            x = np.interp(tk, t[lo:hi], xy[lo:hi, 0])
            y = np.interp(tk, t[lo:hi], xy[lo:hi, 1])
            ok = np.isfinite(alt[lo:hi])
            z = np.interp(tk, t[lo:hi][ok], alt[lo:hi][ok]) if ok.sum() >= 1 else \
                np.full(k.size, np.nan)
            rc = np.stack([(half - y) / cfg.side_km, (x + half) / cfg.side_km], axis=1)
            inside = (rc >= 0).all(axis=1) & (rc < 1).all(axis=1)
            for r0, r1 in _runs(inside):
                if r1 - r0 < cfg.min_steps:
                    continue
                label = label_track(rc[r0:r1], z[r0:r1], cfg)
                # Cut the pass where the split changes or the guard drops frames.
                tl = timeline[k[r0:r1]]
                sp = frame_split[k[r0:r1]]
                piece = np.r_[True, (sp[1:] != sp[:-1]) | (np.diff(tl) != 1)]
                ids = np.cumsum(piece)
                for pid in np.unique(ids[tl >= 0]):
                    m = (ids == pid) & (tl >= 0)
                    if m.sum() < cfg.min_steps:
                        continue
                    uv_parts.append(rc[r0:r1][m].astype(np.float32))
                    start.append(int(tl[m][0]))
                    length.append(int(m.sum()))
                    split.append(int(sp[m][0]))
                    pattern.append(label)
                    flight.append(n_flight)
                    epoch.append(float(tk[r0:r1][m][0]))
                n_flight += 1
    if not uv_parts:
        raise ValueError("no flight stays in the region long enough to make a track")
    airports = []
    for _, lat, lon in AIRPORTS:
        x, y = project(np.array(lat), np.array(lon), cfg.centre_lat, cfg.centre_lon)
        cell = ((half - y) / cfg.side_km, (x + half) / cfg.side_km)
        if 0 <= cell[0] < 1 and 0 <= cell[1] < 1:
            airports.append(cell)
    return ReplayTracks(
        uv=np.concatenate(uv_parts), start=np.array(start, np.int32),
        length=np.array(length, np.int32), split=np.array(split, np.int8),
        pattern=np.array(pattern, np.int8), flight=np.array(flight, np.int32),
        epoch=np.array(epoch, np.float64),
        frames=frames, airports=np.array(airports, np.float32).reshape(-1, 2), config=cfg)


# -- replay ------------------------------------------------------------------------------------

def to_cells(uv: np.ndarray, grid_size: int, max_speed: int) -> np.ndarray:
    """Cells of a track on the grid, lagging where it would move over ``max_speed``."""
    cells = np.clip(np.floor(uv * grid_size), 0, grid_size - 1).astype(np.int64)
    if cells.shape[0] < 2 or np.abs(np.diff(cells, axis=0)).max() <= max_speed:
        return cells
    out = cells.copy()
    for k in range(1, len(out)):
        out[k] = out[k - 1] + np.clip(cells[k] - out[k - 1], -max_speed, max_speed)
    return out


def _distinct_fill(rng: np.random.Generator, pool: _Pool, fill: list[int], offsets: list[int],
                   taken: set[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """The filler slots' (track, point) draws with each repeat of a pair already taken
    (by a real flight or an earlier slot) drawn again, as the first draw was. Once every
    pair of the split is taken (more slots than points), the rest keep their first draw,
    repeats included, as ``paris`` does."""
    capacity = sum(pool.lengths)
    for i, pair in enumerate(zip(fill, offsets)):
        while pair in taken and len(taken) < capacity:
            k = int(rng.choice(len(pool.lengths), p=pool.by_length))
            pair = (k, int(rng.integers(pool.lengths[k])))
        fill[i], offsets[i] = pair
        taken.add(pair)
    return np.array(fill, np.int64), np.array(offsets, np.int64)


@dataclass(frozen=True)
class _Pool:
    start: np.ndarray
    end: np.ndarray
    length: np.ndarray
    pattern: np.ndarray
    cells: list[np.ndarray]
    frames: int
    live: np.ndarray  # bool (frames, tracks): the track is in the air at that frame
    # what ``episode`` reads in its loop, as Python ints and flat arrays (no numpy scalars)
    by_length: np.ndarray  # a track's share of all frames
    live_at: list[list[int]]  # the tracks in the air at each frame, ascending
    flat_cells: np.ndarray  # every track's cells, one after the other
    first_cell: list[int]  # where each track's cells start in ``flat_cells``
    lengths: list[int]
    starts: list[int]


def is_zip(path: Path) -> bool:
    """The file starts as a zip archive does (an ``.npz`` saved without its suffix)."""
    try:
        with path.open("rb") as f:
            return f.read(4) == b"PK\x03\x04"
    except OSError:
        return False


@dataclass(frozen=True, eq=False)
class ReplayMobility:
    """Episodes replayed from real tracks (the ``Mobility`` interface).

    Attributes:
        tracks: the processed dataset (``ReplayTracks``).
        max_speed: most cells a node moves per step.
        distinct_slots: no two slots ever fly one track at one point (``paris-v2``): the
            filler slots are drawn without repeating a (track, point) pair, and a
            handover takes only a track no slot flies (while there are more pairs, or
            tracks, than slots: beyond that they repeat). False (``paris``, the results of
            the docs): as first shipped, where two slots can coincide (docs/mobility.md,
            Known limits).
    """

    tracks: ReplayTracks
    max_speed: int = 1
    distinct_slots: bool = False
    _pools: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def paris(cls) -> ReplayMobility:
        """The shipped Paris replay (``uanet_swarm/data/paris_tracks.npz``)."""
        return cls(ReplayTracks.load(SHIPPED))

    @classmethod
    def paris_v2(cls) -> ReplayMobility:
        """``paris-v2``: the Paris reports without stale reports after touchdown
        (``paris_tracks_v2.npz``), replayed with ``distinct_slots``."""
        return cls(ReplayTracks.load(SHIPPED_V2), distinct_slots=True)

    @classmethod
    def from_file(cls, path: str | Path, config: ReplayConfig | None = None) -> ReplayMobility:
        """A built dataset (``.npz``, or any zip archive: numpy's format) or a file of ADS-B
        reports, processed with ``config``."""
        path = Path(path)
        if path.suffix.lower() == ".npz" or (not path.suffix and is_zip(path)):
            return cls(ReplayTracks.load(path))
        from uanet_swarm.mobility.adsb import load_reports
        return cls(build_tracks(load_reports(path), config))

    def _pool(self, split: Split, grid_size: int) -> _Pool:
        key = (split, grid_size)
        if key not in self._pools:
            tr = self.tracks
            s = SPLITS.index(split)
            idx = np.flatnonzero(tr.split == s)
            if idx.size == 0:
                raise ValueError(f"the replay has no {split} tracks")
            off = tr.offset
            cells = [to_cells(tr.uv[off[k]:off[k] + tr.length[k]], grid_size, self.max_speed)
                     for k in idx]
            start = tr.start[idx].astype(np.int64)
            end = (tr.start[idx] + tr.length[idx]).astype(np.int64)
            frame = np.arange(int(tr.frames[s]))[:, None]
            length = tr.length[idx].astype(np.int64)
            live = (start <= frame) & (frame < end)
            self._pools[key] = _Pool(
                start=start, end=end, length=length, pattern=tr.pattern[idx], cells=cells,
                frames=int(tr.frames[s]), live=live, by_length=length / length.sum(),
                live_at=[np.flatnonzero(row).tolist() for row in live],
                flat_cells=np.concatenate(cells).astype(np.int16),
                first_cell=np.concatenate([[0], np.cumsum(length)[:-1]]).tolist(),
                lengths=length.tolist(), starts=start.tolist())
        return self._pools[key]

    def episode(self, rng: np.random.Generator, n_nodes: int, n_steps: int, grid_size: int,
                split: Split) -> MobilityEpisode:
        """One window of the split's time line from a random start frame (docs/mobility.md).

        The aircraft in the air at the start frame fly their slots at their real time; the
        other slots fly tracks drawn in proportion to their length, from a random point
        (uniform over frames). When a slot's track ends, the slot takes a track in the air
        at that frame that no slot flies, else a random track from its start (a
        handover). The loop records each slot's pieces; one gather writes them all.
        """
        pool = self._pool(split, grid_size)
        n_tracks = len(pool.lengths)
        lengths, starts, first_cell = pool.lengths, pool.starts, pool.first_cell
        steps = n_steps + 1
        handover = np.zeros((steps, n_nodes), bool)
        in_use = [0] * n_tracks  # slots flying each track (distinct_slots counts them)
        current = [0] * n_nodes
        pieces: list[tuple[int, int, int, int]] = []  # (slot, row, first cell, rows)
        events: list[tuple[int, int]] = []
        tau = int(rng.integers(pool.frames))

        def assign(slot: int, t: int, k: int, offset: int) -> None:
            take = min(lengths[k] - offset, steps - t)
            pieces.append((slot, t, first_cell[k] + offset, take))
            in_use[k] = in_use[k] + 1 if self.distinct_slots else 1
            current[slot] = k
            if t + take < steps:
                heapq.heappush(events, (t + take, slot))

        def flying(frame: int) -> list[int]:
            return [k for k in pool.live_at[frame] if not in_use[k]]

        real = flying(tau)
        if len(real) > n_nodes:
            real = np.sort(rng.choice(real, n_nodes, replace=False)).tolist()
        for slot, k in enumerate(real):
            assign(slot, 0, k, tau - starts[k])
        fill = rng.choice(n_tracks, n_nodes - len(real), p=pool.by_length)  # uniform over frames
        offsets = rng.integers(pool.length[fill])
        if self.distinct_slots:
            fill, offsets = _distinct_fill(rng, pool, fill.tolist(), offsets.tolist(),
                                           {(k, tau - starts[k]) for k in real})
        for slot, k, offset in zip(range(len(real), n_nodes), fill.tolist(), offsets.tolist()):
            assign(slot, 0, k, offset)
        patterns = pool.pattern[current].astype(np.int8)
        while events:
            t, slot = heapq.heappop(events)
            in_use[current[slot]] = in_use[current[slot]] - 1 if self.distinct_slots else 0
            frame = (tau + t) % pool.frames
            real = flying(frame)
            if real:
                k = real[rng.integers(len(real))]
                assign(slot, t, k, frame - starts[k])
            elif self.distinct_slots:  # a track no slot flies, from its start
                free = [k for k in range(n_tracks) if not in_use[k]] or list(range(n_tracks))
                assign(slot, t, free[int(rng.integers(len(free)))], 0)
            else:
                assign(slot, t, int(rng.integers(n_tracks)), 0)
            handover[t, slot] = True
        slot_of, row_of, cell_of, rows = np.array(pieces, np.int64).reshape(-1, 4).T
        within = np.arange(int(rows.sum())) - np.repeat(np.cumsum(rows) - rows, rows)
        positions = np.empty((steps, n_nodes, 2), np.int16)
        positions[np.repeat(row_of, rows) + within, np.repeat(slot_of, rows)] = (
            pool.flat_cells[np.repeat(cell_of, rows) + within])
        airports = np.clip(np.floor(self.tracks.airports * grid_size), 0, grid_size - 1)
        return MobilityEpisode(positions, patterns, airports.astype(np.int16), handover)

    def windows(self, split: Split, n_steps: int) -> int:
        """Non-overlapping windows of ``n_steps`` steps on the split's time line."""
        return int(self.tracks.frames[SPLITS.index(split)]) // (n_steps + 1)
