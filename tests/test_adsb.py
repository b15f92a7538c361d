"""The ADS-B importer: round trips in every format, bad files rejected whole."""

from __future__ import annotations

import csv
import gzip
import json
import re
import string
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from uanet_swarm.mobility import adsb
from uanet_swarm.mobility.adsb import ReportFormatError, Reports, load_reports, write_reports

PARIS = Path(__file__).resolve().parents[1] / "../shared/data/adsb/paris_2021-10-07.json.gz"
FORMATS = [".json", ".json.gz", ".csv", ".csv.gz"]


def records() -> list[dict]:
    """Two aircraft, unsorted, with nulls, a duplicate and both timestamp units."""
    return [
        {"icao24": "3c6444", "timestamp": 1633608020000, "latitude": 49.01, "longitude": 2.55,
         "altitude": 1200.0, "onground": False, "vertical_rate": 900.0, "groundspeed": 160.0,
         "track": 90.0, "callsign": "DLH1A", "squawk": "1000"},
        {"icao24": "3c6444", "timestamp": 1633608010, "latitude": 49.0, "longitude": 2.54,
         "altitude": None, "onground": True, "vertical_rate": None, "groundspeed": None,
         "track": None, "callsign": None},
        {"icao24": "0101de", "timestamp": 1633608015000, "latitude": 48.5, "longitude": 3.8,
         "altitude": 13650.0, "onground": False, "vertical_rate": -896.0,
         "groundspeed": 325.0, "track": 311.1, "callsign": "MSR799"},
        {"icao24": "3c6444", "timestamp": 1633608020000, "latitude": 49.5, "longitude": 2.0,
         "altitude": 1.0, "onground": False, "vertical_rate": 1.0, "groundspeed": 1.0,
         "track": 1.0, "callsign": "DUP"},  # duplicate (aircraft, time): the first one wins
        {"icao24": "3c6444", "timestamp": 1633608030000, "latitude": None, "longitude": 2.56,
         "altitude": 1500.0, "onground": False, "vertical_rate": None, "groundspeed": None,
         "track": None, "callsign": "DLH1A"},  # null coordinate: dropped
    ]


def assert_same_reports(a: Reports, b: Reports) -> None:
    for name in ("aircraft", "icao24_names", "timestamp", "latitude", "longitude",
                 "altitude", "onground", "vertical_rate", "groundspeed", "track", "callsign",
                 "callsign_names"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def write_json(path: Path, rows: list) -> Path:
    text = json.dumps(rows)
    if path.suffix == ".gz":
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    return path


def write_csv(path: Path, rows: list[dict], columns: list[str] | None = None) -> Path:
    columns = columns or list(adsb.COLUMNS)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in columns])
    return path


def write_any(path: Path, rows: list[dict]) -> Path:
    return write_csv(path, rows) if ".csv" in path.suffixes else write_json(path, rows)


def check_expected(rep: adsb.Reports) -> None:
    assert len(rep) == 3 and rep.dropped == 2
    assert list(rep.icao24_names) == ["0101de", "3c6444"]
    assert list(rep.aircraft) == [0, 1, 1]
    np.testing.assert_allclose(rep.timestamp, [1633608015, 1633608010, 1633608020])
    np.testing.assert_allclose(rep.latitude, [48.5, 49.0, 49.01])
    assert list(rep.onground) == [0, 1, 0]
    assert np.isnan(rep.altitude[1]) and rep.altitude[2] == 1200.0
    assert [rep.callsign_names[c] if c >= 0 else None for c in rep.callsign] == [
        "MSR799", None, "DLH1A"]


@pytest.mark.parametrize("suffix", FORMATS)
def test_formats_load_the_same_reports(tmp_path: Path, suffix: str) -> None:
    check_expected(load_reports(write_any(tmp_path / f"r{suffix}", records())))


@pytest.mark.parametrize("suffix", [*FORMATS, ".parquet"])
def test_write_then_load_round_trips(tmp_path: Path, suffix: str) -> None:
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    rep = load_reports(write_json(tmp_path / "a.json", records()))
    write_reports(rep, tmp_path / f"b{suffix}")
    assert_same_reports(load_reports(tmp_path / f"b{suffix}"), rep)


