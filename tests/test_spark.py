"""``cabbie ingest --engine spark`` writes the DuckDB engine's artifacts (issue 28).

Each test ingests one input with both engines and requires the same points, rejects, trips,
moves and demos (Arrow ``Table.equals`` once sorted on every column, dictionaries decoded),
ttm.npz equal byte for byte, and the same manifest counts. Local mode (``local[2]``) on
generated data (Parquet files, T-Drive and Cabspotting text) and on ../shared/data; then a
standalone master with two workers on localhost, with and without a worker killed mid-job.
"""

from __future__ import annotations

import gzip
import json
import shutil
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.simulate.sample import write_sample

pytest.importorskip("pyspark", reason="the spark extra is not installed")
if shutil.which("java") is None:
    pytest.skip("no Java (Spark needs Java 17+)", allow_module_level=True)

from pyspark.sql import SparkSession

from cabbie.ingest.spark import run_spark_ingest, spark_session
from cabbie.ingest.sparkcluster import LocalCluster

pytestmark = pytest.mark.slow
CFG = IngestConfig(tz="Asia/Shanghai")
#: The generated fixes' city: csv, parquet and cabspotting would assume another extent.
BOX = "beijing-4th-ring"
#: Manifest entries that may differ between the engines (how long, not what).
TIMES = ("seconds", "timings_s")


@pytest.fixture(scope="module")
def local() -> Iterator[SparkSession]:
    spark = spark_session("local[2]")
    yield spark
    spark.stop()


def _stop_active() -> None:
    active = SparkSession.getActiveSession()
    if active is not None:
        active.stop()


def _normalised(table: pa.Table) -> pa.Table:
    cols = {}
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        cols[name] = col.dictionary_decode() if pa.types.is_dictionary(col.type) else col
    t = pa.table(cols)
    return t.sort_by([(name, "ascending") for name in t.column_names])


