"""``cabbie match --engine spark`` writes the single-machine match (issue 28 item 4).

A small SUMO city (one morning hour, its own net as RUN/roads) is matched on one machine and
on Spark, and the runs must hold the same traversals.parquet, match_rejects.parquet and
demos.parquet (Arrow ``Table.equals``, in the same row order), etm.npz byte for byte and the same
manifest counts and accuracy; in local mode (several partitions, several part files per task),
through the CLI, and on a standalone master with two workers.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.roads.job import run_match
from cabbie.roads.matching import MatchConfig

pytest.importorskip("pyspark", reason="the spark extra is not installed")
pytest.importorskip("libsumo", reason="the sumo extra is not installed")
if shutil.which("java") is None:
    pytest.skip("no Java (Spark needs Java 17+)", allow_module_level=True)

from pyspark.sql import SparkSession

from cabbie.ingest.spark import spark_session
from cabbie.ingest.sparkcluster import LocalCluster
from cabbie.roads.spark import run_spark_match

pytestmark = pytest.mark.slow
#: Summary entries that may differ between the engines (how long and where, not what).
TIMES = ("setup_s", "match_s", "fixes_per_s", "match_cpu_s", "fixes_per_cpu_s", "seconds")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated SUMO city, ingested, with RUN/roads (not matched yet)."""
    from cabbie.simulate.sumo.config import tiny_spider
    from cabbie.simulate.sumo.scenario import simulate_sumo

    cfg = tiny_spider(incidents_per_day=1.0)
    run = tmp_path_factory.mktemp("city") / "run"
    simulate_sumo(cfg, run, say=lambda m: None)
    _spoil_trips(run / "points.parquet")
    return run


def _spoil_trips(points: Path) -> None:
    """Move three trips far off the network and cut two down to one fix (rejects to match)."""
    table = pq.read_table(points)
    trip = table["trip_id"].to_numpy(zero_copy_only=False)
    ids = np.unique(trip[~np.isnan(trip.astype(float))]).astype(np.int64)
    off, sparse = ids[:3], ids[3:5]
    lon = table["lon"].to_numpy() + np.where(np.isin(trip, off), 0.2, 0.0)
    table = table.set_column(table.schema.get_field_index("lon"), "lon", pa.array(lon))
    first = np.r_[True, trip[1:] != trip[:-1]]
    keep = ~np.isin(trip, sparse) | first
    pq.write_table(table.filter(pa.array(keep)), points)


@pytest.fixture(scope="module")
def single(city: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The city matched on this machine, by ``cabbie match``."""
    run = tmp_path_factory.mktemp("single") / "run"
    shutil.copytree(city, run)
    res = CliRunner().invoke(app, ["match", "--run", str(run)])
    assert res.exit_code == 0, res.output
    return run


@pytest.fixture(scope="module")
def local() -> Iterator[SparkSession]:
    spark = spark_session("local[2]")
    yield spark
    spark.stop()


def _copy(city: Path, to: Path) -> Path:
    shutil.copytree(city, to)
    return to


def _summary(run: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((run / "manifest.json").read_text())["roads"]["match"]
    return data


def assert_same_match(single: Path, spark: Path) -> dict[str, Any]:
    """Assert the two runs hold the same match; return the Spark run's summary."""
    for name in ("traversals", "match_rejects", "demos"):
        a = pq.read_table(single / "roads" / f"{name}.parquet")
        b = pq.read_table(spark / "roads" / f"{name}.parquet")
        assert a.schema.equals(b.schema, check_metadata=True), name  # the same fingerprint
        assert a.equals(b), name  # rows in the same order too
    with np.load(single / "roads" / "etm.npz") as a, np.load(spark / "roads" / "etm.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), key
    sa, sb = _summary(single), _summary(spark)
    assert "engine" not in sa and sb["engine"]["name"] == "spark"
    drop = (*TIMES, "engine")
    assert {k: v for k, v in sa.items() if k not in drop} == {
        k: v for k, v in sb.items() if k not in drop
    }
    assert sb["trips"] > 50 and sb["traversals"] > 300 and sb["accuracy"]["trips"] > 50
    by = sb["trips_by_status"]
    assert by["off_network"] >= 3 and by["too_sparse"] >= 2  # rejects to compare too
    assert not (spark / "roads" / "match" / ".spark").exists()  # the staging parts are gone
    return sb


def test_spark_local_matches_as_the_single_machine(
    city: Path, single: Path, local: SparkSession, tmp_path: Path
) -> None:
    run = _copy(city, tmp_path / "run")
    s = run_spark_match(run, MatchConfig(), spark=local, partitions=5, chunk_trips=7)
    assert s["engine"]["partitions"] == 5 and s["engine"]["master"] == "local[2]"
    assert_same_match(single, run)
    kept = run_match(run, MatchConfig())  # the same fingerprint: the Spark match is kept
    assert kept["engine"]["name"] == "spark"


def test_cli_match_engine_spark_and_its_errors(
    city: Path, single: Path, local: SparkSession, tmp_path: Path
) -> None:
    runner = CliRunner()
    run = _copy(city, tmp_path / "run")
    res = runner.invoke(app, ["match", "--run", str(run), "--engine", "spark"])
    assert res.exit_code == 0, res.output
    assert "matched" in res.output
    assert_same_match(single, run)
    bare = _copy(city, tmp_path / "bare")
    (bare / "roads" / "edges.parquet").unlink()
    for extra, msg in (
        (["--engine", "spark"], "run `cabbie roads` first"),
        (["--master", "local[2]"], "--master is for --engine spark"),
        (["--engine", "flink"], "--engine 'flink'"),
    ):
        res = runner.invoke(app, ["match", "--run", str(bare), *extra])
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output


def test_a_standalone_cluster_matches_as_the_single_machine(
    city: Path, single: Path, tmp_path: Path
) -> None:
    active = SparkSession.getActiveSession()
    if active is not None:  # one Spark context per process: the local one goes
        active.stop()
    with LocalCluster(tmp_path / "cluster", workers=2) as cluster:
        spark = cluster.session()
        try:
            run = _copy(city, tmp_path / "run")
            s = run_spark_match(run, MatchConfig(), spark=spark, partitions=4, chunk_trips=50)
            assert s["engine"]["master"] == cluster.url and s["engine"]["parallelism"] == 2
        finally:
            spark.stop()
    assert_same_match(single, run)
