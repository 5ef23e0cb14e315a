"""Readers: T-Drive, GeoLife, Porto, Cabspotting, CSV / Parquet -> one canonical DuckDB view.

Every format is one :class:`Reader` class in :data:`READERS` (name -> reader), which carries its
name, its default time zone and how it registers a view ``src`` with the columns of
:data:`schema.SOURCE_COLUMNS` on the given connection, returning a :class:`Source` describing
it; :func:`open_source` is the one entry point. Parsing happens in DuckDB (text is
split and cast there), so no reader loops over fixes in Python; the loops below are per file.
A line that cannot be parsed becomes a row with ``reason = 'unparseable'``; a file that cannot be
read at all raises :class:`schema.InputError` naming it.

An input path is read literally (a file named ``a*.csv`` is that file, not a pattern); only
``glob=True`` (``--glob``) expands it, in Python, to the sorted matching files, each read as
one input file (``fid``). Directories, zips, tars and gzip are opened by
:mod:`cabbie.ingest.archives`, which refuses zip and gzip bombs.
"""

from __future__ import annotations

import dataclasses
import glob as globbing
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import duckdb
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.db import literal, scalar
from cabbie.ingest.archives import expand, stored, text_files
from cabbie.ingest.byvehicle import (
    REASON_CODE,
    FileRows,
    VehicleStream,
    group_vehicles,
    register_src,
)
from cabbie.ingest.formats import FORMATS
from cabbie.ingest.schema import InputError

if TYPE_CHECKING:
    from cabbie.ingest.textscan import Scanned

PORTO_INTERVAL_S = 15
_WS = "' ' || chr(9) || chr(13)"  # SQL for the characters trimmed from text fields
GEOLIFE_HEADER_LINES = 6
#: The one T-Drive header line (of the shared sample; the release has none), spaces ignored.
TDRIVE_HEADER = "id,time,long,lat"
_HEADER = literal(TDRIVE_HEADER)


@dataclass
class Source:
    """What a reader registered: view ``src`` over ``files``.

    ``time_is_local``: ``src.t`` holds naive wall-clock epoch seconds in the local time zone
    (T-Drive) that cleaning converts to UTC. ``lines_skipped``: header and blank lines, which are
    not data rows and so are not counted in ``rows_in``. ``by_vehicle``: ``src``'s rows held
    grouped by vehicle (:mod:`byvehicle`), which spares the clean stage DuckDB's sort.
    """

    fmt: str
    files: list[str]
    time_is_local: bool = False
    lines_skipped: int = 0
    by_vehicle: VehicleStream | None = None  # the rows grouped by vehicle, when the reader has them
    #: Columns of ``src`` that are NULL on every row (a role the input has no column for): the
    #: sort leaves them out and the batches get them back as NULL columns (:func:`sql.sorted_rows`).
    null_columns: tuple[str, ...] = ()


class Reader(Protocol):
    """One input format: its name, its city, and how it registers the view ``src``.

    ``default_tz`` is the zone of --hours, weekdays and the maps' days and slots when the user
    gives no --tz, ``default_bbox`` the grid's --bbox; both are None for a format that implies
    no city (csv, parquet: :func:`tz_for`, :func:`bbox_for`). ``register`` creates view ``src``
    (columns of :data:`schema.SOURCE_COLUMNS`) over the existing inputs at ``paths`` (one
    unless --glob matched several) on ``con``; ``columns`` is the --columns mapping, which only
    formats with ``uses_columns`` accept.
    """

    name: str
    default_tz: str | None
    default_bbox: str | None
    uses_columns: bool
    #: The file names read inside directories and archives (every file given is read); empty:
    #: each input path is one file (its fid), read as it is.
    suffixes: tuple[str, ...]

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source: ...


@runtime_checkable
class VehicleReader(Reader, Protocol):
    """A reader whose every input file holds whole vehicles (Cabspotting: one file per cab), so
    it can stream them in vehicle order (``Source.by_vehicle``) without the view ``src``."""

    def stream(self, con: duckdb.DuckDBPyConnection, paths: list[Path]) -> Source: ...


def reader_for(fmt: str) -> Reader:
    """Return the reader of format ``fmt``, or raise InputError naming it and the choices."""
    try:
        return READERS[fmt]
    except KeyError:
        raise InputError(f"unknown --format {fmt!r}; choose one of {', '.join(READERS)}") from None


def bbox_for(fmt: str, bbox: str = "") -> str:
    """Return the --bbox of an ingest: the user's, else the format's city's, else ``data``
    (the data's own extent: csv and parquet imply no city, so no city's box is assumed)."""
    return bbox or reader_for(fmt).default_bbox or "data"


def tz_for(fmt: str, tz: str | None = None) -> str:
    """Return the --tz of an ingest: the user's, else the format's city's.

    A format that implies no city (csv, parquet) has none: --hours, weekdays and slots are local
    times, and a silent guess (UTC) would shift every map of a city elsewhere, so it raises
    InputError asking for --tz.
    """
    zone = tz or reader_for(fmt).default_tz
    if zone is None:
        raise InputError(
            f"--format {fmt} implies no city: give --tz, the IANA zone of its local time "
            "(e.g. Europe/Paris, America/New_York or UTC); --hours, weekdays and slots use it"
        )
    return zone


