from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError

runner = CliRunner()


def test_ingest_and_info_print_the_summary(tmp_path: Path) -> None:
    raw = tmp_path / "fixes.parquet"
    res = runner.invoke(app, ["simulate", "sample", "--out", str(raw), "--fixes", "20000"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "run"
    res = runner.invoke(
        app,
        [
            "ingest",
            "--format",
            "parquet",
            str(raw),
            "--out",
            str(out),
            "--tz",
            "Asia/Shanghai",
            "--slot",
            "30min",
            "--hours",
            "8-12",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "rows in" in res.output and "20,000" in res.output
    assert "trips kept" in res.output and "08:30" in res.output
    res = runner.invoke(app, ["info", str(out)])
    assert res.exit_code == 0 and "rejected: invalid_coordinate" in res.output


def test_user_errors_are_one_line_not_a_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    ingest = ["ingest", "--out", str(tmp_path / "r")]
    cases = [
        ([*ingest, "--format", "tdrive", str(tmp_path / "nope")], "nope: no such file"),
        ([*ingest, "--format", "csv", str(tmp_path), "--tz", "UTC", "--hours", "9-7"], "9-7"),
        ([*ingest, "--format", "csv", str(tmp_path), "--tz", "UTC", "--bbox", "mu"], "mu"),
        ([*ingest, "--format", "csv", str(bad)], "--format csv implies no city: give --tz"),
        ([*ingest, "--format", "csv", str(bad), "--tz", "Mars/Olympus"], "Mars/Olympus"),
        (["info", str(tmp_path)], "no manifest.json"),
    ]
    for args, message in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert message in res.output and "Traceback" not in res.output


def test_simulate_city_command(tmp_path: Path) -> None:
    out = tmp_path / "city"
    res = runner.invoke(
        app,
        [
            "simulate",
            "city",
            "--out",
            str(out),
            "--days",
            "5",
            "--trips-per-day",
            "200",
            "--grid",
            "12x12",
            "--seed",
            "3",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "simulated 1,000 trips" in res.output and "headroom" in res.output
    assert (out / "report" / "scenario.md").read_text().startswith("# Built-in city")
    res = runner.invoke(app, ["simulate", "city", "--out", str(out), "--days", "0"])
    assert res.exit_code == 2 and "--days 0" in res.output
    res = runner.invoke(app, ["simulate", "city", "--out", str(out), "--grid", "1x9"])
    assert res.exit_code == 2 and "1x9" in res.output


def test_only_user_errors_become_exit_2_a_bug_keeps_its_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The CLI catches CabbieError alone: a numpy or logic bug must not pass as a user error."""
    import cabbie.cli as cli

    def user_error(*_: object, **__: object) -> None:
        raise CabbieError("--thing 7: must be below 5")

    def bug(*_: object, **__: object) -> None:
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(cli, "read_manifest", user_error)
    res = runner.invoke(app, ["info", str(tmp_path)])
    assert res.exit_code == 2
    assert res.output.strip() == "error: --thing 7: must be below 5"
    monkeypatch.setattr(cli, "read_manifest", bug)
    res = runner.invoke(app, ["info", str(tmp_path)])
    assert res.exit_code == 1 and isinstance(res.exception, ValueError)
    assert "broadcast" in str(res.exception)


def _paris_csv(path: Path) -> int:
    """Write generated fixes over Paris (local time: Europe/Paris) as a CSV; return the rows."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    from cabbie.simulate.sample import sample_fixes

    paris = (2.25, 48.81, 2.42, 48.90)
    table = pa.concat_tables(sample_fixes(6000, bbox=paris, tz="Europe/Paris", seed=3))
    table = table.rename_columns(["car", "when", "x", "y", "busy"])
    pacsv.write_csv(table, path)
    return len(table)


def test_a_csv_of_another_city_takes_its_own_extent_and_asks_for_its_zone(
    tmp_path: Path,
) -> None:
    """csv implies no city: no Beijing box (which rejected every Paris row as outside_bbox),
    and no silent UTC (which shifted the --hours window by the city's offset)."""
    import json

    raw = tmp_path / "paris.csv"
    n = _paris_csv(raw)
    args = ["ingest", str(raw), "--format", "csv", "--out", str(tmp_path / "run")]
    args += ["--columns", "vehicle=car,time=when,lon=x,lat=y,occupied=busy", "--all-trips"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "--format csv implies no city: give --tz" in res.output
    assert not (tmp_path / "run" / "manifest.json").exists()

    res = runner.invoke(app, [*args, "--tz", "Europe/Paris"])
    assert res.exit_code == 0, res.output
    assert "the grid covers the data's own extent" in res.output
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    grid, clean = manifest["grid"], manifest["stages"]["clean"]
    assert 2.2 < grid["min_lon"] < grid["max_lon"] < 2.45, grid
    assert 48.8 < grid["min_lat"] < grid["max_lat"] < 48.91, grid
    assert manifest["config"]["tz"] == "Europe/Paris"
    assert clean["rows_in"] == n
    # The extent is the data's 0.1-99.9% box: a few edge fixes fall outside, never the city.
    assert clean["rejected"].get("outside_bbox", 0) < 0.01 * n
    assert clean["rows_kept"] > 0.9 * n


def test_the_city_formats_default_to_their_city(tmp_path: Path) -> None:
    from cabbie.ingest.job import IngestRequest
    from cabbie.ingest.readers import bbox_for, tz_for

    assert bbox_for("cabspotting") == "sf" and tz_for("cabspotting") == "America/Los_Angeles"
    assert bbox_for("porto") == "porto" and tz_for("porto") == "Europe/Lisbon"
    assert bbox_for("tdrive") == "beijing-4th-ring" and tz_for("tdrive") == "Asia/Shanghai"
    assert bbox_for("parquet") == "data" and bbox_for("parquet", "sf") == "sf"
    assert tz_for("csv", "UTC") == "UTC"
    with pytest.raises(CabbieError, match="--format parquet implies no city"):
        tz_for("parquet")
    assert IngestRequest("csv", tmp_path, tmp_path).bbox == "data"
    assert IngestRequest("porto", tmp_path, tmp_path).bbox == "porto"


def test_serve_on_a_missing_run_says_so(tmp_path: Path) -> None:
    res = runner.invoke(app, ["serve", "--run", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "nope: no such directory" in res.output and "make demo" in res.output
