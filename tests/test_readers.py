from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cabbie.db import connect
from cabbie.ingest.readers import READERS, Source, open_source, parse_columns, reader_for
from cabbie.ingest.schema import SOURCE_COLUMNS, InputError

TDRIVE = """id,time,long,lat
1,2008-02-02 16:06:08,116.47186,39.91248
1,2008-02-02 16:16:08,116.47217,39.92498
1,not a time,116.4,39.9
1,2008-02-02 16:26:08,116.47,39.92,extra

1,2008-02-02 16:36:08,abc,39.92
"""


def _rows(con, where: str = "true") -> list[dict]:  # type: ignore[no-untyped-def]
    rel = con.sql(f"SELECT * FROM src WHERE {where} ORDER BY fid, line")
    return rel.to_arrow_table().to_pylist()


def test_tdrive_header_blank_and_bad_lines(tmp_path: Path) -> None:
    (tmp_path / "1.txt").write_text(TDRIVE)
    con = connect()
    src = open_source(con, "tdrive", tmp_path)
    rows = _rows(con)
    assert [r["line"] for r in rows] == [2, 3, 4, 5, 7]
    assert [r["reason"] for r in rows] == [None, None, "unparseable", "unparseable", "unparseable"]
    assert rows[2]["raw"] == "1,not a time,116.4,39.9"
    assert src.lines_skipped == 2  # the header and the blank line
    assert src.time_is_local
    assert rows[0]["t"] == pytest.approx(1201968368.0)  # naive 16:06:08 (converted later)
    assert list(rows[0]) == list(SOURCE_COLUMNS)


def test_tdrive_without_header_and_zip(tmp_path: Path) -> None:
    body = "\n".join(TDRIVE.splitlines()[1:3]) + "\n"
    zpath = tmp_path / "taxis.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        zf.writestr("release/taxi_log_2008_by_id/1.txt", body)
        zf.writestr("release/taxi_log_2008_by_id/2.txt", body.replace("1,", "2,"))
    con = connect()
    src = open_source(con, "tdrive", zpath)
    rows = _rows(con)
    assert len(src.files) == 2 and src.lines_skipped == 0
    assert [(r["vehicle"], r["line"], r["reason"]) for r in rows] == [
        ("1", 1, None),
        ("1", 2, None),
        ("2", 1, None),
        ("2", 2, None),
    ]


def test_unreadable_files_give_one_clear_error(tmp_path: Path) -> None:
    con = connect()
    with pytest.raises(InputError, match="no such file"):
        open_source(con, "tdrive", tmp_path / "missing")
    bad = tmp_path / "bin"
    bad.mkdir()
    (bad / "7.txt").write_bytes(b"1,2008-02-02 16:06:08,116.4,39.9\n\x00\x01\x02")
    with pytest.raises(InputError, match=r"7\.txt: line 2: binary"):
        open_source(con, "tdrive", bad)
    with pytest.raises(InputError, match=r"no \*\.txt files"):
        open_source(con, "tdrive", _empty_dir(tmp_path))
    with pytest.raises(InputError, match=r"unknown --format 'gpx'; choose one of tdrive, geo"):
        open_source(con, "gpx", tmp_path)


def test_the_registry_names_every_format_with_its_time_zone() -> None:
    assert {name: r.default_tz for name, r in READERS.items()} == {
        "tdrive": "Asia/Shanghai",
        "geolife": "Asia/Shanghai",
        "porto": "Europe/Lisbon",
        "cabspotting": "America/Los_Angeles",
        "csv": None,  # no city: --tz is required (readers.tz_for)
        "parquet": None,
    }
    assert {name: r.default_bbox for name, r in READERS.items()} == {
        "tdrive": "beijing-4th-ring",
        "geolife": "beijing-4th-ring",
        "porto": "porto",
        "cabspotting": "sf",
        "csv": None,  # no city: the data's own extent (readers.bbox_for)
        "parquet": None,
    }
    assert all(r.name == name for name, r in READERS.items())
    assert reader_for("porto") is READERS["porto"]
    with pytest.raises(InputError, match=r"'GPX'.*porto, cabspotting, csv, parquet"):
        reader_for("GPX")