def open_source(
    con: duckdb.DuckDBPyConnection,
    fmt: str,
    path: str | Path,
    *,
    columns: dict[str, str] | None = None,
    glob: bool = False,
    view: bool = True,
) -> Source:
    """Register view ``src`` for the input at ``path`` and return its :class:`Source`.

    ``path`` is literal unless ``glob`` (then a pattern, ``**`` included, see :func:`input_paths`).
    ``view=False``: a reader that can stream its rows by vehicle (:class:`VehicleReader`)
    returns that stream instead, unread and without the view (the clean stage needs no more).
    """
    reader = reader_taking(fmt, columns)
    paths = input_paths(path, glob=glob)
    if not view and isinstance(reader, VehicleReader):
        return reader.stream(con, paths)
    return reader.register(con, paths, columns or {})


def reader_taking(fmt: str, columns: dict[str, str] | None) -> Reader:
    """Return the reader of format ``fmt``, or raise InputError when it takes no ``columns``."""
    reader = reader_for(fmt)
    if columns and not reader.uses_columns:
        takes = ", ".join(name for name, r in READERS.items() if r.uses_columns)
        raise InputError(
            f"--columns is only for --format {takes}; --format {fmt} has fixed columns"
        )
    return reader


def input_paths(path: str | Path, *, glob: bool = False) -> list[Path]:
    """Return the inputs named by ``path``: itself (it must exist), or with ``glob`` the sorted
    files and directories matching the pattern (``*``, ``?``, ``[...]``, ``**``)."""
    if not glob:
        if not Path(path).exists():
            raise InputError(f"{path}: no such file or directory")
        return [Path(path)]
    matches = sorted(globbing.glob(str(path), recursive=True))
    if not matches:
        raise InputError(f"{path}: --glob matched no file")
    return [Path(m) for m in matches]


def _duck_path(path: Path) -> str:
    """Return ``path`` as a DuckDB file literal that DuckDB reads literally (it globs otherwise)."""
    return literal(re.sub(r"([*?\[])", r"[\1]", str(path)))


# --------------------------------------------------------------------------- text line formats


def _lines_table(files: list[tuple[str, bytes]]) -> pa.Table:
    """Return (fid, line, text) for every line of every file, split by Arrow, not by Python."""
    texts = []
    for name, content in files:
        _refuse_binary(name, content)
        # Undecodable bytes become U+FFFD, so that line fails to parse and is rejected alone.
        text = content.decode("utf-8", errors="replace")
        # A final newline ends the last line; it does not start an empty one.
        texts.append(text[:-1] if text.endswith("\n") else text)
    lists = pc.split_pattern(pa.array(texts, pa.large_string()), "\n")
    fid_np = pc.list_parent_indices(lists).to_numpy()
    offsets = lists.offsets.to_numpy()
    values = pc.utf8_rtrim(pc.list_flatten(lists), characters="\r")
    line = np.arange(len(values)) - offsets[fid_np] + 1
    table = pa.table({"fid": pa.array(fid_np, pa.int32()), "line": line, "text": values})
    empty_file = np.array([not content for _, content in files], dtype=bool)
    if empty_file.any():  # an empty file holds no line at all (Arrow splits "" into [""])
        table = table.filter(pa.array(~empty_file[fid_np]))
    return table


def _refuse_binary(name: str, content: bytes) -> None:
    """Raise InputError naming the file and line when ``content`` holds a NUL byte."""
    nul = content.find(b"\0")
    if nul >= 0:
        line = content.count(b"\n", 0, nul) + 1
        raise InputError(f"{name}: line {line}: binary content (NUL byte); not a text file")


def _register_lines(
    con: duckdb.DuckDBPyConnection, paths: list[Path], suffixes: tuple[str, ...]
) -> list[str]:
    files = list(text_files(paths, suffixes))
    con.register("lines", _lines_table(files))
    return [name for name, _ in files]


def _register_per_file(
    con: duckdb.DuckDBPyConnection, table: str, column: str, values: list[str]
) -> None:
    """Register ``table`` (fid, ``column``): one value per input file, in file order."""
    fid = pa.array(range(len(values)), pa.int32())
    con.register(table, pa.table({"fid": fid, column: pa.array(values, pa.string())}))


def _count(con: duckdb.DuckDBPyConnection, sql: str) -> int:
    return int(scalar(con, sql) or 0)


