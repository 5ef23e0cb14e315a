"""Integration tests on ../shared/data (skip cleanly when it is absent)."""

from __future__ import annotations

import csv
import gzip
import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest

pytestmark = pytest.mark.realdata


def _check_accounting(out: Path, m: dict) -> dict:
    c = m["stages"]["clean"]
    assert c["rows_in"] == c["rows_kept"] + c["rows_rejected"]
    assert pq.read_metadata(out / "points.parquet").num_rows == c["rows_kept"]
    assert pq.read_metadata(out / "rejects.parquet").num_rows == c["rows_rejected"]
    assert c["trips"] > 0 and c["moves"] > 0
    return c


def test_tdrive_sample(shared_data: Path, tmp_path: Path) -> None:
    cfg = IngestConfig(tz="Asia/Shanghai", hours=(16, 17), weekdays_only=False)
    m = run_ingest(IngestRequest("tdrive", shared_data / "tdrive", tmp_path, cfg=cfg))
    c = _check_accounting(tmp_path, m)
    lines = sum(
        sum(1 for ln in p.read_text().splitlines() if ln.strip())
        for p in (shared_data / "tdrive").glob("*.txt")
    )
    assert c["rows_in"] + c["lines_skipped"] == lines  # every line: a row or a header
    assert c["lines_skipped"] == len(list((shared_data / "tdrive").glob("*.txt")))
    # The README: about 73% of the points lie inside the 4th ring box; garbage exists.
    assert 0.2 < c["rejected"]["outside_bbox"] / c["rows_in"] < 0.35
    assert c["rejected"]["invalid_coordinate"] > 0
    assert m["stages"]["ttm"]["days"] == 1 and m["stages"]["ttm"]["slots"] == 3
    assert min(m["stages"]["ttm"]["coverage_by_slot"]) > 0.3


def test_porto_trips(shared_data: Path, tmp_path: Path) -> None:
    path = shared_data / "porto" / "train_800.csv"
    cfg = IngestConfig(tz="Europe/Lisbon", hours=(0, 24), weekdays_only=False)
    m = run_ingest(IngestRequest("porto", path, tmp_path, bbox="porto", cfg=cfg))
    c = _check_accounting(tmp_path, m)
    with open(path, newline="") as fh:
        n_fixes = sum(max(len(json.loads(r["POLYLINE"])), 1) for r in csv.DictReader(fh))
    assert c["rows_in"] == n_fixes  # one row per fix (an empty POLYLINE counts as one row)
    trips = pq.read_table(tmp_path / "trips.parquet")
    keys = set(trips["source_trip"].to_pylist())
    assert len(keys) > 600 and all("\t" not in k for k in keys)  # TRIP_ID, tab trimmed


def test_geolife_sample(shared_data: Path, tmp_path: Path) -> None:
    cfg = IngestConfig(tz="Asia/Shanghai", hours=(0, 24), weekdays_only=False)
    m = run_ingest(
        IngestRequest(
            "geolife", shared_data / "geolife", tmp_path, bbox="beijing-5th-ring", cfg=cfg
        )
    )
    c = _check_accounting(tmp_path, m)
    files = list((shared_data / "geolife").rglob("*.plt"))
    assert c["lines_skipped"] >= 6 * len(files)
    vehicles = set(pq.read_table(tmp_path / "points.parquet")["vehicle_id"].to_pylist())
    assert vehicles <= {"000", "010"} and vehicles


@pytest.mark.slow
def test_tdrive_vins_against_dijkstra_by_taxi(shared_data: Path, tmp_path: Path) -> None:
    """The T-Drive sample, one slot, taxis split by id: VINs imitate better than Dijkstra."""
    from typer.testing import CliRunner

    from cabbie.cli import app
    from cabbie.vin.train import train

    cfg = IngestConfig(
        tz="Asia/Shanghai", slot_s=3600, hours=(16, 17), weekdays_only=False, gap_s=600
    )
    run_ingest(IngestRequest("tdrive", shared_data / "tdrive", tmp_path, cfg=cfg))
    train(tmp_path, "simple", split="vehicles", preset="fast", epochs=2, score_routes=False)
    res = CliRunner().invoke(app, ["evaluate", "--run", str(tmp_path)])
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "report" / "results.json").read_text())["methods"]
    assert r["simple-vin"]["all"]["top1"]["mean"] > r["dijkstra"]["all"]["top1"]["mean"] + 0.05
    assert r["simple-vin"]["all"]["success"]["mean"] > 0.95


# ------------------------------------------------------------------ San Francisco (Cabspotting)

