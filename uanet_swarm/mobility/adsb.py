"""Importer of ADS-B position reports: JSON list (optionally gzip'd), CSV or Parquet.

One report per row, with the column names of the ``traffic`` library / OpenSky exports:

- required: ``icao24``, ``timestamp`` (seconds or milliseconds since the epoch, or an ISO
  8601 string), ``latitude``, ``longitude`` (degrees);
- optional: ``altitude`` (ft), ``onground``, ``vertical_rate`` (ft/min), ``groundspeed``
  (kt), ``track`` (deg), ``callsign``; other columns are ignored.

Null fields are normal: a row with a null ``icao24``, ``timestamp``, ``latitude`` or
``longitude`` is dropped and counted, a null optional field becomes NaN / unknown. Rows may
come in any order and repeat: the result is sorted by aircraft, then time, with one report
per aircraft and timestamp (the first one in the file). A missing required column, a value
that is not a number (or, for ``onground``, not a boolean) or a coordinate out of range
rejects the whole file with a ``ReportFormatError`` naming file, row and field; the row is
the report's 1-based position in the file (the CSV header is not counted).

Files are read in chunks of ``CHUNK_ROWS`` reports into compact typed columns, so memory
grows with the number of reports (about 60 bytes each), not with the file's text.
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
import json
import math
import zlib
from array import array
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REQUIRED = ("icao24", "timestamp", "latitude", "longitude")
NUMERIC = ("altitude", "vertical_rate", "groundspeed", "track")
OPTIONAL = ("altitude", "onground", "vertical_rate", "groundspeed", "track", "callsign")
COLUMNS = REQUIRED + OPTIONAL
CHUNK_ROWS = 8192
#: A timestamp above this is in milliseconds (1e11 s is the year 5138).
MS_THRESHOLD = 1e11
_CHUNK_CHARS = 1 << 20
_MAX_RECORD_CHARS = 1 << 20


class ReportFormatError(ValueError):
    """A file of position reports that cannot be loaded; names file, row and field."""


@dataclass(frozen=True)
class Reports:
    """Position reports as columns, sorted by aircraft then time, one per (aircraft, time).

    Attributes:
        aircraft: int32 index into ``icao24_names`` per report.
        icao24_names: the distinct ``icao24`` addresses, sorted.
        timestamp: float64 seconds since the epoch (UTC).
        latitude, longitude: float64 degrees.
        altitude: float64 feet, NaN when unknown; likewise ``vertical_rate`` (ft/min),
            ``groundspeed`` (kt), ``track`` (deg).
        onground: int8, 1 on ground, 0 airborne, -1 unknown.
        callsign: int32 index into ``callsign_names``, -1 when unknown.
        dropped: rows dropped for a null required field or as duplicates.
    """

    aircraft: np.ndarray
    icao24_names: np.ndarray
    timestamp: np.ndarray
    latitude: np.ndarray
    longitude: np.ndarray
    altitude: np.ndarray
    onground: np.ndarray
    vertical_rate: np.ndarray
    groundspeed: np.ndarray
    track: np.ndarray
    callsign: np.ndarray
    callsign_names: np.ndarray
    dropped: int = 0

    def __len__(self) -> int:
        return int(self.timestamp.size)


def load_reports(path: str | Path) -> Reports:
    """Load a JSON list (``.json``, ``.json.gz``), CSV (``.csv``, ``.csv.gz``) or Parquet file.

    The format comes from the suffix (``.gz`` is also recognised by its magic bytes);
    a file with no known suffix is read as JSON if its first character is ``[`` (or ``{``,
    refused as not a list), else CSV.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, expected a file of ADS-B reports")
    suffixes = [s.lower() for s in path.suffixes]
    builder = _Builder(path)
    with contextlib.ExitStack() as stack:
        if suffixes[-1:] in ([".parquet"], [".pq"]):
            chunks = _parquet_chunks(path)
        else:
            raw = stack.enter_context(open(path, "rb"))
            magic = raw.read(2)
            raw.seek(0)
            stream = stack.enter_context(gzip.GzipFile(fileobj=raw)) if magic == b"\x1f\x8b" \
                else raw
            text = stack.enter_context(io.TextIOWrapper(stream, encoding="utf-8", newline=""))
            kind = _sniff(path, suffixes, text)
            chunks = _json_chunks(path, text) if kind == "json" else _csv_chunks(path, text)
        for start, chunk in chunks:
            builder.add(start, chunk)
    return builder.finish()


def _sniff(path: Path, suffixes: list[str], text: io.TextIOBase) -> str:
    names = [s for s in suffixes if s != ".gz"]
    if names[-1:] == [".json"]:
        return "json"
    if names[-1:] == [".csv"]:
        return "csv"
    try:
        head = text.read(1)
        while head and head.isspace():
            head = text.read(1)
    except (UnicodeDecodeError, OSError, EOFError, zlib.error) as err:
        raise ReportFormatError(f"{path}: unreadable: {err}") from None
    text.seek(0)
    return "json" if head in ("[", "{") else "csv"  # an object: the JSON reader names it


# -- chunk readers: each yields (first row number, list of dict records) ----------------------

def _json_chunks(path: Path, text: io.TextIOBase) -> Iterator[tuple[int, list[dict]]]:
    """Stream a JSON list of objects, decoding one object at a time with ``raw_decode``."""
    decoder = json.JSONDecoder()
    buf, pos, eof, row = "", 0, False, 0

    def more() -> bool:
        nonlocal buf, pos, eof
        if eof:
            return False
        try:
            piece = text.read(_CHUNK_CHARS)
        except (UnicodeDecodeError, OSError, EOFError, zlib.error) as err:
            raise ReportFormatError(f"{path}: unreadable after row {row}: {err}") from None
        buf, pos = buf[pos:] + piece, 0
        eof = not piece
        return bool(piece)

    def skip_space() -> str:
        nonlocal pos
        while True:
            while pos < len(buf) and buf[pos] in " \t\r\n":
                pos += 1
            if pos < len(buf):
                return buf[pos]
            if not more():
                return ""

    def fail(why: str) -> ReportFormatError:
        return ReportFormatError(f"{path}: row {row + 1}: {why}")

    if skip_space() != "[":
        raise ReportFormatError(f"{path}: not a JSON list of reports (expected '[')")
    pos += 1
    chunk: list[dict] = []
    first = True
    while True:
        c = skip_space()
        if c == "]" and first:
            pos += 1
            break
        if not first:
            if c == "]":
                pos += 1
                break
            if c != ",":
                raise fail(f"expected ',' or ']' between reports, found {c or 'end of file'!r}")
            pos += 1
            c = skip_space()
        if c != "{":
            raise fail(f"expected a JSON object, found {c or 'end of file'!r}")
        while True:
            try:
                record, end = decoder.raw_decode(buf, pos)
                break
            except json.JSONDecodeError as err:
                truncated = err.pos >= len(buf) - 64 or "Unterminated" in err.msg
                if not truncated or len(buf) - pos > _MAX_RECORD_CHARS or not more():
                    raise fail(f"invalid JSON: {err.msg}") from None
        pos = end
        first = False
        chunk.append(record)
        row += 1
        if len(chunk) == CHUNK_ROWS:
            yield row - len(chunk) + 1, chunk
            chunk = []
    if skip_space():
        raise ReportFormatError(f"{path}: unexpected data after the end of the JSON list")
    if chunk:
        yield row - len(chunk) + 1, chunk


def _csv_chunks(path: Path, text: io.TextIOBase) -> Iterator[tuple[int, list[dict]]]:
    try:
        reader = csv.reader(text)
        header = next(reader, None)
        if header is None:
            raise ReportFormatError(f"{path}: empty file, expected a CSV header")
        header = [h.strip() for h in header]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise ReportFormatError(f"{path}: row 0 (header): missing required column "
                                    f"{missing[0]!r}")
        index = [(c, header.index(c)) for c in COLUMNS if c in header]
        width = len(header)
        chunk: list[dict] = []
        row = 0
        for fields in reader:
            row += 1
            if not fields:
                row -= 1
                continue
            if len(fields) != width:
                raise ReportFormatError(f"{path}: row {row}: {len(fields)} fields, the header "
                                        f"has {width}")
            chunk.append({c: (fields[i] if fields[i] != "" else None) for c, i in index})
            if len(chunk) == CHUNK_ROWS:
                yield row - len(chunk) + 1, chunk
                chunk = []
        if chunk:
            yield row - len(chunk) + 1, chunk
    except (csv.Error, UnicodeDecodeError, OSError, EOFError, zlib.error) as err:
        raise ReportFormatError(f"{path}: unreadable CSV: {err}") from None


def _parquet_chunks(path: Path) -> Iterator[tuple[int, list[dict]]]:
    try:
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - depends on the optional extra
        raise ReportFormatError(f"{path}: reading Parquet needs pyarrow "
                                "(pip install 'uanet-swarm[parquet]')") from None
    try:
        pf = pq.ParquetFile(path)
    except Exception as err:  # pyarrow raises its own error types
        raise ReportFormatError(f"{path}: not a Parquet file: {err}") from None
    names = pf.schema_arrow.names
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise ReportFormatError(f"{path}: row 0 (schema): missing required column "
                                f"{missing[0]!r}")
    columns = [c for c in COLUMNS if c in names]
    row = 1
    for batch in pf.iter_batches(batch_size=CHUNK_ROWS, columns=columns):
        records = batch.to_pylist()
        for r in records:
            ts = r.get("timestamp")
            if isinstance(ts, datetime):
                r["timestamp"] = _epoch(ts)
        yield row, records
        row += len(records)


# -- validation into typed columns -------------------------------------------------------------

def _epoch(dt: datetime) -> float:
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


class _Builder:
    """Validates chunks of records and appends them to compact typed columns."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.float_cols = {c: array("d") for c in ("timestamp", "latitude", "longitude",
                                                     *NUMERIC)}
        self.onground = array("b")
        self.aircraft = array("i")
        self.callsign = array("i")
        self.icao_codes: dict[str, int] = {}
        self.call_codes: dict[str, int] = {}
        self.dropped = 0

    def fail(self, row: int, field: str, why: str) -> ReportFormatError:
        return ReportFormatError(f"{self.path}: row {row}: field {field!r}: {why}")

    def add(self, start: int, records: list) -> None:
        for k, r in enumerate(records):
            if not isinstance(r, dict):
                raise ReportFormatError(f"{self.path}: row {start + k}: expected an object "
                                        f"with fields, found {type(r).__name__}")
            for c in REQUIRED:
                if c not in r:
                    raise self.fail(start + k, c, "missing required column")
        cols = {c: self._floats(start, c, [r.get(c) for r in records]) for c in self.float_cols}
        cols["timestamp"] = np.where(cols["timestamp"] > MS_THRESHOLD,
                                     cols["timestamp"] / 1000.0, cols["timestamp"])
        for c, lim in (("latitude", 90.0), ("longitude", 180.0)):
            bad = np.flatnonzero(np.abs(cols[c]) > lim)  # NaN compares False: a null
            if bad.size:
                raise self.fail(start + int(bad[0]), c,
                                f"{float(cols[c][bad[0]])!r} is outside [-{lim:g}, {lim:g}]")
        onground = self._bools(start, [r.get("onground") for r in records])
        icao = [r["icao24"] for r in records]
        keep = ~(np.isnan(cols["timestamp"]) | np.isnan(cols["latitude"])
                 | np.isnan(cols["longitude"]) | np.array([v is None for v in icao]))
        self.dropped += int(keep.size - keep.sum())
        for i in np.flatnonzero(keep):
            name = icao[i]
            if not isinstance(name, str):
                if isinstance(name, bool) or not isinstance(name, int):
                    raise self.fail(start + int(i), "icao24",
                                    f"expected a string, found {type(name).__name__}")
                name = f"{name:06x}"
            name = name.strip().lower()
            self.aircraft.append(self.icao_codes.setdefault(name, len(self.icao_codes)))
            call = records[i].get("callsign")
            if call is None or (isinstance(call, float) and math.isnan(call)):
                self.callsign.append(-1)
            else:
                call = str(call).strip()
                self.callsign.append(self.call_codes.setdefault(call, len(self.call_codes)))
        for c, values in cols.items():
            self.float_cols[c].frombytes(values[keep].tobytes())
        self.onground.frombytes(onground[keep].tobytes())

    def _floats(self, start: int, field: str, values: list) -> np.ndarray:
        try:
            if any(type(v) is bool for v in values):
                raise TypeError
            out = np.asarray(values, dtype=np.float64)  # None -> NaN
        except (TypeError, ValueError, OverflowError):
            out = np.array([self._float(start + k, field, v) for k, v in enumerate(values)])
        if out.ndim != 1:
            raise self.fail(start, field, "expected a number, found a list")
        inf = np.flatnonzero(np.isinf(out))
        if inf.size:
            raise self.fail(start + int(inf[0]), field, "not a finite number")
        return out

    def _float(self, row: int, field: str, v: object) -> float:
        if v is None:
            return math.nan
        if isinstance(v, str) and field == "timestamp":
            try:
                return float(v)
            except ValueError:
                try:
                    return _epoch(datetime.fromisoformat(v.strip().replace("Z", "+00:00")))
                except ValueError:
                    raise self.fail(row, field, f"{v!r} is neither a number nor an ISO "
                                    "8601 time") from None
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            raise self.fail(row, field, f"expected a number, found {type(v).__name__}")
        try:
            return float(v)
        except (ValueError, OverflowError):
            raise self.fail(row, field, f"{v!r} is not a number") from None

    def _bools(self, start: int, values: list) -> np.ndarray:
        out = np.empty(len(values), np.int8)
        for k, v in enumerate(values):
            if v is None:
                out[k] = -1
            elif v is True or v is False:
                out[k] = int(v)
            elif isinstance(v, (int, float)) and v in (0, 1):
                out[k] = int(v)
            elif isinstance(v, str) and v.strip().lower() in _BOOL_WORDS:
                out[k] = _BOOL_WORDS[v.strip().lower()]
            else:
                raise self.fail(start + k, "onground", f"{v!r} is not a boolean")
        return out

    def finish(self) -> Reports:
        f = {c: np.frombuffer(a, np.float64) if len(a) else np.zeros(0)
             for c, a in self.float_cols.items()}
        aircraft = np.frombuffer(self.aircraft, np.int32) if len(self.aircraft) else \
            np.zeros(0, np.int32)
        onground = np.frombuffer(self.onground, np.int8) if len(self.onground) else \
            np.zeros(0, np.int8)
        callsign = np.frombuffer(self.callsign, np.int32) if len(self.callsign) else \
            np.zeros(0, np.int32)
        # Renumber aircraft in sorted icao24 order, then sort rows by (aircraft, time).
        names = np.array(list(self.icao_codes), dtype=str)
        rank = np.argsort(np.argsort(names, kind="stable"), kind="stable").astype(np.int32)
        aircraft = rank[aircraft] if aircraft.size else aircraft
        order = np.lexsort((f["timestamp"], aircraft))  # stable: first duplicate first
        a, t = aircraft[order], f["timestamp"][order]
        keep = np.r_[True, (a[1:] != a[:-1]) | (t[1:] != t[:-1])] if a.size else \
            np.zeros(0, bool)
        rows = order[keep]
        # Callsigns: the ones still used, sorted, so codes do not depend on row order.
        calls = np.array(list(self.call_codes), dtype=str)
        known = callsign[rows] >= 0
        used = np.unique(callsign[rows][known])
        call_names = np.sort(calls[used]) if used.size else np.zeros(0, str)
        call_code = np.full(max(len(calls), 1), -1, np.int32)
        call_code[used] = np.searchsorted(call_names, calls[used])
        call = np.where(known, call_code[np.maximum(callsign[rows], 0)], -1).astype(np.int32)
        return Reports(
            aircraft=aircraft[rows], icao24_names=np.sort(names),
            timestamp=f["timestamp"][rows], latitude=f["latitude"][rows],
            longitude=f["longitude"][rows], altitude=f["altitude"][rows],
            onground=onground[rows], vertical_rate=f["vertical_rate"][rows],
            groundspeed=f["groundspeed"][rows], track=f["track"][rows],
            callsign=call, callsign_names=call_names,
            dropped=self.dropped + int(keep.size - keep.sum()),
        )


_BOOL_WORDS = {"true": 1, "false": 0, "1": 1, "0": 0, "t": 1, "f": 0, "yes": 1, "no": 0}


def write_reports(reports: Reports, path: str | Path) -> None:
    """Write reports as JSON (``.json``/``.json.gz``), CSV (``.csv``/``.csv.gz``) or Parquet.

    Timestamps are written in milliseconds, like the ``traffic`` samples.
    """
    path = Path(path)
    rows = _rows(reports)
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes[-1:] in (['.parquet'], ['.pq']):
        import pyarrow as pa
        import pyarrow.parquet as pq
        pq.write_table(pa.Table.from_pylist(list(rows)), path)
        return
    opener = gzip.open if suffixes[-1:] == [".gz"] else open
    with opener(path, "wt", encoding="utf-8", newline="") as out:
        if ".csv" in suffixes:
            writer = csv.DictWriter(out, fieldnames=list(COLUMNS))
            writer.writeheader()
            for r in rows:
                writer.writerow({k: ("" if v is None else v) for k, v in r.items()})
        else:
            out.write("[")
            for k, r in enumerate(rows):
                out.write(("," if k else "") + json.dumps(r))
            out.write("]")


def _rows(reports: Reports) -> Iterator[dict]:
    def num(x: float) -> float | None:
        return None if math.isnan(x) else float(x)

    for i in range(len(reports)):
        og = int(reports.onground[i])
        cs = int(reports.callsign[i])
        yield {
            "icao24": str(reports.icao24_names[reports.aircraft[i]]),
            "timestamp": round(float(reports.timestamp[i]) * 1000),
            "latitude": float(reports.latitude[i]), "longitude": float(reports.longitude[i]),
            "altitude": num(reports.altitude[i]), "onground": None if og < 0 else bool(og),
            "vertical_rate": num(reports.vertical_rate[i]),
            "groundspeed": num(reports.groundspeed[i]), "track": num(reports.track[i]),
            "callsign": None if cs < 0 else str(reports.callsign_names[cs]),
        }