class TDriveReader:
    """Microsoft T-Drive text: ``taxi_id,YYYY-MM-DD HH:MM:SS,lon,lat``, local Beijing time.

    A file, a directory of *.txt or a zip of them. The T-Drive release has no header; the only
    header skipped is :data:`TDRIVE_HEADER` (the widely shared sample's) as a file's first line.
    Any other line that is not a fix, the first one included, is a row rejected as unparseable.
    """

    name = "tdrive"
    default_tz: str | None = FORMATS["tdrive"].tz
    default_bbox: str | None = FORMATS["tdrive"].bbox
    uses_columns = False
    suffixes: tuple[str, ...] = (".txt",)

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the inputs at ``paths``."""
        files = _register_lines(con, paths, self.suffixes)
        con.sql(f"""
            CREATE OR REPLACE TEMP VIEW tdrive_lines AS
            SELECT fid, line, text, string_split(text, ',') AS p, trim(text) = '' AS blank,
                   line = 1 AND lower(regexp_replace(text, '\\s', '', 'g')) = {_HEADER} AS header
            FROM lines
        """)
        con.sql("""
            CREATE OR REPLACE TEMP VIEW src AS
            WITH f AS (
                SELECT fid, line, text, len(p) = 4 AS shape_ok, trim(p[1]) AS vehicle,
                       epoch(try_strptime(trim(p[2]), '%Y-%m-%d %H:%M:%S')) AS t,
                       try_cast(trim(p[3]) AS DOUBLE) AS lon, try_cast(trim(p[4]) AS DOUBLE) AS lat
                FROM tdrive_lines WHERE NOT blank AND NOT header
            )
            SELECT fid, line, vehicle, t, lon, lat, NULL::BOOLEAN AS occupied,
                   NULL::VARCHAR AS trip_key,
                   CASE WHEN ok THEN NULL ELSE text END AS raw,
                   CASE WHEN ok THEN NULL ELSE 'unparseable' END AS reason
            FROM (SELECT *, shape_ok AND vehicle <> '' AND t IS NOT NULL AND lon IS NOT NULL
                            AND lat IS NOT NULL AS ok FROM f)
        """)
        skipped = _count(con, "SELECT count(*) FROM tdrive_lines WHERE blank OR header")
        return Source(self.name, files, time_is_local=True, lines_skipped=skipped)


class GeoLifeReader:
    """Microsoft GeoLife .plt files (6 header lines, then ``lat,lon,0,alt,days,date,time``).

    The user id (the vehicle) is the directory above ``Trajectory``.
    """

    name = "geolife"
    default_tz: str | None = FORMATS["geolife"].tz
    default_bbox: str | None = FORMATS["geolife"].bbox
    uses_columns = False
    suffixes: tuple[str, ...] = (".plt",)

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the inputs at ``paths``."""
        files = _register_lines(con, paths, self.suffixes)
        # The user id is the directory above "Trajectory" (Data/<user>/Trajectory/<file>.plt).
        users = [_geolife_user(name) for name in files]
        _register_per_file(con, "geolife_users", "user", users)
        con.sql(f"""
            CREATE OR REPLACE TEMP VIEW src AS
            WITH f AS (
                SELECT l.fid, l.line, l.text, string_split(l.text, ',') AS p, u.user AS vehicle
                FROM lines l JOIN geolife_users u USING (fid)
                WHERE l.line > {GEOLIFE_HEADER_LINES} AND trim(l.text) <> ''
            ), g AS (
                SELECT fid, line, text, vehicle, len(p) = 7 AS shape_ok,
                       try_cast(trim(p[1]) AS DOUBLE) AS lat, try_cast(trim(p[2]) AS DOUBLE) AS lon,
                       epoch(try_strptime(trim(p[6]) || ' ' || trim(p[7]), '%Y-%m-%d %H:%M:%S'))
                           AS t
                FROM f
            )
            SELECT fid, line, vehicle, t, lon, lat, NULL::BOOLEAN AS occupied,
                   NULL::VARCHAR AS trip_key,
                   CASE WHEN ok THEN NULL ELSE text END AS raw,
                   CASE WHEN ok THEN NULL ELSE 'unparseable' END AS reason
            FROM (SELECT *, shape_ok AND t IS NOT NULL AND lon IS NOT NULL AND lat IS NOT NULL AS ok
                  FROM g)
        """)
        skipped = _count(
            con,
            f"SELECT count(*) FROM lines WHERE line <= {GEOLIFE_HEADER_LINES} OR trim(text) = ''",
        )
        return Source(self.name, files, lines_skipped=skipped)


def _geolife_user(name: str) -> str:
    parts = Path(name.replace("!", "/")).parts
    if "Trajectory" in parts:
        i = len(parts) - 1 - parts[::-1].index("Trajectory")
        if i > 0:
            return parts[i - 1]
    return Path(name).parent.name or "unknown"


