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
        ([*ingest, "--format", "csv", str(tmp_path), "--hours", "9-7"], "--hours '9-7'"),
        ([*ingest, "--format", "csv", str(tmp_path), "--bbox", "atlantis"], "atlantis"),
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
