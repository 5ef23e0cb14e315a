"""The live service (issue 27): fixes in by the batch ingest's rules, routes for now.

The unit tests run on a tiny grid; the slow ones replay a day of the small trained city of
tests/test_serve.py (``build_served_run``, built once per session) into a copy of it.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from datetime import date, datetime
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from cabbie.cli import app as cli_app
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.live.fixes import FixBatch, from_arrow_ipc, from_json
from cabbie.live.knowledge import FADE_S, LiveView, day_known, live_current
from cabbie.live.replay import day_fixes, http_post, recorded_fixes, replay, take
from cabbie.live.state import CONTEXT, FIREWALL, LiveState
from cabbie.routing.routers import Queries
from cabbie.serve import live as serve_live
from cabbie.serve.app import create_app
from cabbie.serve.live import LiveService
from cabbie.serve.service import Service, load_service
from cabbie.timezone import utc_offsets
from test_serve import build_served_run

ROOT = Path(__file__).resolve().parents[1]

# --- the state on a tiny grid ----------------------------------------------------------------

GRID = Grid(116.0, 39.0, 116.1, 39.1, 10, 10)
CFG = IngestConfig(tz="UTC", hours=(0.0, 24.0), weekdays_only=False)
T0 = 1_773_300_000.0  # 2026-03-12 07:20 UTC


def _fixes(rows: list[tuple[str, float, float, float, bool]]) -> FixBatch:
    return from_json(
        [{"vehicle": v, "time": t, "lon": x, "lat": y, "occupied": o} for v, t, x, y, o in rows]
    )


def _drive(vehicle: str, t0: float, n: int, *, occupied: bool = True) -> list[Any]:
    """A vehicle driving east along a row at ~36 km/h, one fix every 20 s (200 m)."""
    return [(vehicle, t0 + 20 * i, 116.005 + 0.00234 * i, 39.055, occupied) for i in range(n)]


def test_every_fix_is_counted_once_by_its_reason() -> None:
    st = LiveState(GRID, CFG)
    bad = [
        ("a", T0, 0.0, 0.0, True),  # invalid_coordinate
        ("a", T0, 117.0, 39.05, True),  # outside_bbox
        ("", T0, 116.05, 39.05, True),  # unparseable (no vehicle)
        ("a", float("nan"), 116.05, 39.05, True),  # unparseable (no time)
        ("a", T0 + 86400 * 10, 116.05, 39.05, True),  # invalid_time: far ahead of receipt
    ]
    out = st.apply(_fixes(bad + _drive("a", T0, 30)), received_at=T0 + 600)
    assert out["rejected"] == {
        "invalid_coordinate": 1,
        "outside_bbox": 1,
        "unparseable": 2,
        "invalid_time": 1,
    }
    # The trip ends (the taxi drives on empty): every fix before a run of slow ones settles.
    empty = _drive("a", T0 + 600, CONTEXT + 2, occupied=False)
    st.apply(_fixes(empty), T0 + 1000)
    settled = st.frontier[st.vid_of["a"]]
    assert settled >= T0 + 600  # the whole trip and the first empty fixes
    resent = empty[-4]  # settled, one of the last CONTEXT held: a duplicate
    conflict = ("a", resent[1], 116.01, 39.01, True)  # the same time elsewhere
    older = ("a", T0 + 10, 116.01, 39.06, True)  # between settled fixes: out of order
    behind = ("b", T0 - 3 * 3600, 116.05, 39.05, True)  # far behind the stream: late
    out = st.apply(_fixes([resent, conflict, older, behind]), T0 + 1100)
    assert out["rejected"] == {"duplicate": 1, "time_conflict": 1, "out_of_order": 1, "late": 1}
    st.flush()
    s = st.summary()
    assert s["received"] == 5 + 30 + CONTEXT + 2 + 4 and s["pending"] == 0
    assert s["received"] == s["kept"] + s["rejected"]
    assert s["kept"] == 30 + CONTEXT + 2 and s["trips"] == 1 and s["moves"] > 0


def test_a_fix_reaches_the_maps_in_its_own_batch() -> None:
    """An open trip's moves are in the maps provisionally, and replaced, not added twice."""
    st = LiveState(GRID, CFG)
    drive = _drive("a", T0, 40)
    seen = []
    for i in range(0, 40, 4):
        st.apply(_fixes(drive[i : i + 4]), T0 + 20 * i + 60)
        seen.append(int(st.day_maps(np.datetime64("2026-03-12"))[1].sum()))
    assert seen[1] > 0  # before the trip has ended
    assert seen == sorted(seen)
    one = LiveState(GRID, CFG)
    one.apply(_fixes(drive), T0 + 900)
    a, b = st.day_maps(np.datetime64("2026-03-12")), one.day_maps(np.datetime64("2026-03-12"))
    assert np.array_equal(a[1], b[1]) and np.allclose(a[0], b[0], equal_nan=True)