def assert_same_run(duck: Path, spark: Path) -> dict[str, Any]:
    """Assert the two runs hold the same artifacts and counts; return the Spark manifest."""
    for name in ("points", "rejects", "trips", "moves", "demos"):
        a, b = pq.read_table(duck / f"{name}.parquet"), pq.read_table(spark / f"{name}.parquet")
        assert a.schema.equals(b.schema), name
        assert _normalised(a).equals(_normalised(b)), name
    with np.load(duck / "ttm.npz") as a, np.load(spark / "ttm.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), key
    ma, mb = (pq_json(p / "manifest.json") for p in (duck, spark))
    for stage in ("clean", "ttm", "demos"):
        ea = {k: v for k, v in ma["stages"][stage].items() if k not in TIMES}
        eb = {k: v for k, v in mb["stages"][stage].items() if k not in TIMES}
        assert ea == eb, stage
    assert mb["engine"]["name"] == "spark" and ma["fingerprint"] == mb["fingerprint"]
    assert not (spark / ".spark").exists()  # the staging parts are gone
    return mb


def pq_json(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def _both(req: IngestRequest, tmp: Path, spark: SparkSession, **kw: Any) -> dict[str, Any]:
    """Ingest ``req`` with each engine (into tmp/duck and tmp/spark) and compare the runs."""
    duck = run_ingest(IngestRequest(**{**req.__dict__, "out": tmp / "duck"}))
    sreq = IngestRequest(**{**req.__dict__, "out": tmp / "spark"})
    m = run_spark_ingest(sreq, spark=spark, **kw)
    assert duck["stages"]["clean"]["trips"] > 0 and duck["stages"]["clean"]["rows_rejected"] > 0
    assert m["fingerprint"] == duck["fingerprint"]
    return assert_same_run(tmp / "duck", tmp / "spark")


@pytest.fixture(scope="module")
def parquet_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Generated fixes in four Parquet files of a hive-partitioned dataset (a vehicle's rows
    in several of them)."""
    d = tmp_path_factory.mktemp("parquet")
    write_sample(d / "all.parquet", 60_000, seed=3, vehicles_per_day=15)
    table = pq.read_table(d / "all.parquet")
    (d / "all.parquet").unlink()
    step = -(-len(table) // 4)
    for i in range(4):
        (d / f"part={i}").mkdir()
        pq.write_table(table.slice(i * step, step), d / f"part={i}" / "fixes.parquet")
    return d


def test_parquet_files_equal_the_duckdb_engine(
    local: SparkSession, parquet_dir: Path, tmp_path: Path
) -> None:
    req = IngestRequest(
        "parquet", parquet_dir / "**" / "*.parquet", tmp_path, bbox=BOX, cfg=CFG, glob=True
    )
    m = _both(req, tmp_path, local, partitions=5)  # 5 ranges of vehicles, numbers not text
    assert m["files"] == 4 and m["engine"]["master"] == "local[2]"


def _text_inputs(sample: Path, root: Path) -> tuple[Path, Path]:
    """Write the sample's fixes as T-Drive files (local time, a header, broken lines) and as
    Cabspotting files (gzip and plain, lines out of order, broken lines); return both dirs."""
    table = pq.read_table(sample).slice(0, 20_000)
    veh = table["vehicle_id"].to_numpy()
    ts = table["ts"].cast(pa.int64()).to_numpy() // 1000
    lon, lat = table["lon"].to_numpy(), table["lat"].to_numpy()
    occ = table["occupied"].to_numpy()
    tz = ZoneInfo("Asia/Shanghai")
    tdrive, cabs = root / "tdrive", root / "cabs"
    tdrive.mkdir()
    cabs.mkdir()
    for v in np.unique(veh):
        i = np.flatnonzero(veh == v)
        local_t = [datetime.fromtimestamp(int(t), UTC).astimezone(tz) for t in ts[i]]
        rows = [
            f"{v},{d:%Y-%m-%d %H:%M:%S},{float(x)!r},{float(y)!r}"
            for d, x, y in zip(local_t, lon[i], lat[i], strict=True)
        ]
        (tdrive / f"{v}.txt").write_text("\n".join(["id,time,long,lat", *rows, "not,a,fix"]))
        cab = [
            f"{float(y)!r} {float(x)!r} {int(o)} {t}"
            for x, y, o, t in zip(lon[i], lat[i], occ[i], ts[i], strict=True)
        ]
        body = "\n".join([*cab[::-1], "1 2 x"]).encode()  # newest first, as Cabspotting's
        if v % 2:
            (cabs / f"new_cab{v}.txt.gz").write_bytes(gzip.compress(body))
        else:
            (cabs / f"new_cab{v}.txt").write_bytes(body)
    return tdrive, cabs


def test_tdrive_and_cabspotting_text_equal_the_duckdb_engine(
    local: SparkSession, parquet_dir: Path, tmp_path: Path
) -> None:
    tdrive, cabs = _text_inputs(parquet_dir / "part=0" / "fixes.parquet", tmp_path)
    # T-Drive: local wall-clock time, text vehicle ids, DuckDB's sort and reject merge.
    _both(IngestRequest("tdrive", tdrive, tmp_path / "t", cfg=CFG), tmp_path / "t", local)
    # Cabspotting: the by-vehicle path of the DuckDB engine (its rejects written as it goes).
    cfg = IngestConfig(tz="Asia/Shanghai", occupied_only=False)
    req = IngestRequest("cabspotting", cabs, tmp_path / "c", bbox=BOX, cfg=cfg)
    _both(req, tmp_path / "c", local)


def test_cli_engine_spark_and_its_errors(
    local: SparkSession, parquet_dir: Path, tmp_path: Path
) -> None:
    runner = CliRunner()
    base = [
        "ingest",
        str(parquet_dir / "part=1" / "fixes.parquet"),
        "--format",
        "parquet",
        "--tz",
        "Asia/Shanghai",
        "--bbox",
        BOX,
    ]
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "duck")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, [*base, "--out", str(tmp_path / "spark"), "--engine", "spark", "--master", "local[2]"]
    )
    assert res.exit_code == 0, res.output
    assert_same_run(tmp_path / "duck", tmp_path / "spark")
    assert SparkSession.getActiveSession() is not None  # the CLI kept the session it found
    for extra, msg in (
        (["--engine", "spark", "--bbox", "data"], "--bbox data"),
        (["--master", "local[2]"], "--master is for --engine spark"),
        (["--engine", "flink"], "--engine 'flink'"),
    ):
        res = runner.invoke(app, [*base, "--out", str(tmp_path / "x"), *extra])
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output


def test_a_bad_file_is_one_error_naming_it(local: SparkSession, tmp_path: Path) -> None:
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "1.txt").write_bytes(b"1,2008-02-04 10:00:00,116.3,39.9\n\0\0")
    req = IngestRequest("tdrive", tmp_path / "in", tmp_path / "out", cfg=CFG)
    with pytest.raises(Exception, match=r"1\.txt: line 2: binary content") as err:
        run_spark_ingest(req, spark=local)
    assert type(err.value).__name__ == "CabbieError"


# --------------------------------------------------------------------------- ../shared/data


@pytest.mark.realdata
def test_shared_tdrive_porto_cabspotting_equal_the_duckdb_engine(
    local: SparkSession, shared_data: Path, tmp_path: Path
) -> None:
    cfg = IngestConfig(tz="Asia/Shanghai", hours=(16, 17), weekdays_only=False)
    _both(IngestRequest("tdrive", shared_data / "tdrive", tmp_path, cfg=cfg), tmp_path / "t", local)
    cfg = IngestConfig(tz="Europe/Lisbon", hours=(0, 24), weekdays_only=False)
    porto = shared_data / "porto" / "train_800.csv"
    _both(IngestRequest("porto", porto, tmp_path, bbox="porto", cfg=cfg), tmp_path / "p", local)
    cabs = tmp_path / "cabs"
    cabs.mkdir()
    for f in sorted((shared_data / "cabspotting-sf" / "cabspottingdata").glob("new_*.txt.gz"))[:12]:
        (cabs / f.name).symlink_to(f)
    cfg = IngestConfig(tz="America/Los_Angeles")
    _both(IngestRequest("cabspotting", cabs, tmp_path, bbox="sf", cfg=cfg), tmp_path / "c", local)


# --------------------------------------------------------------------------- a real cluster


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalCluster]:
    _stop_active()  # one Spark context per process: the local one goes
    with LocalCluster(tmp_path_factory.mktemp("cluster"), workers=2) as c:
        yield c
        _stop_active()


def test_standalone_cluster_equals_the_duckdb_engine_and_survives_a_lost_worker(
    cluster: LocalCluster, parquet_dir: Path, tmp_path: Path
) -> None:
    spark = cluster.session()
    tracker = spark.sparkContext.statusTracker()
    assert spark.sparkContext.master == cluster.url
    req = IngestRequest(
        "parquet", parquet_dir / "**" / "*.parquet", tmp_path, bbox=BOX, cfg=CFG, glob=True
    )
    _both(req, tmp_path / "ok", spark, partitions=7)

    # Kill worker 0 (and its executor) while the process stage (7 tasks) is under way.
    seen: dict[str, Any] = {}

    def killer() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and "killed" not in seen:
            for sid in tracker.getActiveStageIds():
                info = tracker.getStageInfo(sid)
                if info and info.numTasks == 7 and info.numActiveTasks > 0:
                    seen["at"] = (info.numCompletedTasks, info.numTasks)
                    seen["killed"] = cluster.kill_worker(0)
                    return
            time.sleep(0.05)

    thread = threading.Thread(target=killer)
    thread.start()
    _both(req, tmp_path / "fault", spark, partitions=7)
    thread.join()
    assert seen.get("killed"), "the process stage was never seen running"
    done, total = seen["at"]
    assert done < total  # killed mid-stage, yet the artifacts are the same
    assert cluster.workers[0].poll() is not None and cluster.workers[1].poll() is None
