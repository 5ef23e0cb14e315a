"""Issue 11 items 6 and 10: no mixed run after an interrupted re-ingest; damaged artifacts give
one line naming the file (exit 2), never a traceback."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.forecast.job import ForecastStage, run_forecast
from cabbie.forecast.settings import ForecastSettings, ForecastSpec
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.maps import TrafficMaps
from cabbie.maxent.train import train_maxent
from cabbie.run import RunError
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import train
from fuzz.damage import COMMANDS, OPTIONAL, args_for, damaged_copy, outcome

TABLES = ("points", "rejects", "trips", "moves", "demos")
SLOT_60, SLOT_20 = 3600, 1200


class Killed(BaseException):
    """Stands for a SIGKILL: nothing in cabbie catches it, so no later write happens."""


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("city")
    cfg = CityConfig(days=3, trips_per_day=40, grid_size=(6, 6))
    simulate_city(cfg, out, report=False)
    return out


def _request(city: Path, out: Path, slot_s: int) -> IngestRequest:
    grid = CityConfig(grid_size=(6, 6))  # the city's own bbox
    return IngestRequest(
        "parquet",
        city / "input" / "fixes.parquet",
        out,
        bbox=grid.bbox,
        size="6x6",
        cfg=IngestConfig(tz="Asia/Shanghai", slot_s=slot_s),
    )


def _content(run: Path) -> dict[str, Any]:
    """Return every ingest artifact's content (what a later stage reads), timings left out."""
    got: dict[str, Any] = {t: pq.read_table(run / f"{t}.parquet").to_pylist() for t in TABLES}
    with np.load(run / "ttm.npz") as z:
        # NaN (no data) as a string, so that == compares the maps entry by entry
        got["ttm"] = {
            k: np.where(np.isnan(z[k]), "nan", z[k].astype(str)).tolist()
            if z[k].dtype.kind == "f"
            else z[k].tolist()
            for k in z.files
            if k != "fingerprint"
        }
    return got


