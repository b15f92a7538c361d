"""Replay of flight tracks: processing, labels, splits and episodes on the grid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uanet_swarm.mobility import PATTERNS, check_episode, resolve_mobility
from uanet_swarm.mobility.adsb import Reports
from uanet_swarm.mobility.replay import (
    KT_TO_KMS,
    ReplayConfig,
    ReplayMobility,
    ReplayTracks,
    build_tracks,
    label_track,
    to_cells,
)

CFG = ReplayConfig()


def reports_of(flights: list[dict]) -> Reports:
    """Reports from ``{"t": seconds, "x": km east, "y": km north, "alt": ft}`` per flight."""
    cols: dict[str, list] = {k: [] for k in ("aircraft", "t", "lat", "lon", "alt", "og")}
    for i, f in enumerate(flights):
        n = len(f["t"])
        cols["aircraft"] += [i] * n
        cols["t"] += list(f["t"])
        cols["lat"] += list(CFG.centre_lat + np.degrees(np.asarray(f["y"]) / 6371.0))
        cols["lon"] += list(CFG.centre_lon + np.degrees(
            np.asarray(f["x"]) / (6371.0 * np.cos(np.radians(CFG.centre_lat)))))
        cols["alt"] += list(f.get("alt", np.full(n, 20000.0)))
        cols["og"] += list(f.get("og", np.zeros(n, np.int8)))
    nan = np.full(len(cols["t"]), np.nan)
    return Reports(
        aircraft=np.array(cols["aircraft"], np.int32),
        icao24_names=np.array([f"{i:06x}" for i in range(len(flights))]),
        timestamp=np.array(cols["t"], float), latitude=np.array(cols["lat"]),
        longitude=np.array(cols["lon"]), altitude=np.array(cols["alt"], float),
        onground=np.array(cols["og"], np.int8), vertical_rate=nan, groundspeed=nan,
        track=nan, callsign=np.full(nan.size, -1, np.int32), callsign_names=np.zeros(0, str))


def line(t0: float, seconds: int, start: tuple, end: tuple, alt=(20000.0, 20000.0)) -> dict:
    t = t0 + np.arange(seconds, dtype=float)
    k = np.linspace(0, 1, seconds)
    return {"t": t, "x": start[0] + k * (end[0] - start[0]),
            "y": start[1] + k * (end[1] - start[1]), "alt": alt[0] + k * (alt[1] - alt[0])}


# -- labels ------------------------------------------------------------------------------------

def frac_path(points: list[tuple], n: int = 40) -> np.ndarray:
    pts = np.array(points, float)
    seg = np.linspace(0, len(pts) - 1, n)
    return np.stack([np.interp(seg, np.arange(len(pts)), pts[:, j]) for j in (0, 1)], axis=1)


@pytest.mark.parametrize("points,alt,pattern", [
    ([(0.99, 0.5), (0.0, 0.55)], (20000, 20000), "straight"),           # south to north
    ([(0.99, 0.2), (0.5, 0.5), (0.99, 0.8)], (9000, 8000), "fly_in"),    # in and back out
    ([(0.0, 0.3), (0.4, 0.4)], (12000, 9000), "fly_in"),                 # ends in the air
    ([(0.0, 0.5), (0.5, 0.5)], (9000, 300), "land"),                     # descends to CDG
    ([(0.5, 0.5), (0.0, 0.9)], (200, 9000), "take_off"),                 # climbs out
])
def test_pattern_labels_on_hand_made_tracks(points, alt, pattern) -> None:
    xy = frac_path(points)
    z = np.linspace(*alt, len(xy))
    assert PATTERNS[label_track(xy, z, CFG)] == pattern


# -- processing --------------------------------------------------------------------------------

def test_build_drops_glitches_splits_gaps_and_labels() -> None:
    t0 = 1633608000.0 + 400  # inside the first training block, after the guard
    # 250 kt is 0.129 km/s: 400 s crosses ~51 km, south edge to north edge.
    through = line(t0, 400, (0.0, -26.0), (0.0, 26.0))
    through["x"][150] = 20.0  # a one-report glitch, 20 km off
    landing = line(t0, 300, (-26.0, 5.0), (0.0, 0.0), alt=(6000, 200))
    landing["og"] = np.r_[np.zeros(290, np.int8), np.ones(10, np.int8)]
    gappy = line(t0, 300, (26.0, -10.0), (-26.0, -10.0))
    keep = (gappy["t"] < t0 + 100) | (gappy["t"] > t0 + 200)
    gappy = {k: v[keep] for k, v in gappy.items()}
    tracks = build_tracks(reports_of([through, landing, gappy]))
    names = [PATTERNS[p] for p in tracks.flight_patterns()]
    assert names[:2] == ["straight", "land"]
    assert len(names) == 4  # the gap splits the third flight in two
    off = tracks.offset
    first = tracks.uv[off[0]:off[0] + tracks.length[0]]
    assert np.abs(np.diff(first[:, 1])).max() < 0.01  # the glitch is gone
    assert (tracks.uv >= 0).all() and (tracks.uv < 1).all()


def test_train_and_test_time_windows_are_disjoint() -> None:
    t0 = 1633608000.0
    flights = [line(t0 + 90 * i, 600, (-26.0, -20.0 + i), (26.0, -20.0 + i)) for i in range(60)]
    tracks = build_tracks(reports_of(flights))
    assert set(np.unique(tracks.split)) == {0, 1}
    cfg, step = tracks.config, tracks.config.step_s
    times = [np.concatenate([tracks.epoch[m] [k] + step * np.arange(tracks.length[m][k])
                             for k in range(m.sum())]) for m in (tracks.split == 0,
                                                                 tracks.split == 1)]
    gap = np.abs(times[0][:, None] - times[1][None]).min()
    assert gap > cfg.guard_s
    for s in (0, 1):  # time-line frames and real times agree, a track at a time
        m = tracks.split == s
        assert (tracks.start[m] + tracks.length[m] <= tracks.frames[s]).all()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 0.999), st.floats(0, 0.999)), min_size=1, max_size=60),
       st.sampled_from([8, 32, 64]), st.integers(1, 3))
def test_to_cells_keeps_nodes_in_map_and_under_speed(points, grid, speed) -> None:
    cells = to_cells(np.array(points, np.float32), grid, speed)
    assert cells.min() >= 0 and cells.max() < grid
    assert len(cells) < 2 or np.abs(np.diff(cells, axis=0)).max() <= speed


# -- episodes ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def paris() -> ReplayMobility:
    return ReplayMobility.paris()


@pytest.mark.parametrize("n_nodes,n_steps,grid", [(49, 20, 32), (49, 500, 32), (5, 30, 16),
                                                   (200, 40, 64)])
@pytest.mark.parametrize("split", ["train", "test"])
def test_shipped_episodes_honour_the_interface(paris, n_nodes, n_steps, grid, split) -> None:
    for seed in range(5):
        ep = paris.episode(np.random.default_rng(seed), n_nodes, n_steps, grid, split)
        check_episode(ep, n_nodes, n_steps, grid, paris.max_speed)
        assert ep.positions.dtype == np.int16 and not ep.handover[0].any()
        assert set(np.unique(ep.patterns)) <= set(range(len(PATTERNS)))
    if n_steps == 500:
        assert ep.handover.sum() > n_nodes  # long episodes hand slots over


def test_episodes_are_a_function_of_the_generator(paris) -> None:
    a = paris.episode(np.random.default_rng(7), 49, 24, 32, "train")
    b = ReplayMobility.paris().episode(np.random.default_rng(7), 49, 24, 32, "train")
    c = paris.episode(np.random.default_rng(8), 49, 24, 32, "train")
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.handover, b.handover)
    assert not np.array_equal(a.positions, c.positions)


def test_split_episodes_replay_only_their_split() -> None:
    # Train tracks in the north half, test tracks in the south half.
    n = 20
    uv = np.concatenate([np.stack([np.full(n, 0.1 + 0.3 * (k % 2) + 0.5 * (k >= 4)),
                                   np.linspace(0, 0.99, n)], axis=1) for k in range(8)])
    tracks = ReplayTracks(
        uv=uv.astype(np.float32), start=np.array([0, 10, 20, 30] * 2, np.int32),
        length=np.full(8, n, np.int32), split=np.array([0] * 4 + [1] * 4, np.int8),
        pattern=np.zeros(8, np.int8), flight=np.arange(8, dtype=np.int32),
        epoch=np.zeros(8), frames=np.array([50, 50], np.int32),
        airports=np.zeros((0, 2), np.float32), config=CFG)
    mob = ReplayMobility(tracks)
    for seed in range(20):
        train = mob.episode(np.random.default_rng(seed), 10, 60, 32, "train")
        test = mob.episode(np.random.default_rng(seed), 10, 60, 32, "test")
        assert train.positions[..., 0].max() < 16 <= test.positions[..., 0].min()


def test_a_handover_takes_the_flight_in_the_air_at_its_real_time() -> None:
    """A 32-frame time line with two tracks, A on frames 0-19 and B on 12-31, each on its
    own row, column = frame. One slot, 40 steps: it starts on a track in the air at the
    start frame, and whenever its track ends it takes the other one at the same frame
    (released when it ended), so its column follows the time line, wrapping round."""
    frames, starts, rows = 32, [0, 12], [3, 19]
    uv = np.concatenate([np.stack([np.full(20, (row + 0.5) / 32),
                                   (start + np.arange(20) + 0.5) / frames], axis=1)
                         for start, row in zip(starts, rows)])
    tracks = ReplayTracks(
        uv=uv.astype(np.float32), start=np.array(starts, np.int32),
        length=np.full(2, 20, np.int32), split=np.zeros(2, np.int8),
        pattern=np.zeros(2, np.int8), flight=np.arange(2, dtype=np.int32),
        epoch=np.zeros(2), frames=np.array([frames, frames], np.int32),
        airports=np.zeros((0, 2), np.float32), config=CFG)
    mob = ReplayMobility(tracks)
    starts_seen = set()
    for seed in range(30):
        ep = mob.episode(np.random.default_rng(seed), 1, 40, 32, "train")
        row, col = ep.positions[:, 0, 0].astype(int), ep.positions[:, 0, 1].astype(int)
        frame = (col[0] + np.arange(41)) % frames
        np.testing.assert_array_equal(col, frame)
        assert np.all(row[frame < 12] == rows[0]) and np.all(row[frame >= 20] == rows[1])
        switched = np.flatnonzero(ep.handover[:, 0])
        assert switched.size >= 1 and set(frame[switched]) <= {0, 20}
        starts_seen.add(int(col[0]))
    assert len(starts_seen) > 10  # random start frames


def _grid_tracks() -> ReplayTracks:
    """Eight 10-point tracks, track k on row k, point j in column j of a 16-cell grid, so
    a cell names its (track, point)."""
    frames, n_tracks, length = 45, 8, 10
    starts = [5 * k for k in range(n_tracks)]
    uv = np.concatenate([np.stack([np.full(length, (k + 0.5) / 16),
                                   (np.arange(length) + 0.5) / 16], axis=1)
                         for k in range(n_tracks)])
    tracks = ReplayTracks(
        uv=uv.astype(np.float32), start=np.array(starts, np.int32),
        length=np.full(n_tracks, length, np.int32), split=np.zeros(n_tracks, np.int8),
        pattern=np.zeros(n_tracks, np.int8), flight=np.arange(n_tracks, dtype=np.int32),
        epoch=np.zeros(n_tracks), frames=np.array([frames, frames], np.int32),
        airports=np.zeros((0, 2), np.float32), config=CFG)
    return tracks


def test_distinct_slots_never_put_two_slots_on_one_track_at_one_point() -> None:
    """Six slots, 20 steps on :func:`_grid_tracks`: with ``distinct_slots`` (paris-v2) no
    two slots ever share a cell; as first shipped, some episodes put two on one (track,
    point)."""
    tracks = _grid_tracks()

    def shared_cells(mob: ReplayMobility) -> int:
        count = 0
        for seed in range(60):
            pos = mob.episode(np.random.default_rng(seed), 6, 20, 16, "train").positions
            cells = pos[..., 0].astype(int) * 16 + pos[..., 1]
            count += sum(len(row) - len(set(row.tolist())) for row in cells)
        return count

    assert shared_cells(ReplayMobility(tracks)) > 0
    assert shared_cells(ReplayMobility(tracks, distinct_slots=True)) == 0


def test_distinct_slots_repeat_pairs_once_every_pair_is_taken() -> None:
    """More slots than the 80 (track, point) pairs of :func:`_grid_tracks`: the first
    frame holds all 80 and the other slots repeat some (this once drew forever)."""
    import threading

    mob = ReplayMobility(_grid_tracks(), distinct_slots=True)
    episodes: list = []
    for n_nodes in (80, 85):
        worker = threading.Thread(target=lambda n=n_nodes: episodes.append(
            mob.episode(np.random.default_rng(0), n, 5, 16, "train")), daemon=True)
        worker.start()
        worker.join(timeout=60)
        assert not worker.is_alive(), f"no episode of {n_nodes} slots in 60 s"
    for episode, n_nodes in zip(episodes, (80, 85)):
        first = episode.positions[0].astype(int)
        assert len({(r, c) for r, c in first.tolist()}) == 80 and len(first) == n_nodes


def test_paris_v2_is_the_stale_free_build_replayed_with_distinct_slots() -> None:
    from uanet_swarm.mobility import resolve_mobility
    from uanet_swarm.mobility.replay import SHIPPED_V2

    v2 = resolve_mobility("paris-v2")
    assert isinstance(v2, ReplayMobility) and v2.distinct_slots
    assert v2.tracks.config.stale_s == 20.0 and SHIPPED_V2.name == "paris_tracks_v2.npz"
    assert not resolve_mobility("paris").distinct_slots
    episode = v2.episode(np.random.default_rng(0), 49, 20, 32, "test")
    assert episode.positions.shape == (21, 49, 2)


def test_resolve_mobility_accepts_names_paths_and_objects(tmp_path: Path, paris) -> None:
    assert isinstance(resolve_mobility("paris"), ReplayMobility)
    assert resolve_mobility(paris) is paris
    paris.tracks.save(tmp_path / "t.npz")
    again = resolve_mobility(tmp_path / "t.npz")
    np.testing.assert_array_equal(again.tracks.uv, paris.tracks.uv)
    flights = [line(1633608400.0, 400, (0.0, -26.0), (0.0, 26.0))]
    rows = []
    rep = reports_of(flights)
    for i in range(len(rep)):
        rows.append({"icao24": "abcdef", "timestamp": rep.timestamp[i],
                     "latitude": rep.latitude[i], "longitude": rep.longitude[i],
                     "altitude": 20000.0})
    (tmp_path / "r.json").write_text(json.dumps(rows))
    assert resolve_mobility(str(tmp_path / "r.json")).tracks.length.size == 1
    with pytest.raises(ValueError, match="unknown mobility"):
        resolve_mobility("nowhere")


@pytest.mark.parametrize("damage, match", [
    ({"length": lambda v: v[:3]}, "array 'start' must be an int array of shape \\(3,\\)"),
    ({"uv": lambda v: np.full_like(v, np.nan)}, "array 'uv' must hold region fractions"),
    ({"length": lambda v: v + 1}, "array 'length' must be >= 1 and sum to the"),
    ({"pattern": lambda v: v + len(PATTERNS)}, "array 'pattern' must index PATTERNS"),
    ({"split": lambda v: v.astype(np.float32)}, "array 'split' must be an int array"),
    ({"start": lambda v: v + 10_000}, "array 'start' must place every track"),
])
def test_a_damaged_replay_file_is_refused_naming_the_file_and_array(tmp_path: Path, paris,
                                                                      damage, match) -> None:
    good = tmp_path / "good.npz"
    paris.tracks.save(good)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    for name, change in damage.items():
        arrays[name] = change(arrays[name])
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(ValueError, match=f"bad.npz: not a replay dataset.*{match}"):
        ReplayTracks.load(bad)
    ReplayTracks.load(good)  # the control


@pytest.mark.parametrize("wrong", [0.0, 1e20])
def test_one_wrong_timestamp_is_refused_before_the_time_line_is_sized(wrong) -> None:
    flights = [line(1633608400.0, 400, (0.0, -26.0), (0.0, 26.0)),
               line(wrong, 2, (5.0, 0.0), (5.0, 1.0))]  # a second aircraft, far off in time
    with pytest.raises(ValueError, match="reports span .* days, more than 31: the earliest "
                                         r"\(aircraft .* at .*\) or the latest"):
        build_tracks(reports_of(flights))
    assert build_tracks(reports_of(flights[:1])).length.size == 1  # the control


def test_fast_tracks_lag_instead_of_jumping() -> None:
    assert 700 * KT_TO_KMS * CFG.step_s < 2 * CFG.side_km / 32  # glitch limit < 2 cells/step
    uv = np.stack([np.zeros(10), np.linspace(0, 0.9, 10)], axis=1)  # 2.9 cells per step
    cells = to_cells(uv, 32, 1)
    assert np.abs(np.diff(cells, axis=0)).max() == 1 and cells[-1, 1] == 9


def test_default_env_replays_paris_deterministically() -> None:
    import uanet_swarm
    from uanet_swarm.config import EnvConfig

    assert EnvConfig().mobility == "paris"
    env = uanet_swarm.parallel_env()
    assert isinstance(env.mobility, ReplayMobility)
    obs_a, _ = env.reset(seed=11)
    obs_b, _ = uanet_swarm.parallel_env().reset(seed=11)
    obs_c, _ = env.reset(seed=12)
    for agent, obs in obs_a.items():
        for key, value in obs.items():
            np.testing.assert_array_equal(value, obs_b[agent][key])
    assert any(not np.array_equal(v, obs_c[a][k]) for a, o in obs_a.items() for k, v in o.items())
    ep = env.episode.mobility
    check_episode(ep, 49, env.config.max_steps, 32, 1)


@pytest.fixture
def no_raw(monkeypatch, tmp_path: Path) -> Path:
    """``data stats`` as on a clean clone: the default raw ADS-B file is absent."""
    import uanet_swarm.commands.data

    absent = tmp_path / "absent" / "paris.json.gz"
    monkeypatch.setattr(uanet_swarm.commands.data, "RAW_PARIS", absent)
    return absent


def test_data_stats_reports_track_lengths_and_handovers(capsys, no_raw: Path) -> None:
    from uanet_swarm.cli import main

    assert main(["data", "stats"]) == 0
    printed = capsys.readouterr().out
    assert f"import not timed: the shipped replay's source is not at {no_raw} " in printed
    lines = {line.split(":")[0]: line for line in printed.splitlines()
             if "handovers per episode" in line}
    assert set(lines) == {"train", "test"}
    tracks = ReplayMobility.paris().tracks
    for s, name in enumerate(("train", "test")):
        pieces = tracks.length[tracks.split == s]
        assert f"track pieces {pieces.mean():.1f} steps long" in lines[name]
        mean = float(lines[name].rsplit("mean ", 1)[1].split()[0])
        # the line reports the handover flags of episodes drawn from seeds 0..199
        mob = ReplayMobility.paris()
        counts = [mob.episode(np.random.default_rng(seed), 49, 20, 32, name).handover[1:].sum()
                  for seed in range(200)]
        assert mean == pytest.approx(np.mean(counts), abs=0.05)
        # and of the order a slot's piece length implies: 49 x 20 / mean length
        assert 0.5 < mean / (49 * 20 / pieces.mean()) < 2.0


def test_data_stats_of_a_built_dataset_times_no_shipped_source(capsys, tmp_path: Path,
                                                               monkeypatch) -> None:
    """``--tracks`` of one's own dataset: the shipped replay's source is neither timed nor
    named (its import has nothing to do with that file)."""
    import uanet_swarm.commands.data
    from uanet_swarm.cli import main
    from uanet_swarm.mobility.replay import SHIPPED

    def timed(path):
        raise AssertionError(f"timed {path}")

    monkeypatch.setattr(uanet_swarm.commands.data, "_import_cost", timed)
    own = tmp_path / "own.npz"
    own.write_bytes(SHIPPED.read_bytes())
    assert main(["data", "stats", "--tracks", str(own)]) == 0
    assert "import" not in capsys.readouterr().out


def test_data_stats_names_the_real_time_flights_and_explains_long_episodes(
        capsys, no_raw: Path) -> None:
    """An episode longer than the test time line has no disjoint window: the line says it
    wraps; the handover mean names the episodes it is over (fewer when long)."""
    from uanet_swarm.cli import main

    assert main(["data", "stats", "--n-steps", "500"]) == 0
    printed = capsys.readouterr().out
    assert ("test: 360 frames (36 min), 86 track pieces, 0 disjoint episodes of 500 steps "
            "(an episode spans 501 frames, more than the time line's: it wraps around to "
            "the start)\n") in printed
    assert "over 81 episodes (seeds 0..80, random start frames)" in printed
    assert "over 200 episodes" not in printed
    assert ("test: 49 replayed nodes per episode: at the start frame, 6.1 on average (min 1, "
            "max 11) are aircraft in the region at that moment, replayed at their real "
            "time; the others are tracks of the same split, time-shifted") in printed


@pytest.mark.parametrize("argv, needle", [
    (["--n-nodes", "100000"], "--n-nodes must be <= 2000, got 100000"),
    (["--n-steps", "100000"], "--n-steps must be <= 10000, got 100000"),
    (["--raw", "absent.json"], "'absent.json': No such file or directory"),
    (["--raw", "."], "--raw '.' is not a file"),
    (["--raw", __file__], "missing required column"),  # not ADS-B reports: refused first
])
def test_data_stats_refuses_bad_input_before_printing(argv, needle, capsys) -> None:
    from uanet_swarm.cli import main

    assert main(["data", "stats", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and needle in captured.err and len(captured.err.splitlines()) == 1


def test_data_stats_finds_the_raw_file_from_any_folder(capsys, monkeypatch, tmp_path) -> None:
    """The default raw file is the repository's, not one relative to the current folder."""
    import uanet_swarm.commands.data
    from uanet_swarm.cli import main

    raw = Path(__file__).resolve().parents[1] / "../shared/data/adsb/paris_2021-10-07.json.gz"
    assert uanet_swarm.commands.data.RAW_PARIS == raw.resolve()
    if not raw.exists():
        pytest.skip("no raw ADS-B file on this machine")
    monkeypatch.setattr(uanet_swarm.commands.data, "_import_cost", lambda path: (1.5, 2**20))
    monkeypatch.chdir(tmp_path)
    assert main(["data", "stats"]) == 0
    assert "import paris_2021-10-07.json.gz: 1.50 s, peak 1 MiB" in capsys.readouterr().out