def test_small_chunks_give_the_same_result(tmp_path: Path, monkeypatch) -> None:
    path = write_json(tmp_path / "r.json", records() * 7)
    whole = load_reports(path)
    monkeypatch.setattr(adsb, "_CHUNK_CHARS", 5)
    monkeypatch.setattr(adsb, "CHUNK_ROWS", 2)
    pieces = load_reports(path)
    np.testing.assert_array_equal(pieces.timestamp, whole.timestamp)
    np.testing.assert_array_equal(pieces.latitude, whole.latitude)
    assert pieces.dropped == whole.dropped == 7 * 5 - 3


def test_iso_timestamps_and_unknown_suffix(tmp_path: Path) -> None:
    rows = [{"icao24": "abc123", "timestamp": "2021-10-07T12:00:10Z", "latitude": 49,
             "longitude": 2}]
    rep = load_reports(write_json(tmp_path / "reports.dat", rows))
    assert rep.timestamp[0] == 1633608010.0
    assert load_reports(write_csv(tmp_path / "reports.txt", rows)).timestamp[0] == 1633608010.0


def test_a_json_object_without_suffix_is_named_as_json(tmp_path: Path) -> None:
    """A suffix-less file holding a JSON object (not a list) is refused as JSON, not read
    as a CSV without its columns."""
    path = tmp_path / "reports"
    path.write_text('{"states": []}')
    with pytest.raises(ReportFormatError, match="not a JSON list of reports"):
        load_reports(path)


def test_empty_list_loads_nothing(tmp_path: Path) -> None:
    assert len(load_reports(write_json(tmp_path / "e.json", []))) == 0


BAD_VALUES = [  # (field, value, why); CSV fields are strings, so CSV gets its own list
    ("latitude", "north", "not a number"),
    ("longitude", 181.0, "181.0 is outside [-180, 180]"),
    ("latitude", -90.5, "-90.5 is outside [-90, 90]"),
    ("timestamp", "yesterday", "ISO 8601"),
    ("onground", "maybe", "not a boolean"),
]


@pytest.mark.parametrize("suffix,field,value,why", [
    *((".json", *case) for case in BAD_VALUES),
    (".json", "altitude", [1, 2], "expected a number"),
    (".json", "latitude", True, "expected a number"),
    (".json", "icao24", {"a": 1}, "expected a string"),
    *((".csv", f, v if isinstance(v, str) else str(v), why) for f, v, why in BAD_VALUES),
    (".csv", "altitude", "abc", "'abc' is not a number"),
    (".csv", "latitude", "yes", "'yes' is not a number"),
])
def test_bad_value_names_file_row_and_field(tmp_path: Path, suffix: str, field: str, value,
                                            why: str) -> None:
    rows = records()
    rows[2] = {**rows[2], field: value}
    path = write_any(tmp_path / f"bad{suffix}", rows)
    with pytest.raises(ReportFormatError) as err:
        load_reports(path)
    msg = str(err.value)
    assert str(path) in msg and "row 3" in msg and repr(field) in msg, msg
    assert why in msg, msg


def test_missing_required_column(tmp_path: Path) -> None:
    rows = records()
    del rows[1]["longitude"]
    with pytest.raises(ReportFormatError, match=r"row 2: field 'longitude': missing"):
        load_reports(write_json(tmp_path / "m.json", rows))
    cols = [c for c in adsb.COLUMNS if c != "timestamp"]
    with pytest.raises(ReportFormatError, match=r"header.*'timestamp'"):
        load_reports(write_csv(tmp_path / "m.csv", records(), cols))


@pytest.mark.parametrize("text", ["", "{}", "[1, 2]", "[{\"icao24\": 1,}]", "[{}] x",
                                  "[{\"a\": 1} {\"b\": 2}]", "[" + "{" * 3])
def test_malformed_json_is_rejected(tmp_path: Path, text: str) -> None:
    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(ReportFormatError, match=str(path)):
        load_reports(path)