@pytest.fixture(scope="module")
def clean_runs(city: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    """An uninterrupted ingest with each slot length."""
    runs = {}
    for slot_s in (SLOT_60, SLOT_20):
        out = tmp_path_factory.mktemp(f"slot{slot_s}")
        run_ingest(_request(city, out, slot_s))
        runs[slot_s] = out
    return runs


def _renames_of_one_ingest(city: Path, out: Path, monkeypatch: pytest.MonkeyPatch) -> int:
    """Return how many files one full ingest renames into place (its artifact writes)."""
    real, n = os.replace, [0]

    def counting(src: Any, dst: Any) -> None:
        real(src, dst)
        n[0] += 1

    with monkeypatch.context() as m:
        m.setattr(os, "replace", counting)
        run_ingest(_request(city, out, SLOT_20))
    return n[0]


def _kill_after(k: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the process 'die' right after its k-th rename (k = 0: before the first)."""
    real, n = os.replace, [0]

    def dying(src: Any, dst: Any) -> None:
        if n[0] == k:
            raise Killed
        real(src, dst)
        n[0] += 1

    monkeypatch.setattr(os, "replace", dying)


def test_an_interrupted_reingest_with_new_settings_never_leaves_a_run_the_old_command_trusts(
    city: Path,
    clean_runs: dict[int, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """--slot 60min, then --slot 20min killed after each of its artifact writes in turn, then
    --slot 60min again: the run equals an uninterrupted 60min ingest at every kill point (on
    71cf04a, 7 of its 8 kill points left a mixed run: tests/fuzz/survey.py)."""
    n = _renames_of_one_ingest(city, tmp_path / "count", monkeypatch)
    assert n >= 8  # 4 clean tables, 2 reject parts merged, ttm, demos, manifest
    want = _content(clean_runs[SLOT_60])
    for k in range(n):
        out = tmp_path / f"kill{k}"
        shutil.copytree(clean_runs[SLOT_60], out)
        with monkeypatch.context() as m:
            _kill_after(k, m)
            with pytest.raises(Killed):
                run_ingest(_request(city, out, SLOT_20))
        run_ingest(_request(city, out, SLOT_60))
        got = _content(out)
        assert got["ttm"]["slot_s"] == SLOT_60, f"kill after write {k}: ttm.npz kept 20min slots"
        assert got == want, f"kill after write {k}: the re-run differs from an uninterrupted one"


def test_the_interrupted_settings_resume_to_their_own_uninterrupted_run(
    city: Path,
    clean_runs: dict[int, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The other way round: killed while re-ingesting with 20min, resumed with 20min."""
    n = _renames_of_one_ingest(city, tmp_path / "count", monkeypatch)
    want = _content(clean_runs[SLOT_20])
    for k in range(1, n):
        out = tmp_path / f"kill{k}"
        shutil.copytree(clean_runs[SLOT_60], out)
        with monkeypatch.context() as m:
            _kill_after(k, m)
            with pytest.raises(Killed):
                run_ingest(_request(city, out, SLOT_20))
        run_ingest(_request(city, out, SLOT_20))
        assert _content(out) == want, f"kill after write {k}"


# --- item 10: damaged artifacts ------------------------------------------------------------------

#: Each (command, artifact, damage) case: an artifact the command reads, damaged three ways.
DAMAGE_CASES = [
    (command, artifact, damage)
    for command, (_, artifacts) in COMMANDS.items()
    for artifact in artifacts
    for damage in ("missing", "truncated", "foreign")
    if not (damage == "missing" and artifact in OPTIONAL)
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny run holding every artifact a command reads (untrained models: only files count)."""
    run = tmp_path_factory.mktemp("trained") / "run"
    simulate_city(CityConfig(days=11, trips_per_day=60, grid_size=(6, 6)), run, report=False)
    run_forecast(run, "ha")
    train(run, "double", forecast="ha", epochs=0, score_routes=False)
    train_maxent(run, epochs=1)
    return run


@pytest.mark.slow
@pytest.mark.parametrize(("command", "artifact", "damage"), DAMAGE_CASES)
def test_a_damaged_artifact_is_one_line_naming_it(
    trained: Path, tmp_path: Path, command: str, artifact: str, damage: str
) -> None:
    """A truncated ttm.npz or forecast.npz, a run without demos.parquet, a Parquet file of
    other columns...: exit 2 and one line naming the file (on 71cf04a, 28 of 81 such cases
    were a traceback and 21 more an unclear refusal: tests/fuzz/survey.py)."""
    run = damaged_copy(trained, tmp_path / "run", artifact, damage)
    assert run is not None, f"the fixture run lacks {artifact}"
    res = CliRunner().invoke(app, args_for(COMMANDS[command][0], run))
    assert outcome(res.exit_code, res.output, res.exception, artifact) == "clear", res.output


# --- forecast checkpoints: only this forecast's are resumed -------------------------------------


@pytest.mark.slow
def test_a_forecast_never_resumes_checkpoints_of_other_inputs(tmp_path: Path) -> None:
    """After a re-ingest that changes the maps, `forecast --resume` refuses the checkpoints the
    old maps left (on 71cf04a it continued from them silently); the pipeline starts over."""
    run = tmp_path / "run"
    simulate_city(CityConfig(days=11, trips_per_day=60, grid_size=(6, 6)), run, report=False)
    settings: dict[str, Any] = {"preset": "fast", "folds": 2, "epochs": 1}

    class CutShortError(Exception):
        pass

    def stop(*_: object) -> None:  # after the first epoch's checkpoint: a forecast cut short
        raise CutShortError

    with pytest.raises(CutShortError):
        run_forecast(run, "lstm", progress=stop, **settings)
    assert list((run / "forecast" / "lstm").glob("checkpoint*.pt"))
    assert ForecastStage.of(run, ForecastSpec("lstm", ForecastSettings(**settings))).resumable()
    maps = TrafficMaps.load(run / "ttm.npz")
    maps.ttm *= 2  # the same shape, other times: what another ingest would leave
    maps.save(run / "ttm.npz")
    assert not ForecastStage.of(run, ForecastSpec("lstm", ForecastSettings(**settings))).resumable()
    with pytest.raises(RunError, match="other settings or inputs"):
        run_forecast(run, "lstm", resume=True, **settings)
