"""``cabbie serve --live --workers N``: route workers read the view the ingest process publishes.

- A worker's routes (made from RUN/live/view.npz) equal the single process's on the same state,
  for now and for another slot of the live day; a worker picks up each new view; a damaged
  view is reported and the last one kept.
- The real service with 2 workers: fixes forwarded to the ingest process and counted once
  through a SIGKILL of the ingest process mid-replay, the token checked, a worker killed and
  started again while routes keep being answered.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from cabbie.ingest.config import IngestConfig
from cabbie.live.fixes import from_arrow_ipc
from cabbie.live.replay import day_fixes, http_post, recorded_fixes, replay, take
from cabbie.live.state import LiveState
from cabbie.live.view import VIEW_NAME, read_view
from cabbie.serve.app import create_app
from cabbie.serve.forward import ViewWatcher
from cabbie.serve.live import LiveService
from cabbie.serve.now import Now
from cabbie.serve.service import Service, load_service
from test_live import _copy, _free_port, _poster, city  # noqa: F401  (the module's fixture)

ROOT = Path(__file__).resolve().parents[1]


def _worker(svc: Service, run: Path) -> tuple[ViewWatcher, TestClient]:
    cfg = IngestConfig.from_dict(svc.run.read_manifest()["config"])
    now = Now(svc)
    watcher = ViewWatcher(run / "live" / VIEW_NAME, now, cfg)
    watcher.wait_first()
    return watcher, TestClient(create_app(svc, now=now))


def _body(svc: Service, depart: datetime | None) -> dict[str, Any]:
    o, d = svc.grid.cell_center(1, 1), svc.grid.cell_center(8, 8)
    fair = [m.method for m in svc.methods.values() if not m.hindsight]
    body: dict[str, Any] = {
        "origin": {"lon": float(o[0]), "lat": float(o[1])},
        "destination": {"lon": float(d[0]), "lat": float(d[1])},
        "method": fair[0],
        "compare": fair[1:],
    }
    if depart is not None:
        body["depart"] = depart.isoformat()
    return body


@pytest.mark.slow
def test_a_worker_routes_as_the_single_process_on_the_same_state(
    city: Path,  # noqa: F811
    tmp_path: Path,
) -> None:
    run = _copy(city, tmp_path)
    svc = load_service(run, warm=False)
    live = LiveService(svc, publish=True)
    single = TestClient(create_app(svc, live))
    day = svc.maps.day[7].astype(object)
    fixes = day_fixes(recorded_fixes(svc.run)[0], day, svc.maps.tz)
    half = take(fixes, np.arange(len(fixes) // 2))
    replay(half, _poster(single), day=day, speed=0)
    live.publish_late(0)  # the batches after the last view, if any, published
    assert live.published[0] == live.state.batches
    watcher, worker = _worker(svc, run)  # its own Now: it knows only what the view holds
    w = datetime.fromtimestamp(live.state.watermark, svc.tz)
    for depart in (w, w - timedelta(minutes=50)):  # the snapshot's time; one made on the spot
        one = single.post("/route", json=_body(svc, depart)).json()
        other = worker.post("/route", json=_body(svc, depart)).json()
        assert one["information"]["day"] == "live" and one["features"]
        assert other == one
    # Now (depart omitted): the fleet's clock on both, the same knowledge and routes.
    one = single.post("/route", json=_body(svc, None)).json()
    other = worker.post("/route", json=_body(svc, None)).json()
    assert other["information"] == one["information"]
    assert other["information"]["clock"] == "fleet (newest fix)"
    moves = [[f["properties"]["moves"] for f in a["features"]] for a in (one, other)]
    assert [[m["cell"] for m in f] for f in moves[0]] == [[m["cell"] for m in f] for f in moves[1]]
    b = _body(svc, w)
    table = {"origins": [b["origin"]], "destinations": [b["destination"]], "depart": b["depart"]}
    assert worker.post("/table", json=table).json() == single.post("/table", json=table).json()

    # More batches: the next view is read, and routes follow it.
    post = _poster(single)

    def more(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        return post(body, {**headers, "Batch-Id": headers["Batch-Id"] + "-more"})  # new ids

    replay(take(fixes, np.arange(len(half), len(fixes))), more, day=day, speed=0)
    live.publish_late(0)
    assert live.published[0] == live.state.batches and not live.publish_late(0)
    before = watcher.generation
    assert watcher.poll() and watcher.generation > before
    assert watcher.now.live is not None and watcher.now.live.batches == live.state.batches
    w = datetime.fromtimestamp(live.state.watermark, svc.tz)
    one = single.post("/route", json=_body(svc, w)).json()
    assert worker.post("/route", json=_body(svc, w)).json() == one
    assert not watcher.poll()  # nothing new


def test_a_damaged_view_is_reported_and_the_last_one_kept(
    city: Path,  # noqa: F811
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    run = _copy(city, tmp_path)
    svc = load_service(run, warm=False)
    live = LiveService(svc, publish=True)
    watcher, _ = _worker(svc, run)
    first = watcher.now.live
    view = run / "live" / VIEW_NAME
    view.write_bytes(b"not a view")
    assert not watcher.poll()
    assert watcher.now.live is first
    assert f"{view}: not a live view" in capsys.readouterr().err
    live.publish()  # a whole one again
    assert watcher.poll() and read_view(view, svc.grid, live.state.cfg).generation == 2


# --- the real service --------------------------------------------------------------------------


def _serve_workers(run: Path, port: int, *more: str) -> tuple[subprocess.Popen[str], list[str]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    args = ["serve", "--run", str(run), "--live", "--port", str(port), "--workers", "2", *more]
    proc = subprocess.Popen(
        [sys.executable, "-c", "from cabbie.entry import main; main()", *args],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stderr is not None
    lines: list[str] = []
    for line in proc.stderr:
        lines.append(line)
        if "serving" in line:

            def read() -> None:
                assert proc.stderr is not None
                lines.extend(proc.stderr)

            threading.Thread(target=read, daemon=True).start()
            return proc, lines
    raise AssertionError(f"the server did not start ({proc.wait()}): {''.join(lines)}")


def _pids(line: str) -> dict[str, int]:
    inside = line.split("process: ", 1)[1].split(")")[0]
    out = {}
    for part in inside.split(", "):
        name, _, pid = part.rpartition(" pid ")
        out[name] = int(pid)
    return out


def _get(url: str) -> tuple[int, dict[str, Any]]:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _route(url: str, svc: Service) -> int:
    req = urllib.request.Request(
        url + "/route",
        data=json.dumps(_body(svc, None)).encode(),
        headers={"Content-Type": "application/json"},
        method="POST",
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return int(r.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


@pytest.mark.slow
def test_workers_serve_forward_fixes_and_survive_kills(
    city: Path,  # noqa: F811
    tmp_path: Path,
) -> None:
    """Fixes go through a worker to the ingest process, which is SIGKILLed mid-replay and
    started again by the supervisor: the state equals an uninterrupted replay's. A killed
    worker is started again too, and routes are answered all along."""
    run = _copy(city, tmp_path)
    svc = load_service(city, warm=False)
    day = svc.maps.day[7].astype(object)
    fixes = day_fixes(recorded_fixes(svc.run)[0], day, svc.maps.tz)
    fixes = take(fixes, np.arange(len(fixes) // 3))
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    proc, lines = _serve_workers(run, port, "--token", "s3cret", "--snapshot-every", "7")
    try:
        pids = _pids(lines[-1])
        assert set(pids) == {"ingest", "worker 1", "worker 2"}
        status, answer = http_post(url + "/fixes")(b"{}", {"Content-Type": "application/json"})
        assert status == 401 and answer["code"] == "unauthorized"  # checked by the worker
        post = http_post(url + "/fixes", token="s3cret")
        sent = [0]

        def post_and_kill(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
            sent[0] += 1
            if sent[0] == 15:
                threading.Timer(0.005, os.kill, (pids["ingest"], signal.SIGKILL)).start()
            return post(body, headers)

        out = replay(fixes, post_and_kill, day=day, speed=0, give_up_s=120)
        assert out.retries >= 1  # the kill cut a batch off: 503 from the worker, sent again
        time.sleep(1.2)  # the last batches' view
        assert _route(url, svc) == 200
        status, after = _get(url + "/live")
        assert status == 200
        os.kill(pids["worker 1"], signal.SIGKILL)
        codes = [_route(url, svc) for _ in range(20)]  # the other worker answers meanwhile
        assert codes == [200] * 20
        deadline = time.monotonic() + 120
        while sum("starting it again" in x for x in lines) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        said = "".join(lines)
        assert f"the ingest process (pid {pids['ingest']}) exited (killed by SIGKILL)" in said
        assert f"the worker 1 process (pid {pids['worker 1']}) exited (killed by SIGKILL)" in said
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    with pytest.raises(ConnectionRefusedError):  # no worker left holding the port
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    reference = LiveState(svc.grid, IngestConfig.from_dict(svc.run.read_manifest()["config"]))

    def apply(body: bytes, headers: dict[str, str]) -> tuple[int, dict[str, Any]]:
        reference.apply(from_arrow_ipc(body), time.time())
        return 200, {}

    replay(fixes, apply, day=day, speed=0)
    ref = reference.summary()
    assert after["received"] == len(fixes) == ref["received"]
    for key in ("batches", "kept", "rejected_by_reason", "pending", "trips", "moves"):
        assert after[key] == ref[key], key