def test_fixes_settle_behind_a_firewall_and_a_trip_counts_when_over() -> None:
    st = LiveState(GRID, CFG)
    st.apply(_fixes(_drive("a", T0, 10)), T0 + 300)
    s = st.summary()  # slow fixes: each one behind FIREWALL slow segments is final at once
    assert s["pending"] == 0 and s["kept"] == 10 and s["moves"] > 0 and s["trips"] == 0
    jump = ("a", T0 + 200, 116.09, 39.055, True)  # 7 km in 20 s: its fate waits on the next
    st.apply(_fixes([jump]), T0 + 320)
    assert st.summary()["pending"] == 1 and st.summary()["trips"] == 0
    empty = _drive("a", T0 + 220, FIREWALL + 2, occupied=False)  # back on the road, empty
    st.apply(_fixes(empty), T0 + 600)
    s = st.summary()
    assert s["trips"] == 1 and s["rejected_by_reason"] == {"speed_jump": 1}
    assert s["provisional_moves"] == 0 and s["pending"] == 0
    st.apply(_fixes([("a", T0 + 330, 116.09, 39.055, False)]), T0 + 620)  # a jump again
    st.apply(_fixes(_drive("b", T0 + 2000, 10)), T0 + 2300)  # "a" has been quiet > --gap
    assert st.summary()["pending"] == 0  # its last fix cleaned as a vehicle's last one
    assert st.summary()["rejected_by_reason"] == {"speed_jump": 2}