def test_a_new_format_is_one_class_and_one_registry_entry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    class OneFixReader:
        name = "onefix"
        default_tz = "Europe/Paris"
        default_bbox = None

        def register(self, con, path: Path, columns: dict[str, str]) -> Source:  # type: ignore[no-untyped-def]
            con.sql(
                "CREATE OR REPLACE TEMP VIEW src AS SELECT 0::INTEGER AS fid, 1::BIGINT AS line, "
                "'v' AS vehicle, 1.2e9::DOUBLE AS t, 2.35 AS lon, 48.85 AS lat, "
                "NULL::BOOLEAN AS occupied, NULL::VARCHAR AS trip_key, NULL::VARCHAR AS raw, "
                "NULL::VARCHAR AS reason"
            )
            return Source(self.name, [str(path)])

    monkeypatch.setitem(READERS, "onefix", OneFixReader())
    con = connect()
    src = open_source(con, "onefix", tmp_path)
    assert src.fmt == "onefix" and reader_for("onefix").default_tz == "Europe/Paris"
    assert [c[0] for c in con.sql("DESCRIBE src").fetchall()] == list(SOURCE_COLUMNS)


def _empty_dir(tmp_path: Path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_geolife_user_from_path_and_header(tmp_path: Path) -> None:
    d = tmp_path / "Data" / "042" / "Trajectory"
    d.mkdir(parents=True)
    header = (
        "Geolife trajectory\nWGS 84\nAltitude is in Feet\nReserved 3\n"
        "0,2,255,My Track,0,0,2,8421376\n0\n"
    )
    (d / "20081023025304.plt").write_text(
        header + "39.984702,116.318417,0,492,39744.1201851852,2008-10-23,02:53:04\n"
        "39.984683,116.31845,0,492,39744.1202546296,2008-10-23,02:53:10\nbroken\n"
    )
    con = connect()
    src = open_source(con, "geolife", tmp_path / "Data")
    rows = _rows(con)
    assert src.lines_skipped == 6 and not src.time_is_local
    assert [(r["vehicle"], r["line"], r["reason"]) for r in rows] == [
        ("042", 7, None),
        ("042", 8, None),
        ("042", 9, "unparseable"),
    ]
    assert rows[0]["lat"] == pytest.approx(39.984702) and rows[0]["lon"] == pytest.approx(
        116.318417
    )
    assert rows[0]["t"] == pytest.approx(1224730384.0)  # 2008-10-23 02:53:04 GMT


def _porto_csv(path: Path, records: list[list[str]]) -> None:
    head = (
        "TRIP_ID,CALL_TYPE,ORIGIN_CALL,ORIGIN_STAND,TAXI_ID,TIMESTAMP,DAY_TYPE,MISSING_DATA,"
        "POLYLINE"
    )
    lines = [head] + [",".join(r) for r in records]
    path.write_text("\n".join(lines) + "\n")


def test_porto_polyline_missing_data_and_bad_records(tmp_path: Path) -> None:
    poly = json.dumps([[-8.61, 41.14], [-8.62, 41.15], [-8.63, 41.16]])
    p = tmp_path / "train.csv"
    _porto_csv(
        p,
        [
            [
                "1372636858620000589\t",
                "C",
                "",
                "",
                "20000589",
                "1372636858",
                "A",
                "False",
                f'"{poly}"',
            ],
            ["2", "C", "", "", "20000590", "1372636900", "A", "True", f'"{poly}"'],
            ["3", "C", "", "", "20000591", "1372636900", "A", "False", '"[]"'],
            ["4", "C", "", "", "20000592", "1372636900", "A", "False", '"[[-8.6,"'],
        ],
    )
    con = connect()
    src = open_source(con, "porto", p)
    rows = _rows(con)
    first = [r for r in rows if r["trip_key"] == "1372636858620000589"]
    assert [r["t"] - 1372636858 for r in first] == [0, 15, 30]
    assert [r["lon"] for r in first] == [-8.61, -8.62, -8.63]
    assert all(r["line"] == 2 for r in first) and src.fmt == "porto"
    by_reason = sorted((r["line"], r["reason"]) for r in rows if r["reason"])
    assert by_reason == [(3, "missing_data")] * 3 + [(4, "no_fixes"), (5, "unparseable")]


def test_porto_wrong_columns(tmp_path: Path) -> None:
    p = tmp_path / "x.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="missing columns"):
        open_source(connect(), "porto", p)


def test_csv_with_column_mapping_and_occupancy(tmp_path: Path) -> None:
    p = tmp_path / "fixes.csv"
    p.write_text(
        "car,when,x,y,busy\n"
        "a,2024-03-04 08:00:00,116.4,39.9,1\n"
        "a,2024-03-04 08:00:30,116.41,39.9,0\n"
        "a,2024-03-04 08:01:00,116.42,39.9,maybe\n"
        "b,,116.4,39.9,1\n"
    )
    con = connect()
    src = open_source(
        con, "csv", p, columns=parse_columns("vehicle=car,time=when,lon=x,lat=y,occupied=busy")
    )
    rows = _rows(con)
    assert src.time_is_local  # naive text timestamps are wall-clock time in --tz
    assert [r["occupied"] for r in rows[:2]] == [True, False]
    assert [r["reason"] for r in rows] == [None, None, "unparseable", "unparseable"]
    assert rows[2]["raw"] == "a,2024-03-04 08:01:00,116.42,39.9,maybe"


def test_csv_missing_column_is_named(tmp_path: Path) -> None:
    p = tmp_path / "fixes.csv"
    p.write_text("car,when,x,y\na,1,2,3\n")
    with pytest.raises(InputError, match="'vehicle_id' \\(for vehicle\\) not found"):
        open_source(connect(), "csv", p)
    with pytest.raises(InputError, match="unknown role"):
        parse_columns("speed=v")


def test_csv_broken_lines_are_rejects_with_their_line(tmp_path: Path) -> None:
    p = tmp_path / "fixes.csv"
    p.write_text(
        "vehicle_id,ts,lon,lat\n1,1700000000,116.4,39.9\n1,1700000030,116.4\n"
        "1,1700000060,116.4,39.9,9,9\n1,1700000090,116.41,39.9\n"
    )
    con = connect()
    open_source(con, "csv", p)
    rows = _rows(con)
    assert sorted(r["line"] for r in rows if r["reason"]) == [3, 4]
    # The good rows keep their own line numbers, after the broken lines too.
    assert sorted(r["line"] for r in rows if r["reason"] is None) == [2, 5]


def test_parquet_epoch_ms_and_timestamptz(tmp_path: Path) -> None:
    p = tmp_path / "f.parquet"
    pq.write_table(
        pa.table(
            {
                "vehicle_id": [1, 1],
                "ts": pa.array([1_700_000_000_000, 1_700_000_030_000]),
                "lon": [116.4, 116.41],
                "lat": [39.9, 39.9],
            }
        ),
        p,
    )
    con = connect()
    src = open_source(con, "parquet", p)
    assert [r["t"] for r in _rows(con)] == [1_700_000_000.0, 1_700_000_030.0]
    assert not src.time_is_local
    p2 = tmp_path / "g.parquet"
    pq.write_table(
        pa.table(
            {
                "vehicle_id": ["x"],
                "ts": pa.array([1_700_000_000_000], pa.timestamp("ms", tz="UTC")),
                "lon": [116.4],
                "lat": [39.9],
            }
        ),
        p2,
    )
    open_source(con, "parquet", p2)
    assert _rows(con)[0]["t"] == 1_700_000_000.0
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"PAR1 not really")
    with pytest.raises(InputError, match=r"bad\.parquet: cannot read as Parquet"):
        open_source(con, "parquet", bad)


def test_csv_line_numbers_survive_many_broken_lines(tmp_path: Path) -> None:
    p = tmp_path / "fixes.csv"
    lines = [
        "vehicle_id,ts,lon,lat",
        "1,1700000000,116.4,39.9",
        "1,1700000030",
        "x",
        "1,1700000060,116.41,39.9",
        "1,1700000090,abc,39.9",
        "1,2,3,4,5,6",
        "1,1700000120,116.42,39.9",
    ]
    p.write_text("\n".join(lines) + "\n")
    con = connect()
    open_source(con, "csv", p)
    rows = {r["line"]: r for r in _rows(con)}
    assert sorted(rows) == [2, 3, 4, 5, 6, 7, 8]
    assert rows[6]["reason"] == "unparseable" and rows[6]["raw"].startswith("1,1700000090,abc")
    assert [rows[k]["reason"] for k in (2, 5, 8)] == [None, None, None]
    assert rows[8]["t"] == 1700000120.0
