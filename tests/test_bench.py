"""Every benchmark still runs: each script with ``--smoke`` (tiny sizes) exits 0 and prints its
ratio against the baseline it measured in the same run, so none can rot unnoticed."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
NUMBER = r"\d+(\.\d+)?"

#: The line each benchmark prints with its ratio against the same run's baseline.
RATIO_LINES = {
    "ingest.py": rf"^ratio whole process pandas / cabbie: {NUMBER}x   \(goal: >= 2x\)$",
    "forecast.py": rf"^paper / default seconds per epoch: {NUMBER}x$",
    "vin.py": rf"^training steps/s .*: grouped {NUMBER}, per-state {NUMBER} -> {NUMBER}x",
    "serve.py": rf"^ratio http / in-process p50 at concurrency \d+: {NUMBER}x$",
    "spark.py": rf"^overhead spark local\[2\] / duckdb: {NUMBER}x$",
    "match.py": rf"^ratio fastmm / mapTrace fixes per CPU second: {NUMBER}x$",
    "live.py": rf"^ratio live \(\d+ s batches\) / one batch: {NUMBER}x wall, {NUMBER}x CPU$",
    "live_roads.py": (
        rf"^ratio live roads \(\d+ s batches\) / grid live: {NUMBER}x wall, {NUMBER}x CPU$"
    ),
}
#: What bench/ holds beside the timed scripts: the HTTP client serve.py and live.py share, and
#: the road planners' validation scoring (settings are chosen with it; tests/test_road_routing.py
#: runs it on the road city).
NOT_TIMED = {"client.py", "road_val.py"}


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(RATIO_LINES))
def test_bench_smoke_runs_and_prints_its_ratio(script: str, tmp_path: Path) -> None:
    if script == "spark.py" and shutil.which("java") is None:
        pytest.skip("no Java (Spark needs Java 17+)")
    res = subprocess.run(
        [sys.executable, str(BENCH / script), "--smoke"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert res.returncode == 0, f"{script} --smoke failed:\n{res.stdout}\n{res.stderr}"
    assert re.search(RATIO_LINES[script], res.stdout, flags=re.MULTILINE), res.stdout


@pytest.mark.slow
def test_bench_spark_match_smoke_runs_and_prints_its_ratios(tmp_path: Path) -> None:
    if shutil.which("java") is None:
        pytest.skip("no Java (Spark needs Java 17+)")
    pytest.importorskip("libsumo", reason="the sumo extra is not installed")
    res = subprocess.run(
        [sys.executable, str(BENCH / "spark.py"), "--match", "--smoke"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert res.returncode == 0, f"spark.py --match --smoke failed:\n{res.stdout}\n{res.stderr}"
    for line in (
        rf"^scaling match local\[2\] / local\[1\] throughput: stage {NUMBER}x, matching {NUMBER}x$",
        rf"^overhead match spark local\[2\] / single machine: {NUMBER}x$",
    ):
        assert re.search(line, res.stdout, flags=re.MULTILINE), res.stdout


def test_every_bench_script_has_a_smoke_test() -> None:
    assert sorted(p.name for p in BENCH.glob("*.py")) == sorted({*RATIO_LINES, *NOT_TIMED})
