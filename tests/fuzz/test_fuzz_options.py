"""Property: any value of any CLI option gives exit 0 or a clear exit 2, never a traceback."""

from __future__ import annotations

import importlib.util
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given
from typer.testing import CliRunner

import cabbie.vin.train
from cabbie.cli import app
from cabbie.forecast.job import run_forecast
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from fuzz.check import judge
from fuzz.formats import FUZZ
from fuzz.options import OPTIONS, command_line

TDRIVE = "".join(
    f"7,2008-06-03 0{h}:{m:02d}:00,116.{300 + m},39.9{m % 10}\n"
    for h in (8, 9)
    for m in range(0, 60, 5)
)


class ReachedTrainingError(Exception):
    """Training was reached: every option was accepted (the training itself is tested elsewhere)."""


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("options") / "run"
    simulate_city(CityConfig(days=11, trips_per_day=60, grid_size=(6, 6)), run, report=False)
    run_forecast(run, "ha")
    return run


@pytest.fixture
def no_training(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    def reached(*_: object, **__: object) -> None:
        raise ReachedTrainingError

    monkeypatch.setattr(cabbie.vin.train, "load_vin_data", reached)
    if importlib.util.find_spec("libsumo") is not None:  # the sumo extra
        sumo = importlib.import_module("cabbie.simulate.sumo.scenario")
        monkeypatch.setattr(sumo, "simulate_sumo", reached)
    yield


@pytest.mark.parametrize("command", sorted(OPTIONS))
def test_any_option_value_is_accepted_or_refused_in_one_line(
    command: str, city: Path, no_training: None
) -> None:
    @FUZZ
    @given(command_line(command))
    def check(drawn: tuple[list[str], str, str]) -> None:
        args, option, value = drawn
        with tempfile.TemporaryDirectory(prefix="cabbie-fuzz-") as tmp:
            (Path(tmp) / "taxi.txt").write_text(TDRIVE)
            paths = {"RUN": str(city), "INPUT": f"{tmp}/taxi.txt", "OUT": f"{tmp}/out"}
            res = CliRunner().invoke(app, [_path(a, paths) for a in args])
        if isinstance(res.exception, ReachedTrainingError):
            return
        v = judge(res)
        assert v.outcome in {"ok", "clear"}, f"{option} {value!r}: {v.outcome}: {v.why}"

    check()


def _path(arg: str, paths: dict[str, str]) -> str:
    """Return ``arg`` with a leading RUN, INPUT or OUT replaced by its path."""
    head, sep, tail = arg.partition("/")
    return paths[head] + sep + tail if head in paths else arg
