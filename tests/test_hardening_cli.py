"""Careless settings get one clear line naming the option (exit 2), never a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.simulate.city import CityConfig
from cabbie.specs import VINSpec


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["simulate", "city", "--grid", "3x3"], "--grid 3x3"),
        (["simulate", "city", "--naive-share", "2"], "--naive-share 2"),
        (["simulate", "city", "--days", "0"], "--days 0"),
        (["evaluate", "--run", "RUN", "--max-cases", "-5"], "--max-cases"),
        (["train", "--run", "RUN", "--epochs", "-2"], "--epochs"),
    ],
)
def test_a_bad_option_is_one_line_naming_it(tmp_path: Path, args: list[str], names: str) -> None:
    args = [str(tmp_path / "run") if a == "RUN" else a for a in args]
    if args[:2] == ["simulate", "city"]:
        args += ["--out", str(tmp_path / "city")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert names in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "city").exists()  # refused before anything was written


def test_the_settings_are_checked_where_they_are_made() -> None:
    with pytest.raises(CabbieError, match="--grid 5x4"):
        CityConfig(grid_size=(5, 4))
    with pytest.raises(CabbieError, match="--epochs -1"):
        VINSpec(kind="simple", epochs=-1)


def test_a_tiny_city_of_two_days_still_gets_its_scenario_report(tmp_path: Path) -> None:
    args = ["simulate", "city", "--out", str(tmp_path), "--grid", "6x6", "--days", "2"]
    res = CliRunner().invoke(app, [*args, "--trips-per-day", "60"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "report" / "scenario.md").exists()