def test_bad_gzip_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "x.json.gz"
    path.write_bytes(gzip.compress(json.dumps(records()).encode())[:60])
    with pytest.raises(ReportFormatError, match=f"{re.escape(str(path))}: unreadable"):
        load_reports(path)


FIXTURE_OK = [HealthCheck.function_scoped_fixture]
BAD_VALUES = st.one_of(
    st.text(alphabet=string.ascii_letters, min_size=1, max_size=6).filter(
        lambda s: s.lower() not in ("nan", "inf", "infinity")),
    st.floats(min_value=181, max_value=1e9), st.floats(max_value=-181, min_value=-1e9),
    st.just(float("inf")), st.booleans(), st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
)


@settings(max_examples=60, deadline=None, suppress_health_check=FIXTURE_OK)
@given(n=st.integers(1, 30), data=st.data(),
       field=st.sampled_from(["latitude", "longitude", "timestamp", "altitude", "groundspeed"]))
def test_fuzzed_bad_value_rejects_the_file(tmp_path: Path, n: int, data, field: str) -> None:
    rows = [{"icao24": f"{i % 4:06x}", "timestamp": 1633608000 + i, "latitude": 49.0,
             "longitude": 2.5, "altitude": 1000.0} for i in range(n)]
    row = data.draw(st.integers(0, n - 1))
    bad = data.draw(BAD_VALUES)
    if field == "timestamp" and isinstance(bad, float) and abs(bad) != float("inf"):
        bad = "x" + str(bad)  # any finite number is a valid time
    if field in ("altitude", "groundspeed") and isinstance(bad, float) and abs(bad) < 1e300:
        bad = "x"
    rows[row][field] = bad
    path = write_json(tmp_path / "fuzz.json", rows)
    with pytest.raises(ReportFormatError) as err:
        load_reports(path)
    assert f"row {row + 1}:" in str(err.value) and repr(field) in str(err.value)


@settings(max_examples=60, deadline=None, suppress_health_check=FIXTURE_OK)
@given(cut=st.integers(1, 700), junk=st.binary(max_size=20))
@example(cut=700, junk=b"]")  # the whole list again
@example(cut=630, junk=b'"}]')  # a valid list whose last callsign lost two letters
@example(cut=700, junk=b"]x")  # data after the list
def test_fuzzed_truncated_or_garbled_json(tmp_path: Path, cut: int, junk: bytes) -> None:
    """A damaged file is a ReportFormatError unless it is valid JSON of valid reports
    (the standard library's parse, written back cleanly, loads): then it loads exactly
    as that does."""
    text = json.dumps(records()[:3]).encode()
    blob = text[:min(cut, len(text) - 1)] + junk
    path = tmp_path / "cut.json"
    path.write_bytes(blob)
    try:
        ref = load_reports(write_json(tmp_path / "clean.json", json.loads(blob)))
    except (ValueError, ReportFormatError):  # not JSON, or JSON of bad reports
        with pytest.raises(ReportFormatError):
            load_reports(path)
        return
    rep = load_reports(path)
    assert rep.dropped == ref.dropped
    assert_same_reports(rep, ref)


@pytest.mark.skipif(not PARIS.exists(), reason="raw Paris ADS-B file not available")
def test_paris_file_loads() -> None:
    rep = load_reports(PARIS)
    assert len(rep) == 284505 and len(rep.icao24_names) == 213
    assert np.all(np.diff(rep.timestamp)[np.diff(rep.aircraft) == 0] > 0)


def test_icao24_is_case_insensitive(tmp_path: Path) -> None:
    rows = [{"icao24": "ABC123", "timestamp": 1633608000, "latitude": 49.0, "longitude": 2.5},
            {"icao24": "abc123", "timestamp": 1633608006, "latitude": 49.01,
             "longitude": 2.5}]
    rep = load_reports(write_json(tmp_path / "r.json", rows))
    assert rep.icao24_names.tolist() == ["abc123"] and rep.aircraft.tolist() == [0, 0]