def test_data_stats_help_shows_every_default(capsys) -> None:
    from uanet_swarm.cli import main

    with pytest.raises(SystemExit, match="0"):
        main(["data", "stats", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "FNC >= threshold (default: 0)" in text and "steps per episode, 1..10000" in text


@pytest.mark.parametrize("out, needle", [
    ("taken.npz/t.npz", "a file stands where its folder should be"),
    ("folder.npz", "is a directory"),
])
def test_data_build_checks_its_output_before_reading_reports(out, needle, capsys, monkeypatch,
                                                             tmp_path: Path) -> None:
    import uanet_swarm.mobility.adsb
    from uanet_swarm.cli import main

    def never(path):
        raise AssertionError("the reports were read before --out was checked")

    monkeypatch.setattr(uanet_swarm.mobility.adsb, "load_reports", never)
    monkeypatch.chdir(tmp_path)
    Path("taken.npz").write_text("")
    Path("folder.npz").mkdir()
    assert main(["data", "build", "--from", __file__, "--out", out]) == 2
    assert needle in capsys.readouterr().err


def test_data_build_replaces_an_existing_file_only_with_force(capsys, tmp_path: Path) -> None:
    """An existing --out is refused before the reports are read, and left as it was;
    --force replaces it. A build with no test-split track says so (the env could not
    draw held-out episodes from it)."""
    from uanet_swarm.cli import main

    reports = tmp_path / "r.json"
    t0 = 1_633_600_800  # 2021-10-07 10:00 UTC, at a block's start: 7 minutes of flight
    reports.write_text(json.dumps([
        {"timestamp": t0 + 6 * i, "icao24": "abc123", "latitude": 49.0 + 0.001 * i,
         "longitude": 2.5, "altitude": 3000.0, "onground": False} for i in range(70)]))
    out = tmp_path / "t.npz"
    out.write_text("keep me")
    assert main(["data", "build", "--from", str(reports), "--out", str(out)]) == 2
    assert f"--out {str(out)!r} exists: choose another path, or --force" in (
        capsys.readouterr().err)
    assert out.read_text() == "keep me"
    assert main(["data", "build", "--from", str(reports), "--out", str(out), "--force"]) == 0
    assert "warning: no track falls in the test split" in capsys.readouterr().err
    assert main(["data", "stats", "--tracks", str(out), "--solvable", "2"]) == 0
    assert "test: 0 frames (0 min), no track pieces" in capsys.readouterr().out


def test_data_build_names_the_file_it_cannot_build_from(capsys, tmp_path: Path) -> None:
    """No reports is an error naming the file; a replay dataset given as reports says
    what it is and how to play it; nothing is written."""
    from uanet_swarm.cli import main
    from uanet_swarm.mobility.replay import SHIPPED

    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    out = tmp_path / "t.npz"
    assert main(["data", "build", "--from", str(empty), "--out", str(out)]) == 2
    assert f"{empty}: no position reports to build tracks from" in capsys.readouterr().err
    assert main(["data", "build", "--from", str(SHIPPED), "--out", str(out)]) == 2
    assert (f"is a replay dataset (.npz), not ADS-B reports: play it with --env "
            f"mobility={SHIPPED}") in capsys.readouterr().err
    assert not out.exists()


def test_plot_mobility_bounds_the_grid_as_the_env_does(capsys, tmp_path: Path) -> None:
    from uanet_swarm.cli import main

    out = tmp_path / "m.png"
    assert main(["plot", "mobility", "--grid-size", "100000", "--out", str(out)]) == 2
    assert capsys.readouterr().err == ("uanet-swarm plot mobility: error: --grid-size must be "
                                       "<= 1024, got 100000\n")
    assert not out.exists()


def test_stale_reports_after_touchdown_are_dropped_only_when_asked() -> None:
    """A landing whose transponder then repeats its last position for 60 s, airborne: by
    default the track keeps the held tail (as the shipped replay does); with ``stale_s``
    the held reports count as on the ground, the run of 20 s or more only (a 10 s hold
    stays), and a flight that never holds still is untouched."""
    from uanet_swarm.mobility.replay import stale_reports

    t0 = 1633608000.0 + 400
    landing = line(t0, 200, (-26.0, 5.0), (-2.0, 1.0), alt=(6000, 300))
    tail = {"t": t0 + 200 + np.arange(60.0), "x": np.full(60, -2.0), "y": np.full(60, 1.0),
            "alt": np.full(60, 34000.0)}  # frozen, a nonsense altitude, onground 0
    landing = {k: np.r_[landing[k], tail[k]] for k in ("t", "x", "y", "alt")}
    brief = line(t0, 300, (26.0, -10.0), (-26.0, -10.0))
    for k in ("x", "y"):  # a 10 s hold in mid-flight (still: equal positions)
        brief[k][100:110] = brief[k][100]
    through = line(t0, 400, (0.0, -26.0), (0.0, 26.0))
    reports = reports_of([landing, brief, through])
    stale = stale_reports(reports, 20.0)
    held = np.r_[np.zeros(199, bool), np.ones(61, bool)]  # the tail and its first point
    np.testing.assert_array_equal(stale, np.r_[held, np.zeros(300 + 400, bool)])
    kept, cleaned = build_tracks(reports), build_tracks(reports, ReplayConfig(stale_s=20.0))
    assert kept.length.sum() > cleaned.length.sum()
    # the held tail's altitude made the landing a "fly_in"; without it, a landing
    assert [PATTERNS[p] for p in kept.flight_patterns()][0] == "fly_in"
    assert [PATTERNS[p] for p in cleaned.flight_patterns()][0] == "land"
    assert kept.config.stale_s is None and cleaned.config.stale_s == 20.0
    with pytest.raises(ValueError, match="invalid stale_s=0: must be None or a number > 0"):
        ReplayConfig(stale_s=0)


def test_ground_reports_make_no_track_and_every_piece_is_long_enough() -> None:
    """An aircraft that only taxis (on the ground) adds no flight; a flight cut at a
    split change leaves no piece shorter than ``min_steps`` frames (here a 25 s test
    piece is dropped)."""
    t0 = 1633608000.0
    air = line(t0 + 400, 400, (0.0, -26.0), (0.0, 26.0))
    ground = line(t0 + 400, 300, (-5.0, 0.0), (5.0, 0.0), alt=(0.0, 0.0))
    ground["og"] = np.ones(300, np.int8)
    flights = build_tracks(reports_of([air])).flight
    assert len(np.unique(build_tracks(reports_of([air, ground])).flight)) == len(
        np.unique(flights)) == 1
    anchor = line(t0, 400, (0.0, -26.0), (0.0, 26.0))  # anchors the time line at t0
    cut = line(t0 + 700, 285, (-10.0, 0.0), (10.0, 0.0))  # across a block's edge
    tracks = build_tracks(reports_of([anchor, cut]))
    assert len(tracks.length) >= 2 and tracks.length.min() >= CFG.min_steps
    assert 1 not in tracks.split.tolist()  # the short test-split piece was dropped


def test_solvable_share_counts_only_cells_off_the_obstacles(monkeypatch) -> None:
    """``data stats --solvable``: a relay cannot stand on an obstacle, so with every cell
    walled no episode is solvable."""
    import dataclasses

    import uanet_swarm.scenario as scenario
    from uanet_swarm.commands.data import _solvable_share

    mobility = ReplayMobility.paris()
    assert _solvable_share(mobility, "test", 20) > 0.2
    draw = scenario.generate_episode
    monkeypatch.setattr(scenario, "generate_episode", lambda *args: dataclasses.replace(
        draw(*args), obstacles=np.ones_like(draw(*args).obstacles)))
    assert _solvable_share(mobility, "test", 20) == 0.0


def test_a_mobility_file_is_read_once_while_it_stays_as_it_is(tmp_path) -> None:
    """Training resolves ``mobility=FILE`` for every batch: the file is read once, and
    again only when it changes (its modification time or size)."""
    import os
    import shutil

    from uanet_swarm.mobility.replay import SHIPPED

    path = tmp_path / "tracks.npz"
    shutil.copyfile(SHIPPED, path)
    first = resolve_mobility(str(path))
    assert resolve_mobility(path) is first
    assert resolve_mobility(str(tmp_path / "." / "tracks.npz")) is first
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    changed = resolve_mobility(path)
    assert changed is not first and resolve_mobility(path) is changed
    np.testing.assert_array_equal(changed.tracks.uv, first.tracks.uv)
    # replaced by another file of the same size and modification time (cp -p, rsync -t)
    other = tmp_path / "other.npz"
    shutil.copyfile(SHIPPED, other)
    stat = path.stat()
    os.utime(other, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    os.replace(other, path)
    assert resolve_mobility(path) is not changed
    path.unlink()
    with pytest.raises((OSError, ValueError), match="tracks.npz"):
        resolve_mobility(path)  # gone: named, not served from memory


def test_threads_asking_for_one_mobility_file_at_once_read_it_once(tmp_path,
                                                                   monkeypatch) -> None:
    import shutil
    import threading
    import time

    from uanet_swarm.mobility.replay import SHIPPED

    path = tmp_path / "tracks.npz"
    shutil.copyfile(SHIPPED, path)
    reads = []
    real = ReplayMobility.from_file.__func__

    def slow_read(cls, *args, **kwargs):
        reads.append(1)
        time.sleep(0.05)  # long enough for every thread to arrive meanwhile
        return real(cls, *args, **kwargs)

    monkeypatch.setattr(ReplayMobility, "from_file", classmethod(slow_read))
    got = []
    threads = [threading.Thread(target=lambda: got.append(resolve_mobility(path)))
               for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(reads) == 1 and len({id(m) for m in got}) == 1