CABS = "cabspotting-sf/cabspottingdata"


def _some_cabs(shared_data: Path, dest: Path, start: int, n: int) -> Path:
    """Link ``n`` of the shared cab files (sorted by name, from ``start``) into ``dest``."""
    files = sorted((shared_data / CABS).glob("new_*.txt.gz"))[start : start + n]
    dest.mkdir(parents=True)
    for f in files:
        (dest / f.name).symlink_to(f)
    return dest


def _gz_lines(folder: Path) -> int:
    return sum(sum(1 for ln in gzip.open(p, "rt") if ln.strip()) for p in folder.glob("*.txt.gz"))


def test_cabspotting_cabs_accounting_and_coverage(shared_data: Path, tmp_path: Path) -> None:
    cabs = _some_cabs(shared_data, tmp_path / "cabs", 0, 12)
    cfg = IngestConfig(tz="America/Los_Angeles", holidays=("2008-05-26",))
    m = run_ingest(IngestRequest("cabspotting", cabs, tmp_path / "run", bbox="sf", cfg=cfg))
    c = _check_accounting(tmp_path / "run", m)
    assert c["rows_in"] == _gz_lines(cabs) and c["lines_skipped"] == 0
    # README: ~45% of fixes occupied, SF plus SFO and the Peninsula; weekends and the holiday
    # and the hours outside 08-20 are rejected with their own reasons.
    rej = c["rejected"]
    assert 0.03 < rej["outside_bbox"] / c["rows_in"] < 0.3
    assert rej["holiday"] > 0 and rej["not_weekday"] > 0 and rej["outside_hours"] > 0
    ttm = m["stages"]["ttm"]
    assert ttm["days"] == 15 and ttm["slots"] == 36
    reasons = set(pq.read_table(tmp_path / "run" / "rejects.parquet")["reason"].to_pylist())
    assert reasons <= {"outside_bbox", "not_weekday", "holiday", "outside_hours", "speed_jump"}


@pytest.mark.slow
def test_cabspotting_slice_end_to_end_with_held_out_cabs(shared_data: Path, tmp_path: Path) -> None:
    train_cabs = _some_cabs(shared_data, tmp_path / "cabs", 0, 20)
    held_out = _some_cabs(shared_data, tmp_path / "held-out", 20, 6)
    run = tmp_path / "sf"

    def cli(*args: object) -> str:
        res = CliRunner().invoke(app, [str(a) for a in args])
        assert res.exit_code == 0, res.output
        return str(res.output)

    cli(
        "ingest",
        train_cabs,
        "--format",
        "cabspotting",
        "--out",
        run,
        "--bbox",
        "sf",
        "--holidays",
        "2008-05-26",
    )
    cli("forecast", "--run", run, "--model", "ha")
    cli(
        "train",
        "--run",
        run,
        "--model",
        "simple",
        "--forecast",
        "ha",
        "--preset",
        "fast",
        "--epochs",
        "1",
    )
    cli("evaluate", "--run", run, "--max-cases", 300)
    out = cli("evaluate", "--run", run, "--test-input", held_out, "--max-cases", 300)
    own = json.loads((run / "report" / "results.json").read_text())
    ext = json.loads((run / "external" / "held-out" / "report" / "results.json").read_text())
    assert "external" in out and own["truth"] is False
    assert ext["cases"] == 300 and ext["external"]["on_test_days"] >= ext["cases"]
    for r in (own, ext):
        m = r["methods"]
        # 20 cabs leave sparse maps: a move never seen in them is blocked, so even the oracle
        # misses some cases (93-94% here, 100% on all 381 cabs). One epoch already imitates the
        # drivers better than Dijkstra read as a policy.
        assert m["td-oracle"]["all"]["success"]["mean"] > 0.85
        assert m["driver"]["all"]["success"]["mean"] > 0.85
        vin, dij = m["simple-vin"]["all"]["top1"]["mean"], m["dijkstra"]["all"]["top1"]["mean"]
        assert 0.3 < dij < vin < 0.9


@pytest.mark.slow
def test_the_cabspotting_ingest_bench_runs(shared_data: Path, tmp_path: Path) -> None:
    cabs = _some_cabs(shared_data, tmp_path / "cabs", 0, 3)
    bench = Path(__file__).resolve().parents[1] / "bench" / "ingest.py"
    res = subprocess.run(
        [
            sys.executable,
            str(bench),
            "--cabspotting",
            str(cabs),
            "--repeat",
            "1",
            "--dir",
            str(tmp_path / "work"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert "ratio ingest / baseline" in res.stdout and "decompress + parse" in res.stdout
