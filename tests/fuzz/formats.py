"""Hypothesis strategies: malformed input files of every format, and the rows each one holds.

Every generated input is a ``Written``: its files and how many rows they hold (a line of a
line-based format, a fix of a Porto record, a record with no usable fix, a row of a Parquet
file), which is what ``rows_in`` of the ingest must equal. Header and blank lines are not rows.
Also the hypothesis profiles: ``CABBIE_FUZZ=long`` (``make fuzz``) runs 10x the examples.
"""

from __future__ import annotations

import datetime as dt
import io
import os
import unicodedata
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

FAST_EXAMPLES = 15
settings.register_profile(
    "cabbie-fuzz-fast",
    max_examples=FAST_EXAMPLES,
    deadline=None,
    derandomize=True,  # the default suite is the same on every run; `make fuzz` explores
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.register_profile(
    "cabbie-fuzz-long",
    max_examples=10 * FAST_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
#: The settings every fuzz test runs with (``CABBIE_FUZZ=long`` for the long profile).
FUZZ = settings.get_profile(f"cabbie-fuzz-{os.environ.get('CABBIE_FUZZ', 'fast')}")

#: Where the generated fixes lie (inside Beijing's 4th ring), given to ingest as --bbox.
BBOX = (116.30, 39.86, 116.46, 39.98)
BBOX_ARG = ",".join(str(x) for x in BBOX)


@dataclass
class Written:
    """An input to ingest: ``files`` (relative path -> bytes) holding ``rows`` rows."""

    fmt: str
    files: dict[str, bytes]
    rows: int
    columns: str = ""  # --columns, for csv / parquet


def _visible(s: str) -> bool:
    """Return whether a line holds something besides spaces (so it is a row, not blank)."""
    return any(unicodedata.category(c) != "Zs" for c in s)


#: A damaged line: any printable text without line breaks, NUL or (where asked) quotes.
def garbage(*, quotes: bool = True) -> st.SearchStrategy[str]:
    """Return lines of junk (never blank) for a text format."""
    bad = "" if quotes else '"'
    chars = st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp"), blacklist_characters=bad)
    return st.text(chars, min_size=1, max_size=40).filter(_visible)


lon = st.floats(BBOX[0], BBOX[2])
lat = st.floats(BBOX[1], BBOX[3])
bad_number = st.sampled_from(["nan", "inf", "-inf", "1e400", "", "abc", "0", "-999", "181"])
second = st.integers(1_212_451_200, 1_212_494_400)  # Tue 3 June 2008, 00-12 UTC


@st.composite
def _mutated(draw: st.DrawFn, fields: list[str], sep: str) -> str:
    """Return the fields joined, with one field replaced by a bad value or a field dropped."""
    i = draw(st.integers(0, len(fields) - 1))
    how = draw(st.sampled_from(["bad", "drop", "extra", "keep"]))
    fields = list(fields)
    if how == "bad":
        fields[i] = draw(bad_number | garbage(quotes=False).map(lambda s: s.replace(sep, "")))
    elif how == "drop":
        del fields[i]
    elif how == "extra":
        fields.insert(i, draw(bad_number))
    return sep.join(fields)


def _time(t: int) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).strftime("%Y-%m-%d %H:%M:%S")


@st.composite
def _lines(
    draw: st.DrawFn, good: st.SearchStrategy[list[str]], sep: str, quotes: bool
) -> list[str]:
    """Return lines: good fixes, mutated fixes and junk, in any order."""
    one = st.one_of(
        good.map(lambda f: sep.join(f)),
        good.flatmap(lambda f: _mutated(f, sep)),
        garbage(quotes=quotes),
    )
    return draw(st.lists(one, min_size=1, max_size=30))


def _blank_between(draw: st.DrawFn, lines: list[str]) -> tuple[list[str], int]:
    """Return ``lines`` with blank lines put in, and how many rows they hold (the others)."""
    out: list[str] = []
    for line in lines:
        out += [""] * draw(st.integers(0, 1)) + [line]
    return out, len(lines)


def _text(lines: list[str], newline: str) -> bytes:
    return (newline.join(lines) + newline).encode()


vehicle = st.sampled_from(["1", "2", "33", "taxi 4"])


@st.composite
def tdrive(draw: st.DrawFn) -> Written:
    """T-Drive: ``id,YYYY-MM-DD HH:MM:SS,lon,lat``, no header."""
    good = st.tuples(vehicle, second.map(_time), lon.map(str), lat.map(str)).map(list)
    lines, rows = _blank_between(draw, draw(_lines(good, ",", True)))
    return Written(
        "tdrive", {"taxi.txt": _text(lines, draw(st.sampled_from(["\n", "\r\n"])))}, rows
    )


GEOLIFE_HEAD = [
    "Geolife trajectory",
    "WGS 84",
    "Altitude is in Feet",
    "Reserved 3",
    "0,2,255,My Track,0,0,2,8421376",
    "0",
]


@st.composite
def geolife(draw: st.DrawFn) -> Written:
    """GeoLife: 6 header lines, then ``lat,lon,0,alt,days,date,time``."""

    def fix(t: int, x: float, y: float) -> list[str]:
        date, clock = _time(t).split()
        return [str(y), str(x), "0", "492", "39745.1", date, clock]

    good = st.builds(fix, second, lon, lat)
    lines, rows = _blank_between(draw, draw(_lines(good, ",", True)))
    name = "Data/007/Trajectory/20080601.plt"
    return Written("geolife", {name: _text(GEOLIFE_HEAD + lines, "\r\n")}, rows)


@st.composite
def cabspotting(draw: st.DrawFn) -> Written:
    """Cabspotting: ``new_<cab>.txt`` of ``lat lon occupancy unix_time`` lines."""
    good = st.tuples(lat.map(str), lon.map(str), st.sampled_from(["0", "1"]), second.map(str))
    lines, rows = _blank_between(draw, draw(_lines(good.map(list), " ", True)))
    return Written("cabspotting", {"new_abboip.txt": _text(lines, "\n")}, rows)


@st.composite
def csv(draw: st.DrawFn) -> Written:
    """Generic CSV with a header (no quotes: a quoted field may rightly span lines there)."""
    good = st.tuples(vehicle, second.map(_time), lon.map(str), lat.map(str)).map(list)
    lines = draw(_lines(good, ",", False))
    head = "vehicle_id,ts,lon,lat"
    return Written("csv", {"fixes.csv": _text([head, *lines], "\n")}, len(lines))


PORTO_HEAD = (
    '"TRIP_ID","CALL_TYPE","ORIGIN_CALL","ORIGIN_STAND","TAXI_ID","TIMESTAMP","DAY_TYPE",'
    '"MISSING_DATA","POLYLINE"'
)


@st.composite
def _porto_record(draw: st.DrawFn) -> tuple[str, int]:
    """Return a Porto record line and its rows: one per fix, or 1 if it has no usable fix."""
    fixes = draw(st.lists(st.tuples(lon, lat), max_size=6))
    poly = "[" + ",".join(f"[{x:.6f},{y:.6f}]" for x, y in fixes) + "]"
    kind = draw(st.sampled_from(["good", "broken-polyline", "bad-time", "junk"]))
    t = str(draw(second))
    if kind == "broken-polyline":
        poly, fixes = poly[: draw(st.integers(0, max(len(poly) - 1, 0)))], []
    elif kind == "bad-time":
        t, fixes = draw(st.sampled_from(["", "abc", "12:00", "1,5"])), []  # no number at all
    elif kind == "junk":
        return draw(garbage()), 1
    line = f'"T{t}","A","","","2000{draw(st.integers(1, 9))}","{t}","A","False","{poly}"'
    return line, max(len(fixes), 1)


@st.composite
def porto(draw: st.DrawFn) -> Written:
    """Porto: a header, then one record per line (damaged records cost themselves only)."""
    records = draw(st.lists(_porto_record(), min_size=1, max_size=15))
    lines = [PORTO_HEAD, *(r for r, _ in records)]
    return Written("porto", {"train.csv": _text(lines, "\n")}, sum(n for _, n in records))


_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "vehicle_id": st.one_of(st.sampled_from(["1", "2", "33"]), st.none()),
    "ts": st.one_of(second, st.none(), st.integers(-(2**40), 2**40)),
    "lon": st.one_of(lon, st.none(), st.floats(allow_nan=True, allow_infinity=True)),
    "lat": st.one_of(lat, st.none(), st.floats(allow_nan=True, allow_infinity=True)),
}


@st.composite
def parquet(draw: st.DrawFn) -> Written:
    """A Parquet file of fixes with nulls, NaN, infinities and out-of-range values."""
    n = draw(st.integers(1, 30))
    cols = {k: draw(st.lists(v, min_size=n, max_size=n)) for k, v in _VALUES.items()}
    if draw(st.booleans()):  # vehicle ids as integers
        cols["vehicle_id"] = [None if v is None else int(v) for v in cols["vehicle_id"]]
    buf = io.BytesIO()
    pq.write_table(pa.table(cols), buf)
    return Written("parquet", {"fixes.parquet": buf.getvalue()}, n)


#: One strategy per format of ``cabbie.ingest.readers.READERS``.
FORMATS: dict[str, st.SearchStrategy[Written]] = {
    "tdrive": tdrive(),
    "geolife": geolife(),
    "cabspotting": cabspotting(),
    "csv": csv(),
    "porto": porto(),
    "parquet": parquet(),
}
