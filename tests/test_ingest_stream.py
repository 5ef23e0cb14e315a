"""The sorted stream's shortcuts give what the plain ways give: batches of whole vehicles cut in
place, constant columns added back instead of sorted, the SQL rejects taken from the stream's
tail instead of a second scan, positions read only at ties, speeds without where(), and a
``cabbie ingest`` process that keeps pandas out writes what an ingest with pandas writes."""

from __future__ import annotations

import itertools
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cabbie.db import connect
from cabbie.grid import Grid
from cabbie.ingest import batch, sql
from cabbie.ingest.clean import duplicate_masks, segment_speed
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.readers import open_source
from cabbie.simulate.sample import write_sample

BBOX = "116.27,39.83,116.49,39.99"


def _stream(vehicles: list[int], cuts: list[int]) -> list[pa.RecordBatch]:
    """The rows of ``vehicles`` (sorted), cut into record batches at ``cuts`` (some empty)."""
    edges = [0, *sorted(cuts), len(vehicles)]
    return [
        pa.record_batch(
            {"vehicle": pa.array(vehicles[a:b], pa.int64()), "row": pa.array(range(a, b))}
        )
        for a, b in itertools.pairwise(edges)
    ]


@pytest.mark.parametrize("join_rows", [0, 3, 1_000])
def test_whole_vehicles_cuts_between_vehicles_only(
    join_rows: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(batch, "JOIN_ROWS", join_rows)
    rng = np.random.default_rng(7)
    for _ in range(60):
        vehicles = np.sort(rng.integers(0, rng.integers(1, 12), rng.integers(1, 60))).tolist()
        cuts = rng.integers(0, len(vehicles) + 1, rng.integers(0, 8)).tolist()
        tables = list(batch.whole_vehicles(_stream(vehicles, cuts)))
        rows = [r for t in tables for r in t.column("row").to_pylist()]
        assert rows == list(range(len(vehicles)))  # every row once, in order
        seen = [set(t.column("vehicle").to_pylist()) for t in tables]
        for i, a in enumerate(seen):  # no vehicle in two tables
            assert all(not a & b for b in seen[i + 1 :])
        assert all(len(t) and t.column("row").num_chunks == 1 for t in tables)


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("stream") / "fixes.parquet"
    write_sample(path, 30_000, seed=5, vehicles_per_day=10)
    return path


def test_sorted_rows_without_constant_columns_equals_the_full_sort(sample: Path) -> None:
    con = connect()
    src = open_source(con, "parquet", sample, columns={}, glob=False, view=False)
    assert src.null_columns == ("trip_key",)  # the sample has occupancy, no trip column
    grid = Grid.from_spec(BBOX, "20x20")
    full = pa.Table.from_batches(list(sql.sorted_rows(con, grid, 4_000)))
    slim = pa.Table.from_batches(
        list(sql.sorted_rows(con, grid, 4_000, one_file=True, null_columns=src.null_columns))
    )
    assert slim.schema == full.schema and slim.equals(full)
    tail = sql.RejectTail(sample.parent / ".tail.parquet")
    both = list(tail.split(sql.sorted_rows(con, grid, 4_000, one_file=True, rejects=True)))
    assert pa.Table.from_batches(both).equals(full)  # the candidates first, as sorted alone
    assert tail.rows == len(con.sql(sql.checked(grid)).filter("reason IS NOT NULL"))
    assert tail.rows and not tail.rescan


def test_the_tail_writes_the_sql_rejects_as_the_second_scan_does(
    sample: Path, tmp_path: Path
) -> None:
    con = connect()
    src = open_source(con, "parquet", sample, columns={}, glob=False, view=False)
    grid = Grid.from_spec(BBOX, "20x20")
    tail = sql.RejectTail(tmp_path / ".tail.parquet")
    for _ in tail.split(sql.sorted_rows(con, grid, 3_000, rejects=True)):
        pass
    assert tail.copy(con, grid, src.files, tmp_path / "a.parquet") == tail.rows
    assert not (tmp_path / ".tail.parquet").exists()
    n = sql.copy_sql_rejects(con, grid, src.files, tmp_path / "b.parquet")
    a, b = pq.read_table(tmp_path / "a.parquet"), pq.read_table(tmp_path / "b.parquet")
    assert n == tail.rows and a.equals(b)
    # A tail that took no row leaves the part to the scan (which writes an empty one in the
    # input's types): here, a tail that was never fed.
    empty = sql.RejectTail(tmp_path / ".none.parquet")
    assert empty.copy(con, grid, src.files, tmp_path / "c.parquet") == n
    assert pq.read_table(tmp_path / "c.parquet").equals(b)


def test_a_rejected_row_with_its_raw_text_is_written_by_the_second_scan(tmp_path: Path) -> None:
    csv = tmp_path / "fixes.csv"
    csv.write_text(
        "vehicle_id,ts,lon,lat\n"
        "a,1200000000,116.3,39.9\n"
        "a,1200000030,116.3,39.9\n"
        "b,notatime,116.3,39.9\n"  # unparseable: raw text
        "b,1200000060,0,0\n"  # invalid coordinate: none
    )
    req = IngestRequest("csv", csv, tmp_path / "run", bbox=BBOX, cfg=IngestConfig(tz="UTC"))
    m = run_ingest(req)
    rejects = pq.read_table(tmp_path / "run" / "rejects.parquet").to_pylist()
    assert [(r["line"], r["reason"], r["raw"]) for r in rejects[:2]] == [
        (4, "unparseable", "b,notatime,116.3,39.9"),
        (5, "invalid_coordinate", None),
    ]
    assert m["stages"]["clean"]["rows_in"] == 4


def test_duplicates_read_positions_at_ties_only() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        n = int(rng.integers(0, 40))
        vid = np.sort(rng.integers(0, 3, n))
        t = np.sort(rng.integers(0, 6, n)).astype(float)
        t = t[np.argsort(vid, kind="stable")]
        lon, lat = rng.integers(0, 2, (2, n + 5)).astype(float)
        rows = np.sort(rng.choice(n + 5, n, replace=False))
        assert all(
            np.array_equal(a, b)
            for a, b in zip(
                duplicate_masks(vid, t, lon, lat, rows=rows),
                duplicate_masks(vid, t, lon[rows], lat[rows]),
                strict=True,
            )
        )


def test_segment_speed_is_the_where_definition() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(0, 30))
        a = [rng.choice([0.0, 1.0, -1.0, np.nan, 5.0], n) for _ in range(6)]
        dist, dt = np.hypot(a[4] - a[1], a[5] - a[2]), a[3] - a[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            want = np.where(dt > 0, dist / np.where(dt > 0, dt, 1), np.where(dist > 0, np.inf, 0.0))
        assert np.array_equal(segment_speed(*a), want, equal_nan=True)


def test_cabbie_ingest_keeps_pandas_out_and_writes_the_same(sample: Path, tmp_path: Path) -> None:
    script = (
        "import sys, atexit\n"
        "atexit.register(lambda: print('pandas loaded:', 'pandas' in sys.modules))\n"
        "from cabbie.entry import main\n"
        "main()\n"
    )
    cli = tmp_path / "cli"
    args = [str(sample), "--out", str(cli), "--format", "parquet", "--tz", "Asia/Shanghai"]
    res = subprocess.run(
        [sys.executable, "-c", script, "ingest", *args, "--bbox", BBOX],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "pandas loaded: False"
    req = IngestRequest(
        "parquet", sample, tmp_path / "lib", bbox=BBOX, cfg=IngestConfig(tz="Asia/Shanghai")
    )
    run_ingest(req)  # in this process, with pandas
    for name in ("points", "rejects", "trips", "moves", "demos"):
        a = pq.read_table(cli / f"{name}.parquet")
        b = pq.read_table(tmp_path / "lib" / f"{name}.parquet")
        assert a.equals(b), name
    a_maps, b_maps = np.load(cli / "ttm.npz"), np.load(tmp_path / "lib" / "ttm.npz")
    for key in ("ttm", "count"):
        assert np.array_equal(a_maps[key], b_maps[key], equal_nan=True)


def test_lean_process_settings_in_a_fresh_process() -> None:
    script = (
        "from cabbie.ingest.lean import keep_pandas_out\n"
        "assert keep_pandas_out() and not keep_pandas_out()\n"
        "try:\n"
        "    import pandas\n"
        "except ModuleNotFoundError as exc:\n"
        "    print('refused', exc.name)\n"
        "import numpy as np, pyarrow as pa\n"
        "print(pa.array(np.arange(3)).to_pylist())\n"
        "from cabbie.ingest.lean import keep_freed_memory\n"
        "print(keep_freed_memory())\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["refused pandas", "[0, 1, 2]"]
    glibc = sys.platform == "linux" and platform.libc_ver()[0] == "glibc"
    assert out.stdout.split("\n")[2] == str(glibc)  # mallopt took the settings