class CabspottingReader:
    """Cabspotting (CRAWDAD epfl/mobility) San Francisco taxis: one ``new_<cab>.txt`` per cab.

    Lines are ``lat lon occupancy unix_time`` separated by single spaces, the time in UTC
    seconds and occupancy ``1`` (a fare on board) or ``0``; the cab id is the file name between
    ``new_`` and ``.txt``. Files may be gzip-compressed (``.txt.gz``) and come as a directory, a
    zip or a tar (``.tar.gz``); the lines may be in any order (cleaning sorts by time). Any line
    that is not exactly such a fix is a row rejected as unparseable; blank lines are skipped.

    The files are decompressed and scanned on every core at once (:mod:`textscan`); the lines
    the scanner does not take go through :data:`CABSPOTTING_SQL`, the definition of a fix. Each file
    is one cab, so the rows are handed on grouped by cab (:mod:`byvehicle`).
    """

    name = "cabspotting"
    default_tz: str | None = FORMATS["cabspotting"].tz
    default_bbox: str | None = FORMATS["cabspotting"].bbox
    uses_columns = False
    suffixes: tuple[str, ...] = (".txt", ".txt.gz")

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the inputs at ``paths`` (reading them all now)."""
        src = self.stream(con, paths)
        assert src.by_vehicle is not None
        register_src(con, src.by_vehicle)
        return dataclasses.replace(src, lines_skipped=src.by_vehicle.lines_skipped)

    def stream(self, con: duckdb.DuckDBPyConnection, paths: list[Path]) -> Source:
        """Return the inputs at ``paths`` as a stream by cab, read when the clean stage pulls
        it (no view ``src``; its ``lines_skipped`` is the stream's, once read)."""
        inputs = list(stored(paths, self.suffixes))
        files = [item.name for item in inputs]
        cabs = [cab_id(name) for name in files]
        _register_per_file(con, "cab_ids", "cab", cabs)
        names, vehicle_of = group_vehicles(cabs)

        def scan(fid: int) -> _Scan:  # on a worker thread
            item = inputs[fid]
            inputs[fid] = item._replace(read=bytes)  # each file is read once: let go of it
            return _scan_one(item.name, item.read())

        stream = VehicleStream(
            names,
            vehicle_of,
            [item.size for item in inputs],
            scan=scan,
            finish=lambda fid, scanned: _cab_file_rows(con, fid, scanned),
            workers=max(1, len(os.sched_getaffinity(0))),
        )
        return Source(self.name, files, by_vehicle=stream)


#: A Cabspotting fix, in SQL over ``lines`` (fid, line, text) and ``cab_ids``: the definition
#: that the scanner's fast path must (and is tested to) agree with.
CABSPOTTING_SQL = """
    WITH f AS (
        SELECT l.fid, l.line, l.text, string_split(trim(l.text), ' ') AS p, c.cab
        FROM lines l JOIN cab_ids c USING (fid) WHERE trim(l.text) <> ''
    ), g AS (
        SELECT fid, line, text, cab, len(p) = 4 AS shape_ok,
               try_cast(p[1] AS DOUBLE) AS lat, try_cast(p[2] AS DOUBLE) AS lon,
               p[3] AS occ,
               -- integer seconds only: DuckDB's cast also takes 1.2e9, 0x10 and 1_000
               CASE WHEN regexp_full_match(p[4], '[+-]?[0-9]+')
                    THEN try_cast(p[4] AS BIGINT)::DOUBLE END AS t
        FROM f
    )
    SELECT fid, line, cab AS vehicle, t, lon, lat,
           CASE WHEN ok THEN occ = '1' END AS occupied, NULL::VARCHAR AS trip_key,
           CASE WHEN ok THEN NULL ELSE text END AS raw,
           CASE WHEN ok THEN NULL ELSE 'unparseable' END AS reason
    FROM (SELECT *, shape_ok AND occ IN ('0', '1') AND t IS NOT NULL AND lon IS NOT NULL
                    AND lat IS NOT NULL AS ok FROM g)
"""

_Scan = tuple["Scanned", list[str]]  # a file's scan, the text of the lines it left


def _scan_one(name: str, content: bytes) -> _Scan:
    """Decompress and scan one file (on a worker thread: zlib and the scanner release the GIL)."""
    # Deferred (tests/test_architecture.py names this one exception): the scanner is compiled
    # by numba, whose import (scipy and yaml with it) costs every ingest about 0.4 s at start,
    # and only the Cabspotting text needs it.
    from cabbie.ingest.textscan import scan_fixes

    text = expand(name, content)
    _refuse_binary(name, text)
    s = scan_fixes(text)
    other = [
        text[a:b].decode("utf-8", errors="replace")  # as _lines_table decodes a whole file
        for a, b in zip(s.other_start.tolist(), s.other_end.tolist(), strict=True)
    ]
    return s, other


def _cab_file_rows(con: duckdb.DuckDBPyConnection, fid: int, scanned: _Scan) -> FileRows:
    """Return one file's rows in line order: the scanned fixes and the SQL's rows of the
    lines the scanner left."""
    s, texts = scanned
    n = len(s.line)
    fast = FileRows(
        line=s.line,
        t=s.t,
        lon=s.lon,
        lat=s.lat,
        occupied=s.occupied.view(np.int8),  # False/True are bytes 0/1
        null={},
        raw=[],
        reason=np.full(n, -1, dtype=np.int8),
    )
    if not texts:
        return fast
    con.register(
        "lines",
        pa.table(
            {
                "fid": pa.array(np.full(len(texts), fid, dtype=np.int32)),
                "line": s.other_line,
                "text": pa.array(texts, pa.string()),
            }
        ),
    )
    slow = _file_rows_of(con.sql(f"{CABSPOTTING_SQL} ORDER BY line").to_arrow_table())
    order = np.argsort(np.concatenate((fast.line, slow.line)), kind="stable")
    null = {k: np.concatenate((np.zeros(n, bool), slow.null[k]))[order] for k in slow.null}
    raw = [None] * n + slow.raw
    return FileRows(
        line=np.concatenate((fast.line, slow.line))[order],
        t=np.concatenate((fast.t, slow.t))[order],
        lon=np.concatenate((fast.lon, slow.lon))[order],
        lat=np.concatenate((fast.lat, slow.lat))[order],
        occupied=np.concatenate((fast.occupied, slow.occupied))[order],
        null=null,
        raw=[raw[i] for i in order.tolist()],
        reason=np.concatenate((fast.reason, slow.reason))[order],
        skipped=_count(con, "SELECT count(*) FROM lines WHERE trim(text) = ''"),
    )


def _file_rows_of(rows: pa.Table) -> FileRows:
    """Return rows in the columns of ``src`` (one file's, in line order) as a FileRows."""

    def floats(name: str) -> tuple[np.ndarray, np.ndarray]:
        col = rows.column(name)
        return col.to_numpy(zero_copy_only=False).astype(np.float64), col.is_null().to_numpy(
            zero_copy_only=False
        )

    t, t_null = floats("t")
    lon, lon_null = floats("lon")
    lat, lat_null = floats("lat")
    occ = rows.column("occupied")
    occupied = np.where(
        occ.is_null().to_numpy(zero_copy_only=False),
        -1,
        pc.fill_null(occ, False).to_numpy(zero_copy_only=False),
    ).astype(np.int8)
    reasons = rows.column("reason").to_pylist()
    return FileRows(
        line=rows.column("line").to_numpy().astype(np.int64),
        t=t,
        lon=lon,
        lat=lat,
        occupied=occupied,
        null={"t": t_null, "lon": lon_null, "lat": lat_null},
        raw=rows.column("raw").to_pylist(),
        reason=np.array([-1 if r is None else REASON_CODE[r] for r in reasons], dtype=np.int8),
    )


def cab_id(name: str) -> str:
    """Return the cab id of a Cabspotting file name: ``.../new_abboip.txt.gz`` -> ``abboip``."""
    base = re.split(r"[/\\!]", name)[-1]
    base = re.sub(r"\.txt(\.gz)?$", "", base)
    return base.removeprefix("new_") or base


# --------------------------------------------------------------------------- CSV-like formats


def _materialise_csv(
    con: duckdb.DuckDBPyConnection,
    paths: list[Path],
    table: str,
    *,
    one_line_records: bool = False,
) -> None:
    """Load CSVs as text columns with each row's ``__fid`` and line; broken lines go to csv_rejects.

    ``one_line_records``: a record never spans lines (Porto), so a line with an unclosed quote
    is broken alone instead of swallowing the lines after it.
    """
    con.sql("CREATE OR REPLACE TEMP TABLE csv_rejects (fid INTEGER, line BIGINT, csv_line VARCHAR)")
    if len(paths) == 1:
        _materialise_one_csv(con, paths[0], 0, table, one_line_records)
        return
    parts = [f"{table}_{fid}" for fid in range(len(paths))]
    for fid, (path, part) in enumerate(zip(paths, parts, strict=True)):
        _materialise_one_csv(con, path, fid, part, one_line_records)
    union = " UNION ALL BY NAME ".join(f"SELECT * FROM {part}" for part in parts)
    con.sql(f"CREATE OR REPLACE TEMP TABLE {table} AS {union}")
    for part in parts:
        con.sql(f"DROP TABLE {part}")


def _materialise_one_csv(
    con: duckdb.DuckDBPyConnection, path: Path, fid: int, table: str, one_line_records: bool
) -> None:
    """Load one CSV into ``table`` and its broken lines into csv_rejects.

    The strict read is tried first because DuckDB's reject store makes reading several times
    slower; only a file with broken lines is read again with it.
    """
    delim = literal(_delimiter(path))
    select = (
        f"CREATE OR REPLACE TEMP TABLE {table} AS "
        f"SELECT {fid}::INTEGER AS __fid, row_number() OVER () + 1 AS line, *"
    )
    opts = f"all_varchar=true, header=true, delim={delim}"
    if one_line_records:  # the dialect is known: a damaged line must not fool the sniffer
        opts += ", quote='\"', escape='\"'"
    try:
        con.sql(f"{select} FROM read_csv({_duck_path(path)}, {opts})")
        return
    except duckdb.Error:
        pass
    with tempfile.TemporaryDirectory(prefix="cabbie-csv-") as tmp:
        read, kept = path, None
        con.sql("CREATE OR REPLACE TEMP TABLE csv_rej_file (line BIGINT, csv_line VARCHAR)")
        if one_line_records:
            read, kept = _without_open_quotes(con, path, Path(tmp) / "lines.csv")
        try:
            con.sql(
                f"{select} FROM read_csv({_duck_path(read)}, {opts}, store_rejects=true, "
                "rejects_table='csv_rej_raw', rejects_scan='csv_scan')"
            )
            con.sql(
                "INSERT INTO csv_rej_file SELECT line, any_value(csv_line) FROM csv_rej_raw "
                "GROUP BY line"
            )  # one row per broken line, however many errors it has
            _restore_line_numbers(con, table)
        except duckdb.Error as exc:
            raise InputError(f"{path}: cannot read as CSV ({_first_line(exc)})") from exc
    if kept is not None:  # line numbers of the copy without the open-quote lines -> the file's
        con.register("csv_kept", pa.table({"new": np.arange(1, len(kept) + 1), "orig": kept}))
        for t in (table, "csv_rej_file"):
            con.sql(f"UPDATE {t} SET line = k.orig FROM csv_kept k WHERE {t}.line = k.new")
        con.unregister("csv_kept")
        con.sql("INSERT INTO csv_rej_file SELECT line, text FROM csv_open_quotes")
    con.sql(f"INSERT INTO csv_rejects SELECT {fid}, line, csv_line FROM csv_rej_file")


def _without_open_quotes(
    con: duckdb.DuckDBPyConnection, path: Path, copy: Path
) -> tuple[Path, npt.NDArray[np.int64] | None]:
    """Copy ``path`` to ``copy`` without the lines holding an odd number of quotes.

    Returns what to read and, when lines were left out, the original line number of each line
    of the copy; the left-out lines go to table csv_open_quotes (line, text).
    """
    bad: list[tuple[int, str]] = []
    kept: list[int] = []
    try:
        with open(path, "rb") as src, open(copy, "wb") as dst:
            for n, line in enumerate(src, start=1):
                if n > 1 and line.count(b'"') % 2:
                    bad.append((n, line.rstrip(b"\r\n").decode("utf-8", errors="replace")))
                else:
                    kept.append(n)
                    dst.write(line)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    lines, texts = zip(*bad, strict=True) if bad else ((), ())
    con.register(
        "csv_open_quotes_arrow",
        pa.table({"line": pa.array(lines, pa.int64()), "text": pa.array(texts, pa.string())}),
    )
    con.sql("CREATE OR REPLACE TEMP TABLE csv_open_quotes AS SELECT * FROM csv_open_quotes_arrow")
    con.unregister("csv_open_quotes_arrow")
    if not bad:
        return path, None
    return copy, np.array(kept, dtype=np.int64)


def _restore_line_numbers(con: duckdb.DuckDBPyConnection, table: str) -> None:
    """Turn the good rows' record numbers back into line numbers, skipping the broken lines.

    Record k (counted from 1) is the k-th line >= 2 that is not broken: its line is
    k + 1 + (number of broken lines before it). Broken line i (sorted) has g_i = line_i - 2 - i
    good lines before it, so it precedes record k exactly when g_i < k.
    """
    con.sql("""
        CREATE OR REPLACE TEMP TABLE csv_gaps AS
        SELECT line - 2 - (row_number() OVER (ORDER BY line) - 1) AS good_before
        FROM csv_rej_file
    """)
    con.sql(f"""
        UPDATE {table} SET line = line + (
            SELECT count(*) FROM csv_gaps WHERE good_before < {table}.line - 1)
    """)


def _delimiter(path: Path) -> str:
    """Return the delimiter of a CSV from its header line (bad lines can fool the sniffer)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            header = fh.readline()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from exc
    return max(",;\t|", key=header.count)


def _csv_reject_rows() -> str:
    """SQL rows (in src columns) for the lines DuckDB's CSV reader could not split."""
    return """
        SELECT fid, line::BIGINT AS line, NULL AS vehicle, NULL::DOUBLE AS t,
               NULL::DOUBLE AS lon, NULL::DOUBLE AS lat, NULL::BOOLEAN AS occupied,
               NULL::VARCHAR AS trip_key, csv_line AS raw, 'unparseable' AS reason
        FROM csv_rejects
    """


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


class PortoReader:
    """The Porto taxi CSV (Kaggle ECML/PKDD 2015): one record per trip, a fix every 15 s."""

    name = "porto"
    default_tz: str | None = FORMATS["porto"].tz
    default_bbox: str | None = FORMATS["porto"].bbox
    uses_columns = False
    suffixes: tuple[str, ...] = ()

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the inputs at ``paths``."""
        _materialise_csv(con, paths, "porto_raw", one_line_records=True)
        path = paths[0] if len(paths) == 1 else paths[0].parent
        cols = {r[0].upper() for r in con.sql("DESCRIBE porto_raw").fetchall()}
        missing = {"TRIP_ID", "TAXI_ID", "TIMESTAMP", "POLYLINE"} - cols
        if missing:
            raise InputError(
                f"{path}: not a Porto (Kaggle ECML/PKDD 2015) CSV: missing columns "
                f"{', '.join(sorted(missing))}"
            )
        has_missing = "MISSING_DATA" in cols
        missing_expr = "lower(trim(MISSING_DATA)) = 'true'" if has_missing else "false"
        con.sql(f"""
            CREATE OR REPLACE TEMP VIEW porto_rec AS
            SELECT __fid AS fid, line, trim(TRIP_ID, {_WS}) AS trip_key,
                   trim(TAXI_ID, {_WS}) AS vehicle,
                   try_cast(trim("TIMESTAMP") AS DOUBLE) AS t0, {missing_expr} AS missing,
                   try_cast(POLYLINE AS DOUBLE[][]) AS poly, POLYLINE AS raw
            FROM porto_raw
        """)
        con.sql(f"""
            CREATE OR REPLACE TEMP VIEW src AS
            WITH good AS (SELECT * FROM porto_rec
                          WHERE poly IS NOT NULL AND len(poly) > 0 AND t0 IS NOT NULL
                            AND vehicle <> '' AND trip_key <> ''),
            pts AS (SELECT fid, line, trip_key, vehicle, missing, t0, poly,
                           unnest(range(1, len(poly) + 1)) AS i FROM good)
            SELECT fid, line::BIGINT AS line, vehicle,
                   t0 + {PORTO_INTERVAL_S} * (i - 1) AS t,
                   CASE WHEN len(poly[i]) = 2 THEN poly[i][1] END AS lon,
                   CASE WHEN len(poly[i]) = 2 THEN poly[i][2] END AS lat,
                   NULL::BOOLEAN AS occupied, trip_key,
                   NULL::VARCHAR AS raw,
                   CASE WHEN missing THEN 'missing_data' END AS reason
            FROM pts
            UNION ALL
            SELECT fid, line, vehicle, t0, NULL, NULL, NULL, trip_key,
                   left(raw, 200),
                   CASE WHEN poly IS NOT NULL AND len(poly) = 0 THEN 'no_fixes'
                        ELSE 'unparseable' END
            FROM porto_rec
            WHERE poly IS NULL OR len(poly) = 0 OR t0 IS NULL OR vehicle = '' OR trip_key = ''
            UNION ALL {_csv_reject_rows()}
        """)
        return Source(self.name, [str(p) for p in paths])


# --------------------------------------------------------------------------- generic CSV / Parquet

_ROLES = ("vehicle", "time", "lon", "lat", "occupied", "trip")
_DEFAULT_COLUMNS = {"vehicle": "vehicle_id", "time": "ts", "lon": "lon", "lat": "lat"}


def parse_columns(spec: dict[str, str] | str) -> dict[str, str]:
    """Parse ``vehicle=...,time=...,lon=...,lat=...[,occupied=...][,trip=...]`` into a mapping.

    Missing required roles default to the canonical names (vehicle_id, ts, lon, lat).
    """
    if isinstance(spec, str):
        mapping: dict[str, str] = {}
        for part in filter(None, (p.strip() for p in spec.split(","))):
            role, sep, col = part.partition("=")
            if not sep or not col.strip():
                raise InputError(f"--columns: {part!r} is not ROLE=COLUMN")
            mapping[role.strip()] = col.strip()
    else:
        mapping = dict(spec)
    unknown = set(mapping) - set(_ROLES)
    if unknown:
        raise InputError(
            f"--columns: unknown role(s) {', '.join(sorted(unknown))}; "
            f"roles are {', '.join(_ROLES)}"
        )
    return {**_DEFAULT_COLUMNS, **mapping}


def _q(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class CsvReader:
    """Any delimited text with a header: --columns maps the roles (vehicle, time, lon, lat, ...)."""

    name = "csv"
    default_tz: str | None = FORMATS["csv"].tz
    default_bbox: str | None = FORMATS["csv"].bbox
    uses_columns = True
    suffixes: tuple[str, ...] = ()

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the CSVs at ``paths``; broken lines become rejects."""
        _materialise_csv(con, paths, "tab_raw")
        return _register_tabular(con, self.name, paths, parse_columns(columns), csv=True)


class ParquetReader:
    """Any Parquet file: --columns maps the roles (vehicle, time, lon, lat, ...)."""

    name = "parquet"
    default_tz: str | None = FORMATS["parquet"].tz
    default_bbox: str | None = FORMATS["parquet"].bbox
    uses_columns = True
    suffixes: tuple[str, ...] = ()

    def register(
        self, con: duckdb.DuckDBPyConnection, paths: list[Path], columns: dict[str, str]
    ) -> Source:
        """Register view ``src`` over the Parquet files at ``paths``."""
        parts = []
        for fid, path in enumerate(paths):
            part = (
                f"SELECT {fid}::INTEGER AS __fid, file_row_number + 1 AS line, * "
                f"EXCLUDE (file_row_number) FROM read_parquet({_duck_path(path)}, "
                "file_row_number=true)"
            )
            try:
                con.sql(f"DESCRIBE {part}")
            except duckdb.Error as exc:
                raise InputError(f"{path}: cannot read as Parquet ({_first_line(exc)})") from exc
            parts.append(part)
        try:
            con.sql(f"CREATE OR REPLACE TEMP VIEW tab_raw AS {' UNION ALL BY NAME '.join(parts)}")
        except duckdb.Error as exc:
            raise InputError(f"{paths[0]}: cannot read as Parquet ({_first_line(exc)})") from exc
        return _register_tabular(con, self.name, paths, parse_columns(columns), csv=False)


def _register_tabular(
    con: duckdb.DuckDBPyConnection, fmt: str, paths: list[Path], cols: dict[str, str], *, csv: bool
) -> Source:
    """Register view ``src`` over table ``tab_raw`` (loaded CSV or Parquet files)."""
    base = "tab_raw"
    path = paths[0]
    types = {r[0]: r[1] for r in con.sql(f"DESCRIBE {base}").fetchall() if r[0] != "__fid"}
    cols = _checked_columns(path, cols, types)
    _check_types(path, cols, types)
    time_sql, local = _time_expr(con, base, cols["time"], types[cols["time"]])
    lon = f"try_cast({_q(cols['lon'])} AS DOUBLE)"
    lat = f"try_cast({_q(cols['lat'])} AS DOUBLE)"
    occ = (
        _occupied_expr(cols["occupied"], types[cols["occupied"]])
        if "occupied" in cols
        else "NULL::BOOLEAN"
    )
    occ_raw = _q(cols["occupied"]) if "occupied" in cols else "NULL"
    occ_bad = "(occ_raw IS NOT NULL AND occ IS NULL)"
    trip = f"CAST({_q(cols['trip'])} AS VARCHAR)" if "trip" in cols else "NULL::VARCHAR"
    used = [cols[r] for r in _ROLES if r in cols]
    # The input values travel as they are and become text only for rejected rows (CASE is lazy).
    passthrough = ", ".join(f"{_q(c)} AS _raw{i}" for i, c in enumerate(used))
    raw = "concat_ws(',', " + ", ".join(f"CAST(_raw{i} AS VARCHAR)" for i in range(len(used))) + ")"
    vehicle = _q(cols["vehicle"])
    if csv:
        vehicle = f"nullif(trim({vehicle}), '')"
    rejects = f"UNION ALL {_csv_reject_rows()}" if csv else ""
    con.sql(f"""
        CREATE OR REPLACE TEMP VIEW src AS
        WITH f AS (
            SELECT __fid, line, {vehicle} AS vehicle, {time_sql} AS t, {lon} AS lon, {lat} AS lat,
                   {occ} AS occ, {occ_raw} AS occ_raw, {trip} AS trip_key, {passthrough}
            FROM {base}
        )
        SELECT __fid AS fid, line::BIGINT AS line, vehicle, t, lon, lat, occ AS occupied,
               trip_key, CASE WHEN ok THEN NULL ELSE {raw} END AS raw,
               CASE WHEN ok THEN NULL ELSE 'unparseable' END AS reason
        FROM (SELECT *, vehicle IS NOT NULL AND t IS NOT NULL AND lon IS NOT NULL
                        AND lat IS NOT NULL AND NOT {occ_bad} AS ok FROM f)
        {rejects}
    """)
    roles = (("occupied", "occupied"), ("trip_key", "trip"))
    nulls = tuple(c for c, role in roles if role not in cols)
    return Source(fmt, [str(p) for p in paths], time_is_local=local, null_columns=nulls)


def _checked_columns(path: Path, cols: dict[str, str], types: dict[str, str]) -> dict[str, str]:
    """Return the role -> column mapping after checking every column exists in ``types``.

    A column named ``occupied`` maps the occupied role when --columns does not.
    """
    if "occupied" not in cols and "occupied" in types:  # the canonical name maps itself
        cols = {**cols, "occupied": "occupied"}
    for role, col in cols.items():
        if col not in types:
            raise InputError(
                f"{path}: column {cols[role]!r} (for {role}) not found; columns are "
                f"{', '.join(c for c in types if c != 'line')}; map them with --columns"
            )
    return cols


def _time_expr(con: duckdb.DuckDBPyConnection, base: str, col: str, typ: str) -> tuple[str, bool]:
    """Return (SQL for epoch seconds, whether they are local wall-clock time) for a time column.

    Numbers are epoch seconds (milliseconds when > 1e11), always UTC; zone-aware timestamps are
    converted to UTC; naive timestamps and text are wall-clock time in the run's --tz.
    """
    c = _q(col)
    typ = typ.upper()
    numeric = "CASE WHEN abs(x) > 1e11 THEN x / 1000.0 ELSE x END"
    if typ.startswith("TIMESTAMP WITH TIME ZONE"):
        return f"epoch({c})", False
    if typ.startswith("TIMESTAMP") or typ == "DATETIME":
        return f"epoch({c})", True
    if _is_numeric(typ):
        return numeric.replace("x", f"CAST({c} AS DOUBLE)"), False
    # Text (the only type left, see _check_types): epoch number or timestamp text, decided
    # from the first non-empty value.
    first = scalar(con, f"SELECT {c} FROM {base} WHERE trim({c}) <> '' LIMIT 1")
    if first is not None and _is_number(str(first)):
        return numeric.replace("x", f"try_cast({c} AS DOUBLE)"), False
    return f"epoch(try_cast(trim({c}) AS TIMESTAMP))", True


_NUMERIC = {
    "TINYINT",
    "SMALLINT",
    "INTEGER",
    "BIGINT",
    "HUGEINT",
    "UTINYINT",
    "USMALLINT",
    "UINTEGER",
    "UBIGINT",
    "UHUGEINT",
    "FLOAT",
    "REAL",
    "DOUBLE",
    "DECIMAL",
}
_TIMESTAMP = ("TIMESTAMP", "DATETIME")


def _is_numeric(typ: str) -> bool:
    return typ.upper() in _NUMERIC or typ.upper().startswith("DECIMAL")


def _check_types(path: Path, cols: dict[str, str], types: dict[str, str]) -> None:
    """Raise InputError naming the column when a role's column has a type it cannot hold.

    time: a timestamp, a number (epoch s or ms) or text; lon/lat: a number or text; vehicle:
    any scalar but bytes. occupied and trip are read through text, so any type is fine.
    """
    for role, what in _ROLE_TYPES.items():
        typ = types[cols[role]].upper()
        if role == "time":
            ok = typ == "VARCHAR" or _is_numeric(typ) or typ.startswith(_TIMESTAMP)
        elif role == "vehicle":
            ok = typ != "BLOB" and not typ.endswith("]") and not typ.startswith(_NESTED)
        else:
            ok = typ == "VARCHAR" or _is_numeric(typ)
        if not ok:
            raise InputError(
                f"{path}: column {cols[role]!r} (for {role}) has type {types[cols[role]]}; "
                f"it must hold {what}"
            )


_ROLE_TYPES = {
    "time": "a timestamp, epoch seconds/milliseconds or text",
    "lon": "a number or text",
    "lat": "a number or text",
    "vehicle": "a number or text (not bytes, a list or a struct)",
}
_NESTED = ("STRUCT", "MAP", "UNION", "LIST")


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _occupied_expr(col: str, typ: str) -> str:
    c = _q(col)
    if typ.upper() == "BOOLEAN":
        return c
    return (
        f"CASE WHEN lower(trim(CAST({c} AS VARCHAR))) IN ('1', 'true', 't', 'yes', 'y') THEN true "
        f"WHEN lower(trim(CAST({c} AS VARCHAR))) IN ('0', 'false', 'f', 'no', 'n') THEN false END"
    )


#: Every input format by name (the --format choices, in this order). A new format is one class
#: with ``name``, ``default_tz``, ``default_bbox`` and ``register``, and one entry here.
READERS: dict[str, Reader] = {
    r.name: r
    for r in (
        TDriveReader(),
        GeoLifeReader(),
        PortoReader(),
        CabspottingReader(),
        CsvReader(),
        ParquetReader(),
    )
}
if list(READERS) != list(FORMATS):  # the command line lists FORMATS alone
    raise ImportError("ingest.readers and ingest.formats list other formats")
