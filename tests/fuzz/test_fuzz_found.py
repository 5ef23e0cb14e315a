"""What the fuzz suite found, pinned as plain examples (each failed before its fix)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from fuzz.check import ingest, judge
from fuzz.formats import Written


def test_a_batch_with_no_trip_at_all_is_ingested(tmp_path: Path) -> None:
    """One unoccupied Cabspotting fix: no trip in the batch (it was an IndexError)."""
    w = Written("cabspotting", {"new_abboip.txt": b"39.875 116.375 0 1212451200\n"}, 1)
    v = ingest(app, w, tmp_path)
    assert (v.outcome, v.rows_lost) == ("ok", 0), v.why


@pytest.mark.parametrize(
    "args",
    [
        ["maxent", "--run", "RUN", "--seed", "-1"],
        ["train", "--run", "RUN", "--seed", "-1"],
        ["simulate", "city", "--out", "RUN", "--seed", "-1"],
        ["simulate", "sample", "--out", "RUN/s.parquet", "--seed", "-1"],
        ["simulate", "sample", "--out", "RUN/s.parquet", "--fixes", "0"],
    ],
)
def test_a_seed_no_generator_takes_is_one_line(tmp_path: Path, args: list[str]) -> None:
    """A negative seed was a ValueError from numpy's generator, after work had started."""
    res = CliRunner().invoke(app, [a.replace("RUN", str(tmp_path / "run")) for a in args])
    v = judge(res)
    assert v.outcome == "clear" and ("--seed" in v.why or "--fixes" in v.why), v.why


def test_a_city_without_naive_drivers_prints_its_scenario(tmp_path: Path) -> None:
    """--naive-share 0: no naive driver to compare (the summary was a TypeError on None)."""
    args = ["simulate", "city", "--out", str(tmp_path), "--days", "2", "--trips-per-day", "5"]
    v = judge(CliRunner().invoke(app, [*args, "--naive-share", "0"]))
    assert v.outcome == "ok", v.why