def _noisy_fleet(seed: int) -> list[Any]:
    """Taxis on the tiny grid with what the cleaning removes: single garbage fixes, bursts of
    2-3, jumps after which the taxi goes on elsewhere, empty stretches, short gaps."""
    rng = np.random.default_rng(seed)
    out: list[Any] = []
    for v in range(12):
        t, x, y, occ = T0 + rng.uniform(0, 300), 116.02 + 0.06 * rng.random(), 39.05, True
        heading, since = rng.uniform(0, 2 * np.pi), 9
        for _ in range(120):
            t += rng.uniform(15, 40)
            heading += rng.normal(0, 0.4)
            if not (116.005 < x < 116.095 and 39.005 < y < 39.095):  # turn back at the edge
                heading += np.pi
            x = float(np.clip(x + 0.0015 * rng.uniform(1, 2) * np.cos(heading), 116.001, 116.099))
            y = float(np.clip(y + 0.0012 * rng.uniform(1, 2) * np.sin(heading), 39.001, 39.099))
            occ = (not occ) if rng.random() < 0.02 else occ
            u, since = rng.random(), since + 1
            if u < 0.05:  # garbage: 1 to 3 fixes far away, then back on the road
                since = 0
                for _ in range(int(rng.integers(1, 4))):
                    gx, gy = 116.001 + 0.098 * rng.random(), 39.001 + 0.098 * rng.random()
                    out.append((f"v{v}", t, gx, gy, occ))
                    t += rng.uniform(3, 10)
            elif u < 0.07:  # a jump: the taxi really is elsewhere from now on
                since = 0
                x, y = 116.001 + 0.098 * rng.random(), 39.001 + 0.098 * rng.random()
            elif u < 0.08 and since > 3:  # not after garbage or a jump: a quiet taxi's last
                t += rng.uniform(300, 600)  # fixes are cleaned as its last (the quiet rule)
            out.append((f"v{v}", t, x, y, occ))
    return sorted(out, key=lambda f: f[1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_fixes_in_batches_clean_as_in_one(seed: int) -> None:
    """The firewall claim: cut into batches of every size, spikes, bursts and jumps included,
    the state settles to what one batch of them all gives (maps, kept, rejects, trips). (A
    taxi quiet for longer than --gap settles as at its end: no garbage or jump before a gap.)"""
    fleet = _noisy_fleet(seed)
    one = LiveState(GRID, CFG)
    one.apply(_fixes(fleet), T0 + 86400)
    one.flush()
    cut = LiveState(GRID, CFG)
    rng, i = np.random.default_rng(seed), 0
    while i < len(fleet):
        n = int(rng.integers(1, 60))
        cut.apply(_fixes(fleet[i : i + n]), T0 + 86400)
        i += n
    cut.flush()
    a, b = one.summary(), cut.summary()
    assert a["rejected_by_reason"].get("speed_jump", 0) > 10  # the cleaning had work to do
    for key in ("received", "kept", "rejected_by_reason", "pending", "trips", "moves"):
        assert a[key] == b[key], key
    (m1, c1), (m2, c2) = (
        one.day_maps(np.datetime64("2026-03-12")),
        cut.day_maps(np.datetime64("2026-03-12")),
    )
    assert c1.sum() > 50 and np.array_equal(c1, c2)
    assert np.allclose(m1, m2, rtol=1e-6, equal_nan=True)


def test_a_state_read_back_from_its_snapshot_goes_on_as_if_never_stopped() -> None:
    drive = _drive("a", T0, 40) + _drive("b", T0 + 100, 30, occupied=False)
    drive.sort(key=lambda f: f[1])
    whole, parted = LiveState(GRID, CFG), LiveState(GRID, CFG)
    for i in range(0, len(drive), 7):
        whole.apply(_fixes(drive[i : i + 7]), T0 + 2000)
        if i == 28:  # mid-trip: pending fixes, an open trip's carried visit
            assert parted.ov_on.any() and parted.summary()["provisional_moves"] >= 0
            arrays = {k: np.array(v) for k, v in parted.to_arrays().items()}
            parted = LiveState.from_arrays(GRID, CFG, arrays)
        parted.apply(_fixes(drive[i : i + 7]), T0 + 2000)
    whole.flush()
    parted.flush()
    assert parted.summary() == whole.summary()
    a, b = whole.day_maps(np.datetime64("2026-03-12")), parted.day_maps(np.datetime64("2026-03-12"))
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[0], b[0], equal_nan=True)


def test_live_values_blend_into_history_by_the_stated_rule() -> None:
    n_slots, shape = 8, (8, 2, 2)
    hist = np.full((n_slots, *shape), 100.0)
    slot_maps = np.full((n_slots, *shape), np.nan)
    slot_maps[1, 0, 0, 0] = 40.0  # seen in slot 1 only
    slot_maps[2, 1, 0, 0] = 70.0  # seen in slot 2 (now)
    recent = np.full(shape, np.nan)
    recent[2, 0, 0] = 55.0  # last 5 minutes
    start = np.arange(n_slots) * 1200.0
    now_s = 2 * 1200 + 600.0
    view = LiveView(now_s, slot_maps, ~np.isnan(slot_maps), recent, ~np.isnan(recent))
    out, now_slot = live_current(view, hist, start, 1200.0)
    assert now_slot == 2
    assert out[1, 0, 0, 0] == 40 and out[2, 0, 0, 0] == 40  # the previous slot's live value
    assert out[2, 1, 0, 0] == 70 and out[2, 2, 0, 0] == 55  # own slot; last 5 min first
    assert out[2, 3, 0, 0] == 100 and out[0, 0, 0, 0] == 100  # nothing seen: history
    w = 1 - (start[3] - now_s) / FADE_S
    assert out[3, 1, 0, 0] == pytest.approx(w * 70 + (1 - w) * 100)
    assert out[3, 3, 0, 0] == 100
    assert np.all(out[7] == 100)  # more than an hour ahead: history alone


# --- a replayed day of the served city ---------------------------------------------------------


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_served_run(tmp_path_factory.getbasetemp())


def _copy(city: Path, tmp: Path) -> Path:
    run = tmp / "run"
    shutil.copytree(city, run, ignore=shutil.ignore_patterns("live"))
    return run


def _poster(client: TestClient, token: str | None = None) -> Any:
    def post(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        h = {**headers, **({"Authorization": f"Bearer {token}"} if token else {})}
        r = client.post("/fixes", content=body, headers=h)
        return r.status_code, r.json()

    return post


def _replayed(run: Path, day_index: int = 7) -> tuple[Service, LiveService, TestClient, date]:
    svc = load_service(run, warm=False)
    live = LiveService(svc)
    client = TestClient(create_app(svc, live))
    day = svc.maps.day[day_index].astype(object)
    fixes, _ = recorded_fixes(svc.run)
    replay(day_fixes(fixes, day, svc.maps.tz), _poster(client), day=day, speed=0)
    return svc, live, client, day


@pytest.mark.slow
def test_a_replayed_day_gives_the_batch_ingests_maps_and_counts(city: Path, tmp_path: Path) -> None:
    svc, live, client, day = _replayed(_copy(city, tmp_path))
    d = svc.day_index[day]
    ttm, count = live.state.day_maps(np.datetime64(day))
    assert np.array_equal(count, svc.maps.count[d])  # every move, once
    # The same moves' mean: equal to float32 rounding (the ingest's interpolated times are
    # made over batches of other shapes, which moves the last bits of a float64).
    assert np.array_equal(np.isnan(ttm), np.isnan(svc.maps.ttm[d]))
    assert np.allclose(ttm, svc.maps.ttm[d], rtol=1e-6, equal_nan=True)
    report = client.get("/live").json()
    assert report["received"] == report["kept"] + report["rejected"] + report["pending"]
    assert report["coverage"]["day"] == str(day)
    live.state.flush()
    s = live.state.summary()
    tz = svc.maps.tz
    points = pq.read_table(svc.run.points, columns=["ts"]).column("ts").to_numpy()
    t = points.astype("datetime64[ms]").astype(np.int64) / 1e3
    local = np.floor((t + utc_offsets(t, tz)) / 86400).astype("datetime64[D]")
    assert s["kept"] == int((local == np.datetime64(day)).sum())
    rejects = duckdb.sql(
        f"SELECT reason::VARCHAR, count(*) FROM read_parquet('{svc.run.rejects}') "
        f"WHERE (ts AT TIME ZONE '{tz}')::DATE = DATE '{day}' GROUP BY ALL"
    ).fetchall()
    assert s["rejected_by_reason"] == dict(rejects)


@pytest.mark.slow
def test_a_route_now_is_the_offline_routers_route_on_the_same_maps(
    city: Path, tmp_path: Path
) -> None:
    svc, _, client, day = _replayed(_copy(city, tmp_path))
    o, dst = svc.grid.cell_center(1, 1), svc.grid.cell_center(8, 8)
    fair = [m for m in svc.methods.values() if not m.hindsight]
    body = {
        "origin": {"lon": float(o[0]), "lat": float(o[1])},
        "destination": {"lon": float(dst[0]), "lat": float(dst[1])},
        "method": fair[0].method,
        "compare": [m.method for m in fair[1:]],
    }
    answer = client.post("/route", json=body).json()
    info = answer["information"]
    assert info["day"] == "live" and info["clock"] == "fleet (newest fix)"
    assert info["forecast"]["models"] == ["ha"]
    # The offline routers, handed a Known made from the batch ingest's maps of that day by
    # the stated rule, plan the same routes.
    depart = datetime.fromisoformat(answer["depart"])
    now_s = depart.hour * 3600 + depart.minute * 60 + depart.second + depart.microsecond / 1e6
    d = svc.day_index[day]
    moves = duckdb.sql(
        f"SELECT direction, row, col, epoch(t_enter) + traverse_s AS exit_t, traverse_s "
        f"FROM read_parquet('{svc.run.moves}') WHERE day = DATE '{day}' "
        "AND traverse_s IS NOT NULL"
    ).fetchnumpy()
    now_t = depart.timestamp()
    sel = (moves["exit_t"] >= now_t - 300) & (moves["exit_t"] <= now_t)
    s, c = np.zeros((8, 10, 10)), np.zeros((8, 10, 10))
    at = (moves["direction"][sel], moves["row"][sel], moves["col"][sel])
    np.add.at(s, at, moves["traverse_s"][sel])
    np.add.at(c, at, 1)
    recent = np.where(c > 0, s / np.maximum(c, 1), np.nan)
    view = LiveView(now_s, svc.maps.ttm[d], svc.maps.count[d], recent, c)
    hist = client.app.state.now.history(day.weekday())[0]  # type: ignore[attr-defined]
    current, slot = live_current(view, hist, svc.maps.slot_start, float(svc.maps.slot_s))
    preds = client.app.state.now.forecasts(day, slot, svc.maps.ttm[d])  # type: ignore[attr-defined]
    assert set(preds) == {"ha"}
    known = day_known(svc.known, np.datetime64(day), current, {"ha": current})
    orig, dest = svc.grid.node(1, 1), svc.grid.node(8, 8)
    q = Queries(
        np.array([orig]), np.array([dest]), np.array([0]), np.array([slot]), np.array([now_s])
    )
    for feature in answer["features"]:
        router = svc.router(feature["properties"]["method"])
        if router.method == "simple-vin":
            continue  # reads the forecast too; checked through dijkstra and maxent
        path = router.plan(q, known)[0].tolist()
        cells = [list(svc.grid.cell(v)) for v in path]
        assert [m["cell"] for m in feature["properties"]["moves"]] == cells[:-1]


@pytest.mark.slow
def test_any_date_is_routed_on_history_and_hindsight_is_refused(city: Path, tmp_path: Path) -> None:
    svc = load_service(city, warm=False)
    client = TestClient(create_app(svc))
    o, dst = svc.grid.cell_center(1, 1), svc.grid.cell_center(8, 8)
    body = {
        "origin": {"lon": float(o[0]), "lat": float(o[1])},
        "destination": {"lon": float(dst[0]), "lat": float(dst[1])},
        "depart": "2027-01-05T09:00:00",
    }
    r = client.post("/route", json=body)
    assert r.status_code == 200, r.text
    info = r.json()["information"]
    assert info["day"] == "history" and info["history"] == {"weekday": "Tuesday", "run_days": 2}
    r = client.post("/route", json={**body, "method": "td-oracle"})
    assert r.status_code == 422 and "recorded truth" in r.json()["message"]
    pair = {k: body[k] for k in ("origin", "destination")}
    r = client.post("/routes", json={"pairs": [pair], "depart": body["depart"]})
    assert r.status_code == 200 and r.json()["count"] == 1, r.text
    assert r.json()["routes"][0]["reached"]
    r = client.post("/route", json={k: v for k, v in body.items() if k != "depart"})
    assert r.status_code in (200, 422)  # now: on the wall clock, maybe outside the hours
    if r.status_code == 200:
        assert r.json()["information"]["clock"] == "wall clock"
    else:
        assert "outside the run's hours" in r.json()["message"]


@pytest.mark.slow
def test_a_retried_batch_is_applied_once_and_writes_need_the_token(
    city: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = load_service(_copy(city, tmp_path), warm=False)
    live = LiveService(svc, token="s3cret")
    client = TestClient(create_app(svc, live))
    lon, lat = svc.grid.cell_center(4, 4)
    fixes = [{"vehicle": "v1", "time": "2026-03-12T02:00:00Z", "lon": lon, "lat": lat}]
    body = {"batch_id": "b-1", "fixes": fixes}
    assert client.post("/fixes", json=body).status_code == 401
    bad = {"Authorization": "Bearer nope"}
    assert client.post("/fixes", json=body, headers=bad).status_code == 401
    ok = {"Authorization": "Bearer s3cret"}
    first = client.post("/fixes", json=body, headers=ok).json()
    again = client.post("/fixes", json=body, headers=ok).json()
    assert not first["duplicate_batch"] and again["duplicate_batch"]
    assert again["totals"]["received"] == 1
    # restarted: the journal is applied again, the batch id still known
    live2 = LiveService(svc, token="s3cret")
    assert live2.state.summary() == live.state.summary()
    client2 = TestClient(create_app(svc, live2))
    assert client2.post("/fixes", json=body, headers=ok).json()["duplicate_batch"]
    # Answers are kept for the last MAX_ANSWERS batches: older ids are forgotten.
    monkeypatch.setattr(serve_live, "MAX_ANSWERS", 2)
    for k in range(2, 5):
        later = {"batch_id": f"b-{k}", "fixes": fixes}
        assert not client2.post("/fixes", json=later, headers=ok).json()["duplicate_batch"]
    assert list(live2.answers) == ["b-3", "b-4"]


def test_live_beyond_loopback_needs_a_token(tmp_path: Path) -> None:
    r = CliRunner().invoke(
        cli_app, ["serve", "--run", str(tmp_path), "--live", "--host", "0.0.0.0"]
    )
    assert r.exit_code == 2 and "needs a write token" in r.output


# --- SIGKILL during a batch ---------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _serve(run: Path, port: int, *more: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    args = ["serve", "--run", str(run), "--live", "--port", str(port), *more]
    proc = subprocess.Popen(
        [sys.executable, "-c", "from cabbie.entry import main; main()", *args],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stderr is not None
    for line in proc.stderr:
        if "serving" in line:
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc
    raise AssertionError(f"the server did not start: {proc.wait()}")


@pytest.mark.slow
def test_a_sigkill_during_a_batch_loses_no_fix_and_counts_none_twice(
    city: Path, tmp_path: Path
) -> None:
    """The service (a snapshot every 7 batches) is SIGKILLed while a replay posts batch after
    batch, and restarted from its snapshot and the journal's tail; the replay sends its
    unanswered batch again. The state equals an uninterrupted replay's."""
    run = _copy(city, tmp_path)
    svc = load_service(city, warm=False)
    day = svc.maps.day[7].astype(object)
    fixes = day_fixes(recorded_fixes(svc.run)[0], day, svc.maps.tz)
    fixes = take(fixes, np.arange(len(fixes) // 3))  # a third of a day: enough, and quicker
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(run, port, "--snapshot-every", "7")
    done: dict[str, Any] = {}
    killed = threading.Event()
    post = http_post(url + "/fixes")
    calls = itertools.count()

    def post_and_kill(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        # The 20th batch is posted with a kill a moment behind it, so the kill lands while
        # that batch is sent, journalled or applied (a sleep in the test raced a fast replay).
        if next(calls) == 20:
            threading.Timer(0.005, lambda: (proc.send_signal(signal.SIGKILL), killed.set())).start()
        return post(body, headers)

    def client() -> None:
        done["out"] = replay(fixes, post_and_kill, day=day, speed=0, give_up_s=120)

    sender = threading.Thread(target=client)
    sender.start()
    assert killed.wait(timeout=120)
    proc.wait()
    journal = sorted((run / "live" / "journal").glob("*.arrow"))
    assert (run / "live" / "snapshot.npz").exists() and 0 < len(journal) <= 7  # the tail only
    proc = _serve(run, port, "--snapshot-every", "7")
    try:
        sender.join(timeout=300)
        with urllib.request.urlopen(url + "/live") as r:
            after = json.loads(r.read())
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait()
    assert "out" in done and done["out"].retries >= 1  # the kill cut a batch off
    reference = LiveState(svc.grid, IngestConfig.from_dict(svc.run.read_manifest()["config"]))

    def apply(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        reference.apply(from_arrow_ipc(body), time.time())
        return 200, {}

    replay(fixes, apply, day=day, speed=0)
    ref = reference.summary()
    assert after["received"] == len(fixes) == ref["received"]
    for key in ("batches", "kept", "rejected_by_reason", "pending", "trips", "moves"):
        assert after[key] == ref[key], key


@pytest.mark.slow
def test_every_error_has_one_shape_and_docs_work_offline(city: Path) -> None:
    svc = load_service(city, warm=False)
    client = TestClient(create_app(svc))
    answers = {
        404: client.get("/no/such/path"),
        405: client.get("/route"),
        400: client.post(
            "/route", content=b"{not json", headers={"content-type": "application/json"}
        ),
        415: client.post("/route", content=b"x", headers={"content-type": "text/plain"}),
        422: client.post("/route", json={"origin": {"lon": 1}}),
    }
    codes = {404: "not_found", 405: "method_not_allowed", 400: "malformed_json"}
    codes |= {415: "unsupported_media_type", 422: "invalid_field"}
    for status, r in answers.items():
        assert r.status_code == status, r.text
        body = r.json()
        assert set(body) == {"message", "code", "detail"} and body["code"] == codes[status]
    assert "allowed: POST" in answers[405].json()["message"]
    page = client.get("/docs")
    assert (
        page.status_code == 200
        and "cdn" not in page.text
        and "http" not in page.text.split("<body>")[0].replace("http-equiv", "")
    )
    for asset in re.findall(r'(?:src|href)="(/docs-assets/[^"]+)"', page.text):
        assert client.get(asset).status_code == 200


@pytest.mark.slow
def test_table_gives_the_routes_etas_and_distances(city: Path) -> None:
    svc = load_service(city, warm=False)
    client = TestClient(create_app(svc))
    cells = [(1, 1), (5, 5), (8, 2)]
    ends = [(8, 8), (5, 5)]

    def pt(rc: tuple[int, int]) -> dict[str, float]:
        lon, lat = svc.grid.cell_center(*rc)
        return {"lon": float(lon), "lat": float(lat)}

    depart = f"{svc.maps.day[8]}T09:10:00"
    body = {"origins": [pt(c) for c in cells], "destinations": [pt(c) for c in ends]}
    r = client.post("/table", json={**body, "depart": depart, "method": "dijkstra"})
    assert r.status_code == 200, r.text
    t = r.json()
    assert len(t["durations"]) == 3 and all(len(row) == 2 for row in t["durations"])
    assert t["durations"][1][1] == 0 and t["distances"][1][1] == 0  # the same cell
    for i, a in enumerate(cells):
        for j, b in enumerate(ends):
            if a == b:
                continue
            one = client.post(
                "/route",
                json={
                    "origin": pt(a),
                    "destination": pt(b),
                    "depart": depart,
                    "method": "dijkstra",
                },
            ).json()["features"][0]["properties"]
            assert t["durations"][i][j] == one["eta_s"]
            cells_on = [tuple(m["cell"]) for m in one["moves"]] + [b]
            h, w = svc.grid.cell_size_m
            metres = sum(
                float(np.hypot((r2 - r1) * h, (c2 - c1) * w))
                for (r1, c1), (r2, c2) in itertools.pairwise(cells_on)
            )
            assert t["distances"][i][j] == pytest.approx(metres, abs=0.5)
            assert t["distances"][i][j] == one["distance_m"]  # beside the duration, alike
    too_many = {"origins": [pt((1, 1))] * 101, "destinations": [pt((2, 2))]}
    assert client.post("/table", json=too_many).json()["code"] == "invalid_field"
