from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.ingest import job as ingest_mod
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.tables import day_slot
from cabbie.maps import TrafficMaps
from cabbie.simulate.sample import write_sample


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sample") / "fixes.parquet"
    write_sample(path, 60_000, seed=3, vehicles_per_day=15)
    return path


@pytest.fixture(scope="module")
def run(sample: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run")
    req = IngestRequest("parquet", sample, out, cfg=IngestConfig(tz="Asia/Shanghai"))
    return out, run_ingest(req, batch_rows=7_000)  # small batches: vehicles straddle them


def test_every_row_is_accounted_for(run: tuple[Path, dict], sample: Path) -> None:
    out, m = run
    c = m["stages"]["clean"]
    assert c["rows_in"] == pq.read_metadata(sample).num_rows
    assert c["rows_in"] == c["rows_kept"] + c["rows_rejected"]
    assert pq.read_metadata(out / "points.parquet").num_rows == c["rows_kept"]
    rejects = pq.read_table(out / "rejects.parquet")
    assert len(rejects) == c["rows_rejected"]
    counts = {r["values"]: r["counts"] for r in pc.value_counts(rejects["reason"]).to_pylist()}
    assert counts == c["rejected"]
    # The generator plants (0,0) fixes, spikes and duplicates: each is found.
    assert {"invalid_coordinate", "speed_jump", "duplicate"} <= set(counts)
    assert not list(out.glob(".*.tmp"))


def test_moves_chain_cell_to_neighbour_and_stay_on_the_map(run: tuple[Path, dict]) -> None:
    out, _ = run
    mv = pq.read_table(out / "moves.parquet")
    trip = mv["trip_id"].to_numpy()
    row, col = mv["row"].to_numpy().astype(int), mv["col"].to_numpy().astype(int)
    d = mv["direction"].to_numpy().astype(int)
    step = mv["step"].to_numpy()
    same = trip[1:] == trip[:-1]
    assert (step[1:][same] == step[:-1][same] + 1).all()
    nr, nc = row + DIRECTION_OFFSETS[d, 0], col + DIRECTION_OFFSETS[d, 1]
    assert (nr[:-1][same] == row[1:][same]).all() and (nc[:-1][same] == col[1:][same]).all()
    assert ((nr >= 0) & (nr < 20) & (nc >= 0) & (nc < 20)).all()
    first = np.concatenate(([True], ~same))
    ts = mv["traverse_s"].to_numpy()
    assert np.isnan(ts[first]).all() and (ts[~first] >= 0).all()


def test_ttm_is_the_mean_of_its_moves_and_nan_without_data(run: tuple[Path, dict]) -> None:
    out, m = run
    maps = TrafficMaps.load(out / "ttm.npz")
    mv = pq.read_table(out / "moves.parquet")
    ok = ~np.isnan(mv["traverse_s"].to_numpy())
    assert maps.count.sum() == ok.sum()
    assert np.isnan(maps.ttm[maps.count == 0]).all()
    assert np.isfinite(maps.ttm[maps.count > 0]).all()
    # Recompute one busy entry directly from the moves.
    d, s, k, r, c = np.unravel_index(np.argmax(maps.count), maps.count.shape)
    day = (maps.day[d] - np.datetime64("1970-01-01", "D")).astype(int)
    sel = (
        ok
        & (mv["slot"].to_numpy() == s)
        & (mv["direction"].to_numpy() == k)
        & (mv["row"].to_numpy() == r)
        & (mv["col"].to_numpy() == c)
        & (mv["day"].cast("int32").to_numpy() == day)
    )
    assert sel.sum() == maps.count[d, s, k, r, c]
    assert maps.ttm[d, s, k, r, c] == pytest.approx(
        mv["traverse_s"].to_numpy()[sel].mean(), rel=1e-5
    )
    assert maps.ttm.shape[1:] == (36, 8, 20, 20) and maps.slot_start[0] == 8 * 3600
    assert all(np.datetime64(x, "D").astype(object).weekday() < 5 for x in maps.day)
    assert m["stages"]["ttm"]["coverage_by_slot"][0] == pytest.approx(
        maps.coverage_by_slot()[0], abs=1e-4
    )


def test_demos_and_trips_tables(run: tuple[Path, dict]) -> None:
    out, m = run
    demos = pq.read_table(out / "demos.parquet")
    trips = pq.read_table(out / "trips.parquet")
    assert len(demos) == m["stages"]["clean"]["moves"]
    assert demos.column_names == [
        "trip_id",
        "step",
        "day",
        "slot",
        "row",
        "col",
        "dest_row",
        "dest_col",
        "action",
    ]
    assert len(trips) == m["stages"]["clean"]["trips"]
    assert len(set(trips["trip_id"].to_pylist())) == len(trips)
    dur = trips["duration_s"].to_numpy()
    assert (dur > 0).all() and (trips["n_cells"].to_numpy() >= 3).all()
    # The destination is the cell of the trip's last move plus its direction.
    last = pq.read_table(out / "moves.parquet").to_pylist()
    end = {}
    for mv in last:
        end[mv["trip_id"]] = (
            mv["row"] + DIRECTION_OFFSETS[mv["direction"], 0],
            mv["col"] + DIRECTION_OFFSETS[mv["direction"], 1],
        )
    for t in trips.to_pylist()[:200]:
        assert end[t["trip_id"]] == (t["dest_row"], t["dest_col"])


def test_batch_size_does_not_change_the_result(
    sample: Path, run: tuple[Path, dict], tmp_path: Path
) -> None:
    out, m = run
    req = IngestRequest("parquet", sample, tmp_path, cfg=IngestConfig(tz="Asia/Shanghai"))
    m2 = run_ingest(req, batch_rows=1_000_000)
    a, b = m["stages"]["clean"], m2["stages"]["clean"]
    for key in ("rows_kept", "rejected", "trips", "moves", "fixes_in_trips"):
        assert a[key] == b[key]
    assert pq.read_table(out / "moves.parquet").equals(pq.read_table(tmp_path / "moves.parquet"))


def test_resume_skips_done_stages_and_force_redoes(
    sample: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    req = IngestRequest("parquet", sample, tmp_path, cfg=IngestConfig(tz="Asia/Shanghai"))
    calls = {"n": 0}
    real = ingest_mod.process_vehicles

    def failing(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # interrupted mid-stage
        return real(*args, **kwargs)

    monkeypatch.setattr(ingest_mod, "process_vehicles", failing)
    with pytest.raises(KeyboardInterrupt):
        run_ingest(req, batch_rows=7_000)
    # Nothing half-written looks complete.
    assert not (tmp_path / "points.parquet").exists() and not list(tmp_path.glob(".*.tmp"))
    assert not (tmp_path / "manifest.json").exists()
    monkeypatch.setattr(ingest_mod, "process_vehicles", real)
    first = run_ingest(req)
    mtime = (tmp_path / "moves.parquet").stat().st_mtime_ns
    calls["n"] = 0
    monkeypatch.setattr(ingest_mod, "process_vehicles", failing)  # would fail if it ran again
    again = run_ingest(req)
    assert (tmp_path / "moves.parquet").stat().st_mtime_ns == mtime
    assert again["stages"] == first["stages"]
    monkeypatch.setattr(ingest_mod, "process_vehicles", real)
    changed = IngestRequest(
        "parquet", sample, tmp_path, cfg=IngestConfig(tz="Asia/Shanghai", ttm_stat="median")
    )
    m3 = run_ingest(changed)
    assert m3["config"]["ttm_stat"] == "median" and m3["fingerprint"] != first["fingerprint"]
    forced = run_ingest(changed, force=True)
    assert forced["stages"]["clean"]["rows_in"] == first["stages"]["clean"]["rows_in"]


def test_progress_reports_rows(sample: Path, tmp_path: Path) -> None:
    calls: list[tuple[str, int, int]] = []
    req = IngestRequest("parquet", sample, tmp_path, cfg=IngestConfig(tz="Asia/Shanghai"))
    m = run_ingest(req, batch_rows=20_000, progress=lambda *a: calls.append(a))
    total = m["stages"]["clean"]["rows_in"]
    assert len(calls) > 1 and {c[0] for c in calls} == {"rows"}
    assert all(c[2] == total for c in calls) and calls[-1][1] == total
    assert [c[1] for c in calls] == sorted(c[1] for c in calls)


def test_day_and_slot_are_local_and_clipped_to_the_hours() -> None:
    cfg = IngestConfig(tz="Europe/Lisbon", hours=(8.0, 20.0), slot_s=1200)
    # 2026-03-30 is after the DST change (UTC+1): 07:10 UTC is 08:10 local, slot 0.
    t0 = float(np.datetime64("2026-03-30T07:10:00", "s").astype(np.int64))
    t = np.array([t0, t0 - 3600, t0 + 20 * 60, t0 + 12 * 3600, t0 + 16.9 * 3600])
    day, slot = day_slot(t, cfg)
    # 07:10 (before the hours) and 20:10 (after them) are clipped to the first and last slot.
    assert slot.to_pylist() == [0, 0, 1, 35, 0]
    assert day.type == "date32[day]" and str(day[0]) == "2026-03-30"
    assert str(day[4]) == "2026-03-31"  # 01:04 local the next day: its first slot


def test_data_bbox(sample: Path, tmp_path: Path) -> None:
    m = run_ingest(
        IngestRequest(
            "parquet",
            sample,
            tmp_path,
            bbox="data",
            size="8x10",
            cfg=IngestConfig(tz="Asia/Shanghai"),
        )
    )
    g = Grid.from_dict(m["grid"])
    assert (g.rows, g.cols) == (8, 10)
    assert 116.26 < g.min_lon < 116.3 and 116.46 < g.max_lon < 116.5
    assert json.loads((tmp_path / "manifest.json").read_text())["grid"] == m["grid"]


_GOOD = st.builds(
    lambda v, s, lon, lat: (
        f"{v},2008-02-0{4 + s // 7200} {8 + (s % 7200) // 3600:02d}:"
        f"{(s % 3600) // 60:02d}:{s % 60:02d},{lon:.5f},{lat:.5f}"
    ),
    st.integers(1, 3),
    st.integers(0, 14399),
    st.floats(116.2, 116.6),
    st.floats(39.8, 40.0),
)
_BAD = st.one_of(
    st.text(
        st.characters(blacklist_categories=("Cs",), blacklist_characters="\n\r\x00"), max_size=40
    ),
    st.just("1,2008-02-04 09:00:00,0,0"),
    st.just("1,2008-02-04 09:00:00,116.4"),
    st.just("1,2008-13-45 99:00:00,116.4,39.9"),
    st.just(",,,"),
    st.just("1,2008-02-04 09:00:00,nan,39.9"),
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.one_of(_GOOD, _GOOD, _BAD), min_size=1, max_size=150), st.booleans())
def test_fuzzed_tdrive_input_never_loses_a_row(
    tmp_path: Path, lines: list[str], header: bool
) -> None:
    d = Path(tempfile.mkdtemp(dir=tmp_path))
    text = ("id,time,long,lat\n" if header else "") + "\n".join(lines) + "\n"
    (d / "1.txt").write_text(text, encoding="utf-8")
    n_lines = len(text.split("\n")) - 1  # the text ends with a newline
    non_blank = sum(1 for ln in lines if ln.strip())
    m = run_ingest(IngestRequest("tdrive", d, d / "run", cfg=IngestConfig(tz="Asia/Shanghai")))
    c = m["stages"]["clean"]
    # Every line is a row or a skipped header/blank line; only a first line can be a header.
    assert c["rows_in"] + c["lines_skipped"] == n_lines
    assert c["rows_in"] >= non_blank - 1
    assert c["rows_in"] == c["rows_kept"] + c["rows_rejected"]
    assert pq.read_metadata(d / "run" / "rejects.parquet").num_rows == c["rows_rejected"]
