"""Regression tests for the ingest defects of issue 11 (a hostile user's inputs and settings).

Each fails on 71cf04a: literal paths, zip bombs, the day-span cap, settings checked at the
boundary, no lost or unrecorded rows, one line and exit 2 instead of a traceback.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.db import connect, literal
from cabbie.grid import Grid
from cabbie.ingest import archives
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.readers import open_source
from cabbie.ingest.schema import MOVES_SCHEMA, InputError
from cabbie.ingest.ttm import MAX_DAY_SPAN, build_ttm

runner = CliRunner()

CSV = "vehicle_id,ts,lon,lat\n1,2008-02-04 09:00:00,116.40,39.90\n"
TDRIVE = "1,2008-02-04 09:00:00,116.40,39.90\n1,2008-02-04 09:01:00,116.401,39.901\n"


def _count(con) -> int:  # type: ignore[no-untyped-def]
    return int(con.sql("SELECT count(*) FROM src").fetchall()[0][0])


def _cli(*args: str | Path) -> tuple[int, str]:
    res = runner.invoke(app, [str(a) for a in args])
    # A user error ends in typer.Exit (SystemExit); anything else would be a traceback.
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    return res.exit_code, res.output


def _one_line_error(code: int, output: str, *needles: str) -> None:
    assert code == 2, output
    assert "Traceback" not in output
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), output
    for needle in needles:
        assert needle in output, output


# ------------------------------------------------------------------ item 3: literal paths


def test_literal_path_with_glob_characters_is_read_literally(tmp_path: Path) -> None:
    (tmp_path / "a*.csv").write_text(CSV)
    (tmp_path / "ab.csv").write_text(CSV + CSV.splitlines()[1] + "\n")
    con = connect()
    src = open_source(con, "csv", tmp_path / "a*.csv")
    assert _count(con) == 1 and src.files == [str(tmp_path / "a*.csv")]
    pq.write_table(
        pa.table({"vehicle_id": ["1"], "ts": [1.2e9], "lon": [1.0], "lat": [1.0]}),
        tmp_path / "p[1].parquet",
    )
    pq.write_table(
        pa.table({"vehicle_id": ["2"], "ts": [1.2e9], "lon": [1.0], "lat": [1.0]}),
        tmp_path / "p1.parquet",
    )
    con = connect()
    open_source(con, "parquet", tmp_path / "p[1].parquet")
    assert con.sql("SELECT vehicle FROM src").fetchall() == [("1",)]


def test_glob_reads_every_match_as_its_own_file(tmp_path: Path) -> None:
    (tmp_path / "a1.csv").write_text(CSV + "1,broken\n" + CSV.splitlines()[1] + "\n")
    (tmp_path / "a2.csv").write_text(CSV)
    (tmp_path / "b.csv").write_text(CSV)
    con = connect()
    with pytest.raises(InputError, match="no such file"):
        open_source(con, "csv", tmp_path / "a*.csv")
    src = open_source(con, "csv", tmp_path / "a*.csv", glob=True)
    assert src.files == [str(tmp_path / "a1.csv"), str(tmp_path / "a2.csv")]
    rows = con.sql("SELECT fid, line, reason FROM src ORDER BY fid, line").fetchall()
    assert rows == [(0, 2, None), (0, 3, "unparseable"), (0, 4, None), (1, 2, None)]
    with pytest.raises(InputError, match="matched no file"):
        open_source(con, "csv", tmp_path / "z*.csv", glob=True)


def test_glob_option_of_the_cli(tmp_path: Path) -> None:
    for name in ("a1.txt", "a2.txt", "b.txt"):
        (tmp_path / name).write_text(TDRIVE.replace("1,", f"{name[:2]},"))
    out = tmp_path / "run"
    code, output = _cli(
        "ingest",
        "--format",
        "tdrive",
        tmp_path / "a*.txt",
        "--out",
        out,
        "--glob",
    )
    assert code == 0, output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["files"] == 2 and manifest["stages"]["clean"]["rows_in"] == 4
    assert "--glob" in runner.invoke(app, ["ingest", "--help"]).output


# ------------------------------------------------------------------ item 4: zip members


def test_zip_member_beyond_the_ratio_is_refused(tmp_path: Path) -> None:
    z = tmp_path / "bomb.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("ok.txt", TDRIVE)
        zf.writestr("big.txt", TDRIVE * 200_000)  # ~13 MB of one repeated pair of lines
    with pytest.raises(InputError, match=r"bomb\.zip!big\.txt: expands .*200x"):
        open_source(connect(), "tdrive", z)


def test_zip_member_beyond_the_size_limit_is_refused_while_streaming(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    z = tmp_path / "taxis.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("1.txt", TDRIVE * 50)
    monkeypatch.setattr(archives, "MAX_MEMBER_BYTES", 1000)
    with pytest.raises(InputError, match=r"taxis\.zip!1\.txt: expands"):
        open_source(connect(), "tdrive", z)
    monkeypatch.setattr(archives, "MAX_MEMBER_BYTES", 10**6)
    con = connect()
    open_source(con, "tdrive", z)
    assert _count(con) == 100


# ------------------------------------------------------------------ item 5: the day span


def _moves(path: Path, days: list[str]) -> None:
    n = len(days)
    table = pa.table(
        {
            "trip_id": np.arange(n),
            "step": np.zeros(n, np.int32),
            "t_enter": pa.array([f"{d} 09:00:00" for d in days]).cast(pa.timestamp("ms")),
            "day": pa.array(np.array(days, dtype="datetime64[D]")),
            "slot": np.zeros(n, np.int16),
            "row": np.zeros(n, np.int16),
            "col": np.zeros(n, np.int16),
            "direction": np.zeros(n, np.int8),
            "traverse_s": np.full(n, 60.0),
        }
    )
    pq.write_table(table.cast(MOVES_SCHEMA), path)


def test_maps_refuse_a_day_span_past_the_cap(tmp_path: Path) -> None:
    grid = Grid.from_bbox((116.0, 39.0, 116.1, 39.1), rows=2, cols=2)
    cfg = IngestConfig(tz="UTC", weekdays_only=False)
    _moves(tmp_path / "m.parquet", ["2008-02-04", "2099-06-01"])
    with pytest.raises(InputError, match=r"2008-02-04 to 2099-06-01.*at most 366 days"):
        build_ttm(connect(), tmp_path / "m.parquet", grid, cfg)
    _moves(tmp_path / "ok.parquet", ["2008-02-04", "2009-02-03"])  # 366 days: allowed
    maps = build_ttm(connect(), tmp_path / "ok.parquet", grid, cfg)
    assert len(maps.day) == MAX_DAY_SPAN


# ------------------------------------------------------------------ item 8: settings


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--max-speed", "nan"], ["--max-speed nan", "above 0"]),
        (["--max-speed", "inf"], ["--max-speed inf"]),
        (["--max-speed", "-1"], ["--max-speed -1"]),
        (["--gap", "0"], ["--gap 0"]),
        (["--stay", "0s"], ["--stay 0"]),
        (["--min-cells", "1"], ["--min-cells 1", "from 2"]),
        (["--slot", "0"], ["--slot 0s", "divides a day"]),
        (["--slot", "7min"], ["--slot 420s"]),
        (["--slot", "8h"], ["--hours 8-20", "--slot 28800s"]),
        (["--hours", "07:99-19:00"], ["07:99", "minutes 00-59"]),
        (["--hours", "25-26"], ["25-26", "hours 0-24"]),
        (["--hours", "20-8"], ["20-8", "before the end"]),
        (["--format", "tdrive", "--columns", "vehicle=v"], ["--columns", "--format tdrive"]),
        (["--format", "geolife", "--columns", "time=t"], ["--columns", "--format geolife"]),
        (["--format", "porto", "--columns", "time=t"], ["--columns", "--format porto"]),
    ],
)
def test_bad_settings_are_one_line_errors(
    tmp_path: Path, args: list[str], needles: list[str]
) -> None:
    (tmp_path / "in.txt").write_text(TDRIVE)
    run = tmp_path / "run"
    code, output = _cli("ingest", tmp_path / "in.txt", "--out", run, "--format", "tdrive", *args)
    _one_line_error(code, output, *needles)
    assert not (tmp_path / "run" / "manifest.json").exists()


def _strict_json(path: Path) -> dict[str, Any]:
    def refuse(name: str) -> None:
        raise AssertionError(f"{path} holds {name}: not JSON")

    data: dict[str, Any] = json.loads(path.read_text(), parse_constant=refuse)
    return data


def test_manifest_is_strict_json_when_no_fix_is_kept(tmp_path: Path) -> None:
    (tmp_path / "in.txt").write_text("1,2008-02-04 09:00:00,0,0\n")  # one (0, 0) fix
    m = run_ingest(
        IngestRequest(
            "tdrive", tmp_path / "in.txt", tmp_path / "run", cfg=IngestConfig(tz="Asia/Shanghai")
        )
    )
    assert m["stages"]["clean"]["rows_rejected"] == 1
    _strict_json(tmp_path / "run" / "manifest.json")


# ------------------------------------------------------------------ item 9: no lost rows


def test_garbage_first_tdrive_line_is_a_rejected_row(tmp_path: Path) -> None:
    (tmp_path / "1.txt").write_text("garbage here\n" + TDRIVE)
    m = run_ingest(
        IngestRequest("tdrive", tmp_path, tmp_path / "run", cfg=IngestConfig(tz="Asia/Shanghai"))
    )
    clean = m["stages"]["clean"]
    assert clean["rows_in"] == 3 and clean["lines_skipped"] == 0
    assert clean["rows_in"] == clean["rows_kept"] + clean["rows_rejected"]
    rejects = pq.read_table(tmp_path / "run" / "rejects.parquet").to_pylist()
    assert [(r["line"], r["reason"], r["raw"]) for r in rejects] == [
        (1, "unparseable", "garbage here")
    ]


PORTO_HEADER = (
    '"TRIP_ID","CALL_TYPE","ORIGIN_CALL","ORIGIN_STAND","TAXI_ID","TIMESTAMP","DAY_TYPE",'
    '"MISSING_DATA","POLYLINE"\n'
)


def _porto_line(i: int) -> str:
    poly = ",".join(f"[-8.61{j},41.14{j}]" for j in range(3))
    return f'"{i}","C","","","2000{i % 3}","{1372636800 + 600 * i}","A","False","[{poly}]"\n'


def test_an_unclosed_quote_in_porto_costs_that_line_only(tmp_path: Path) -> None:
    lines = [_porto_line(i) for i in range(1, 21)]
    lines[4] = lines[4].replace('"C"', '"C', 1)  # line 6 of the file: one unclosed quote
    (tmp_path / "porto.csv").write_text(PORTO_HEADER + "".join(lines))
    con = connect()
    open_source(con, "porto", tmp_path / "porto.csv")
    bad = con.sql("SELECT line, reason FROM src WHERE reason IS NOT NULL").fetchall()
    assert bad == [(6, "unparseable")]
    good = con.sql("SELECT DISTINCT line FROM src WHERE reason IS NULL ORDER BY 1").fetchall()
    assert [g[0] for g in good] == [n for n in range(2, 22) if n != 6]
    assert _count(con) == 19 * 3 + 1
    m = run_ingest(
        IngestRequest(
            "porto",
            tmp_path / "porto.csv",
            tmp_path / "run",
            bbox="porto",
            cfg=IngestConfig(tz="Europe/Lisbon", weekdays_only=False, hours=(0, 24)),
        )
    )
    clean = m["stages"]["clean"]
    assert clean["rows_in"] == 58 == clean["rows_kept"] + clean["rows_rejected"]
    assert clean["rejected"]["unparseable"] == 1


# ------------------------------------------------------------------ item 10: no tracebacks


def test_out_that_cannot_be_a_run_directory_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "in.txt").write_text(TDRIVE)
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for out in (a_file, a_file / "run", Path("/proc/cabbie-run")):
        code, output = _cli("ingest", "--format", "tdrive", tmp_path / "in.txt", "--out", out)
        _one_line_error(code, output, f"--out {out}")
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o555)
        code, output = _cli(
            "ingest", "--format", "tdrive", tmp_path / "in.txt", "--out", locked / "run"
        )
        _one_line_error(code, output, "--out")


def _parquet(path: Path, time_sql: str, vehicle_sql: str = "'v1'") -> None:
    con = connect()
    con.sql(
        f"COPY (SELECT {vehicle_sql} AS vehicle_id, {time_sql} AS ts, 116.4 AS lon, 39.9 AS lat "
        f"FROM range(3)) TO {literal(path)} (FORMAT parquet)"
    )


@pytest.mark.parametrize(
    "time_sql",
    [
        "DATE '2008-02-04'",
        "TIME '09:00:00'",
        "true",
        "'\\x01'::BLOB",
        "[1, 2]",
        "{'a': 1}",
    ],
)
def test_parquet_time_column_of_an_unusable_type(tmp_path: Path, time_sql: str) -> None:
    _parquet(tmp_path / "in.parquet", time_sql)
    code, output = _cli(
        "ingest",
        tmp_path / "in.parquet",
        "--format",
        "parquet",
        "--out",
        tmp_path / "run",
        "--tz",
        "UTC",
        "--bbox",
        "beijing-4th-ring",
    )
    _one_line_error(code, output, "in.parquet", "'ts' (for time)")


@pytest.mark.parametrize("time_sql", ["1202115600::UINTEGER", "7::TINYINT", "7::UTINYINT"])
def test_parquet_integer_time_columns_are_epoch_seconds(tmp_path: Path, time_sql: str) -> None:
    _parquet(tmp_path / "in.parquet", time_sql)
    code, output = _cli(
        "ingest",
        tmp_path / "in.parquet",
        "--format",
        "parquet",
        "--out",
        tmp_path / "run",
        "--tz",
        "Asia/Shanghai",
        "--bbox",
        "beijing-4th-ring",
    )
    assert code == 0, output
    clean = _strict_json(tmp_path / "run" / "manifest.json")["stages"]["clean"]
    assert clean["rows_in"] == 3 == clean["rows_kept"] + clean["rows_rejected"]


@pytest.mark.parametrize("vehicle_sql", ["'\\x01'::BLOB", "[1, 2]", "{'a': 1}"])
def test_parquet_vehicle_column_of_an_unusable_type(tmp_path: Path, vehicle_sql: str) -> None:
    _parquet(tmp_path / "in.parquet", "1202115600", vehicle_sql)
    code, output = _cli(
        "ingest",
        tmp_path / "in.parquet",
        "--format",
        "parquet",
        "--out",
        tmp_path / "run",
        "--tz",
        "UTC",
        "--bbox",
        "beijing-4th-ring",
    )
    _one_line_error(code, output, "'vehicle_id' (for vehicle)")


def test_out_inside_the_input_directory_resumes(tmp_path: Path) -> None:
    (tmp_path / "1.txt").write_text(TDRIVE)
    req = IngestRequest(
        "tdrive", tmp_path, tmp_path, bbox="data", cfg=IngestConfig(tz="Asia/Shanghai")
    )
    first = run_ingest(req)
    again = run_ingest(req)
    assert again["fingerprint"] == first["fingerprint"]
    assert again["stages"] == first["stages"]  # every stage reused, not redone
    assert again["stages"]["clean"]["rows_in"] == 2


def test_a_parquet_of_one_point_asks_for_a_bbox(tmp_path: Path) -> None:
    """--bbox data (parquet's default) over fixes at one point: one line naming the file."""
    _parquet(tmp_path / "in.parquet", "1202115600")
    args = ["--format", "parquet", "--out", tmp_path / "run", "--tz", "UTC"]
    code, output = _cli("ingest", tmp_path / "in.parquet", *args)
    _one_line_error(code, output, "in.parquet: the fixes span no area", "give --bbox")
