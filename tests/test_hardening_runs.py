"""Issue 29: no command overwrites another command's run; split.json must fit the maps; the
options and inputs that went wrong (a file as --out, a huge grid, Ctrl-C at start-up,
Cabspotting times that are not integer seconds, an empty .gz) are one line."""

from __future__ import annotations

import importlib.abc
import json
import shutil
import sys
from pathlib import Path

import pytest

from cabbie import entry
from cabbie.errors import CabbieError
from cabbie.grid import GridError, parse_size
from cabbie.run import Run, RunError, claim_run, read_split, run_kind
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from fuzz.cases29 import cab_time, empty_gz, out_is_file, over_run, refused_leaves_nothing

CITY = CityConfig(days=11, trips_per_day=40, grid_size=(6, 6))


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "city"
    simulate_city(CITY, run, report=False)
    return run


def test_a_simulated_city_records_its_kind_and_settings(city: Path) -> None:
    kind, fp = run_kind(city)
    assert kind == "city" and fp
    simulate_city(CITY, city, report=False)  # the same settings again: allowed, same run
    assert run_kind(city) == (kind, fp)


def test_a_city_of_other_settings_is_refused_and_changes_nothing(
    city: Path, tmp_path: Path
) -> None:
    v = over_run(city, tmp_path, ["simulate", "city", "--days", "12", "--trips-per-day", "40",
                                  "--grid", "6x6", "--no-report"])  # fmt: skip
    assert v.outcome == "clear" and not v.lost, v.why
    assert "made with other settings" in v.why and "--force" in v.why


def test_force_replaces_the_run_whole(city: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(city, run)
    (run / "vin").mkdir()
    (run / "vin" / "old-model").write_text("stale")
    other = CityConfig(days=11, trips_per_day=30, grid_size=(6, 6))
    simulate_city(other, run, report=False, force=True)
    assert not (run / "vin").exists()  # nothing of the old run is left to mix with
    assert run_kind(run)[1] != run_kind(city)[1]


def test_ingest_over_a_simulated_run_is_refused(city: Path, tmp_path: Path) -> None:
    fixes = str(city / "input" / "fixes.parquet")
    args = ["ingest", fixes, "--format", "parquet", "--tz", "Asia/Shanghai", "--grid", "5x5"]
    v = over_run(city, tmp_path, args)
    assert v.outcome == "clear" and not v.lost and "cabbie simulate city" in v.why, v.why


@pytest.mark.parametrize("command", [["simulate", "city", "--days", "2"], ["ingest", "x"]])
def test_out_pointing_at_a_file_is_one_line(tmp_path: Path, command: list[str]) -> None:
    v = out_is_file(tmp_path, command)
    assert v.outcome == "clear" and not v.lost, v.why


def test_claim_refuses_a_folder_cabbie_did_not_make(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="not a cabbie run"):
        claim_run(tmp_path, "city", "abc", force=True)
    claim_run(tmp_path, "ingest", None)  # ingest may write next to its input
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_split_of_other_days_is_one_line(tmp_path: Path) -> None:
    run = Run(tmp_path)
    run.split(11)
    assert read_split(run.split_path, 11).test == (8, 9, 10)
    with pytest.raises(RunError, match="a split of 11 days, but the run's maps have 10"):
        read_split(run.split_path, 10)
    with pytest.raises(RunError, match="made for other maps"):
        run.split(30)


def test_a_huge_grid_is_refused_at_the_option() -> None:
    assert parse_size("256x256") == (256, 256)
    with pytest.raises(GridError, match="--grid 100000x100000: 10,000,000,000 cells"):
        parse_size("100000x100000")


def test_ctrl_c_while_the_cli_loads_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    class Interrupting(importlib.abc.MetaPathFinder):
        def find_spec(self, name: str, *args: object) -> None:
            if name == "cabbie.cli":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "cabbie.cli", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupting(), *sys.meta_path])
    with pytest.raises(SystemExit) as exc:
        entry.main()
    assert exc.value.code == entry.INTERRUPTED
    assert capsys.readouterr().err == "interrupted\n"


@pytest.mark.parametrize("written", ["1.2e9", "0x10", "1_000", "1212451200.5", "+1212451200x"])
def test_a_cabspotting_time_that_is_not_integer_seconds_is_unparseable(
    tmp_path: Path, written: str
) -> None:
    v = cab_time(tmp_path, written)
    assert v.outcome == "ok", v.why


def test_an_empty_gz_is_refused_naming_it(tmp_path: Path) -> None:
    v = empty_gz(tmp_path)
    assert v.outcome == "clear" and "new_abc.txt.gz" in v.why and "empty" in v.why, v.why


def test_a_refused_ingest_leaves_no_folder_behind(tmp_path: Path) -> None:
    v = refused_leaves_nothing(tmp_path)
    assert v.outcome == "clear", v.why
    assert not (tmp_path / "run").exists()


def test_the_config_of_a_city_is_what_its_kind_records(city: Path) -> None:
    recorded = json.loads((city / ".cabbie-run.json").read_text())
    assert recorded["kind"] == "city"
    with pytest.raises(CabbieError):
        claim_run(city, "sumo", "other")
