"""The hand-made cases of issue 29 (the service, the closed loop, the SUMO city, the CLI and the
Cabspotting reader), each judged the one way, for the regression tests and the survey.

Version-agnostic on purpose (the CLI, the HTTP API and the run's files only), so that
``survey29.py`` runs the same cases against the checkout before the fixes. Each case returns a
``Verdict``: 'ok' (did what a user expects), 'clear' (refused in one line / a 4xx with a
``message`` naming the part at fault), 'unclear' (refused without saying why, a misleading
status, a huge echo, or accepted where it should be refused), 'crash' (a traceback, a 5xx) and
``lost`` where another command's files were overwritten.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from typer.testing import CliRunner

from fuzz.check import judge

DAY = "2026-03-12"  # a test day of tests/test_serve.py's city
J = {"content-type": "application/json"}


@dataclass
class Verdict:
    outcome: str  # ok, clear, unclear, crash
    lost: bool = False
    why: str = ""


def cli(*args: str) -> Any:
    from cabbie.cli import app

    return CliRunner().invoke(app, list(args))


# --- serve: HTTP ------------------------------------------------------------------------------


def http_verdict(res: Any, want: set[int]) -> Verdict:
    """A 4xx of an expected status whose short ``message`` names the fault is clear."""
    why = f"{res.status_code} {res.text[:160]}"
    if res.status_code >= 500:
        return Verdict("crash", why=why)
    if res.status_code == 200:
        return Verdict("ok" if 200 in want else "unclear", why=why)
    try:
        msg = res.json().get("message")
    except (ValueError, AttributeError):
        msg = None
    short = len(res.content) < 4000
    ok = res.status_code in want and isinstance(msg, str) and msg and short
    return Verdict("clear" if ok else "unclear", why=why)


def _pair(s: Any) -> dict[str, Any]:
    rows, cols = np.nonzero(s.usable)
    lon, lat = s.grid.cell_center(rows[[0, -1]], cols[[0, -1]])
    return {
        "origin": {"lon": float(lon[0]), "lat": float(lat[0])},
        "destination": {"lon": float(lon[1]), "lat": float(lat[1])},
    }


def http_cases(s: Any) -> list[tuple[str, str, bytes, dict[str, str], set[int]]]:
    """(name, path, body, headers, statuses that are right)."""
    p = _pair(s)
    b = p | {"depart": f"{DAY}T09:10:00+08:00"}

    def js(x: Any) -> bytes:
        return json.dumps(x).encode()

    return [
        ("/route depart 9999-12-31Z", "/route", js(b | {"depart": "9999-12-31T23:59:59Z"}), J,
         {422}),
        ("/route depart 0001+14:00", "/route",
         js(b | {"depart": "0001-01-01T00:00:00+14:00"}), J, {422}),
        ("/routes pair depart 9999", "/routes",
         js({"pairs": [p | {"depart": "9999-12-31T23:59:59Z"}]}), J, {422}),
        ("/routes batch depart 0001", "/routes",
         js({"pairs": [p], "depart": "0001-01-01T00:00:00+14:00"}), J, {422}),
        ("invalid UTF-8", "/route", b'{"origin": "\xff\xfe"}', J, {400}),
        ("nesting past the JSON limit", "/route", b"[" * 100_000 + b"]" * 100_000, J, {400}),
        ("Content-Type text/plain", "/route", js(b), {"content-type": "text/plain"}, {415}),
        ("Content-Type form", "/routes", b"a=1",
         {"content-type": "application/x-www-form-urlencoded"}, {415}),
        ("10 MB method name", "/route", js(b | {"method": "x" * 10_000_000}), J, {413, 422}),
        ("1 MB unknown key", "/route", js(b | {"k" * 1_000_000: 1}), J, {413, 422}),
        ("20 MB body", "/routes",
         js({"pairs": [p], "depart": f"{DAY}T09:10", "x": "y" * 20_000_000}), J, {413}),
        ("Content-Length of 1 GB", "/route", js(b), J | {"content-length": str(10**9)}, {413}),
        ("a valid /route", "/route", js(b), J, {200}),
        ("a valid batch of 2,000", "/routes",
         js({"pairs": [p] * 2000, "depart": f"{DAY}T09:10", "method": "dijkstra"}), J, {200}),
    ]  # fmt: skip


def run_http(client: Any, service: Any) -> list[tuple[str, Verdict]]:
    out = []
    for name, path, body, headers, want in http_cases(service):
        try:
            res = client.post(path, content=body, headers=headers)
        except Exception as exc:  # the server raised through the test client
            out.append((name, Verdict("crash", why=repr(exc)[:160])))
            continue
        out.append((name, http_verdict(res, want)))
    return out


# --- serve: damaged artifacts -------------------------------------------------------------------


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: max(1, p.stat().st_size // 2)])


def _forecast_shape(p: Path) -> None:
    with np.load(p, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["pred"] = arrays["pred"][:, :, :, :3]  # three rows of the grid
    np.savez(p, **arrays)


def _pickled(p: Path) -> None:
    import torch

    torch.save({"model": Exception("pickled code")}, p)


#: (name, file relative to the run, damage, what the message must name)
SERVE_ARTIFACTS: list[tuple[str, str, Callable[[Path], None], str]] = [
    ("results.json a list", "report/results.json", lambda p: p.write_text("[1, 2]"),
     "results.json"),
    ("results.json methods a list", "report/results.json",
     lambda p: p.write_text('{"methods": [1]}'), "results.json"),
    ("results.json not UTF-8", "report/results.json", lambda p: p.write_bytes(b"\xff\xfe{"),
     "results.json"),
    ("forecast.npz pred of another shape", "forecast/ha/forecast.npz", _forecast_shape,
     "forecast.npz"),
    ("truth/city.npz truncated", "truth/city.npz", _truncate, "city.npz"),
    ("truth/ttm.npz truncated", "truth/ttm.npz", _truncate, "cabbie simulate"),
    ("model.pt pickled", "vin/simple-vin/model.pt", _pickled, "model.pt"),
]  # fmt: skip


def load_verdict(run: Path, named: str) -> Verdict:
    """Load the service from ``run`` as `cabbie serve` does: a CabbieError naming ``named`` in
    one line (and not telling to run pickled code) is clear."""
    from cabbie.errors import CabbieError
    from cabbie.serve.service import load_service

    try:
        load_service(run, warm=False)
    except CabbieError as exc:
        msg = str(exc)
        good = named in msg and "\n" not in msg and "weights_only=False" not in msg
        return Verdict("clear" if good else "unclear", why=msg[:200])
    except Exception as exc:
        return Verdict("crash", why=f"{type(exc).__name__}: {exc}"[:200])
    return Verdict("ok", why="loaded")


def run_serve_artifacts(base: Path, tmp: Path) -> list[tuple[str, Verdict]]:
    out = []
    for i, (name, rel, damage, named) in enumerate(SERVE_ARTIFACTS):
        run = tmp / f"art{i}"
        shutil.copytree(base, run)
        damage(run / rel)
        out.append((name, load_verdict(run, named)))
        shutil.rmtree(run, ignore_errors=True)
    v = load_verdict(tmp / "no-such-run", "no such run")
    out.append(("missing run directory", v))
    return out


# --- CLI: Ctrl-C at start-up, serve's options --------------------------------------------


def entry_code() -> str:
    """The console script's code of this checkout (cabbie.entry where it exists)."""
    try:
        import cabbie.entry  # noqa: F401
    except ImportError:
        return "from cabbie.cli import main; main()"
    return "from cabbie.entry import main; main()"


def interrupted_at(delay: float) -> Verdict:
    """Ctrl-C ``delay`` s after `cabbie info RUN` starts: one line, no traceback, is clear."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(
        [sys.executable, "-c", entry_code(), "info", "/nonexistent"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
    )
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=60)[0].decode(errors="replace")
    if "Traceback" in out:
        return Verdict("crash", why=out.strip().splitlines()[-1][:160])
    if proc.returncode == 2 and "error:" in out:  # it had loaded already: the command's answer
        return Verdict("ok", why="finished before the interrupt")
    lines = [x for x in out.splitlines() if x.strip()]
    return Verdict("clear" if len(lines) <= 1 else "unclear", why=out[-160:])


def serve_option_verdict(run: Path, *args: str) -> Verdict:
    from fuzz.check import judge as judge_cli

    res = cli("serve", "--run", str(run), *args)
    v = judge_cli(res)
    return Verdict(v.outcome, why=v.why)


def run_cli(served: Path) -> list[tuple[str, Verdict]]:
    out = [(f"Ctrl-C {d:g} s into start-up", interrupted_at(d)) for d in (0.3, 1.0, 2.0)]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = str(s.getsockname()[1])
        out.append(("serve on a port in use", serve_option_verdict(served, "--port", port)))
    out.append(("serve --port 70000", serve_option_verdict(served, "--port", "70000")))
    out.append(("serve --threads 0", serve_option_verdict(served, "--threads", "0")))
    out.append(("serve --run missing", serve_option_verdict(served / "nope", "--port", "0")))
    return out


# --- ingest: Cabspotting -------------------------------------------------------------------------


def cab_time(tmp: Path, written: str) -> Verdict:
    """A Cabspotting line whose time is ``written``: it must be rejected as unparseable."""
    good = "".join(f"37.7{i} -122.4{i} 1 {1212451200 + 60 * i}\n" for i in range(5))
    src = tmp / "in" / "new_abc.txt"
    src.parent.mkdir(parents=True)
    src.write_text(good + f"37.75 -122.45 1 {written}\n")
    res = cli("ingest", str(src), "--format", "cabspotting", "--out", str(tmp / "run"),
              "--bbox", "sf", "--grid", "4x4")  # fmt: skip
    v = judge(res)
    if v.outcome != "ok":
        return Verdict(v.outcome, why=v.why)
    rejects = pq.read_table(tmp / "run" / "rejects.parquet").to_pylist()
    bad = [r for r in rejects if written in (r.get("raw") or "")]
    if bad and bad[0]["reason"] == "unparseable":
        return Verdict("ok", why="rejected: unparseable")
    return Verdict("unclear", why=f"read as a time ({bad[0]['reason'] if bad else 'kept'})")


def empty_gz(tmp: Path) -> Verdict:
    src = tmp / "in"
    src.mkdir(parents=True)
    (src / "new_abc.txt.gz").write_bytes(b"")
    res = cli("ingest", str(src), "--format", "cabspotting", "--out", str(tmp / "run"),
              "--bbox", "sf", "--grid", "4x4")  # fmt: skip
    v = judge(res)
    if v.outcome == "ok":
        warned = "empty" in res.output.lower() or "warning" in res.output.lower()
        return Verdict("ok" if warned else "unclear", why="exit 0, an empty run")
    return Verdict(v.outcome, why=v.why)


def refused_leaves_nothing(tmp: Path) -> Verdict:
    src = tmp / "in" / "new_abc.txt"
    src.parent.mkdir(parents=True)
    src.write_bytes(b"37.7 -122.4 1 1212451200\n\0binary\n")
    out = tmp / "run"
    res = cli("ingest", str(src), "--format", "cabspotting", "--out", str(out), "--bbox", "sf")
    v = judge(res)
    left = sorted(p.name for p in out.rglob("*")) if out.exists() else []
    if v.outcome == "clear" and left:
        return Verdict("unclear", why=f"refused, but left {left}")
    return Verdict(v.outcome, why=v.why)


def run_ingest_cases(tmp: Path) -> list[tuple[str, Verdict]]:
    out = []
    for i, t in enumerate(("1.2e9", "0x10", "1_000", "1212451200.5")):
        out.append((f"Cabspotting time {t}", cab_time(tmp / f"t{i}", t)))
    out.append(("empty .gz", empty_gz(tmp / "gz")))
    out.append(("refused ingest leaves no folder", refused_leaves_nothing(tmp / "ref")))
    return out


# --- simulate ----------------------------------------------------------------------------------

SMALL_SUMO = ["--days", "1", "--background", "300", "--fares", "40", "--grid", "6x6"]


def _snapshot(run: Path) -> dict[str, bytes]:
    keep = ("input/fixes.parquet", "truth/ttm.npz", "ttm.npz", "split.json", "points.parquet")
    return {k: (run / k).read_bytes() for k in keep if (run / k).exists()}


def over_run(base: Path, tmp: Path, args: list[str]) -> Verdict:
    """``args`` with --out a copy of ``base``: refused in one line, nothing changed."""
    run = tmp / "run"
    shutil.copytree(base, run)
    before = _snapshot(run)
    res = cli(*args, "--out", str(run))
    v = judge(res)
    lost = _snapshot(run) != before
    return Verdict(v.outcome if not (lost and v.outcome == "ok") else "unclear", lost, v.why)


def out_is_file(tmp: Path, args: list[str]) -> Verdict:
    f = tmp / "a-file"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("mine\n")
    v = judge(cli(*args, "--out", str(f)))
    lost = f.read_text() != "mine\n"
    return Verdict(v.outcome, lost, v.why)


def run_simulate(city: Path, tmp: Path, sumo: bool) -> list[tuple[str, Verdict]]:
    out = [("city --out a file", out_is_file(tmp / "f1", ["simulate", "city", "--days", "2"]))]
    other = ["simulate", "city", "--days", "11", "--trips-per-day", "40", "--grid", "10x10"]
    out.append(("city over a city of other settings", over_run(city, tmp / "c1", other)))
    out.append(("ingest over a city run", over_run(city, tmp / "c2", [
        "ingest", str(city / "input" / "fixes.parquet"), "--format", "parquet", "--bbox",
        "beijing-4th-ring", "--tz", "Asia/Shanghai", "--grid", "5x5"])))  # fmt: skip
    if sumo:
        out.append(
            ("sumo --out a file", out_is_file(tmp / "f2", ["simulate", "sumo", *SMALL_SUMO]))
        )
        out.append(
            ("sumo over a city run", over_run(city, tmp / "c3", ["simulate", "sumo", *SMALL_SUMO]))
        )
        v = judge(cli("simulate", "sumo", "--out", str(tmp / "g"), "--grid", "100000x100000",
                      *SMALL_SUMO[:6]))  # fmt: skip
        out.append(("sumo --grid 100000x100000", Verdict(v.outcome, why=v.why)))
    return out


# --- loop ----------------------------------------------------------------------------------------


def loop_args(run: Path, *extra: str) -> list[str]:
    return ["loop", "--run", str(run), "--router", "dijkstra", "--share", "50", "--seeds", "1",
            "--days", "1", "--window", "8-8.75", *extra]  # fmt: skip


def _scenario_edit(key: str, value: Any) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        p = run / "truth" / "scenario.json"
        d = json.loads(p.read_text())
        d["config"][key] = value
        p.write_text(json.dumps(d))

    return edit


def _trunc(rel: str) -> Callable[[Path], None]:
    return lambda run: _truncate(run / rel)


LOOP_DAMAGES: list[tuple[str, Callable[[Path], None], str]] = [
    ("scenario.json unknown key", _scenario_edit("colour", "red"), "scenario.json"),
    ("scenario.json wrong type", _scenario_edit("days", "many"), "scenario.json"),
    ("net truncated", _trunc("sumo/net/net.net.xml"), "net.net.xml"),
    ("equilibrium routes truncated", _trunc("sumo/equilibrium/equilibrium.rou.xml"), "equilibrium"),
    ("equilibrium load truncated", _trunc("sumo/equilibrium/load.xml"), "equilibrium"),
    ("split.json of other days", lambda r: (r / "split.json").write_text(json.dumps(
        {"n_days": 30, "fit": [4, 5], "val": [6], "test": [25, 26, 27], "m": 4})), "split.json"),
]  # fmt: skip


def loop_damaged(base: Path, tmp: Path, damage: Callable[[Path], None], named: str) -> Verdict:
    run = tmp / "run"
    shutil.copytree(base, run)
    damage(run)
    res = cli(*loop_args(run))
    v = judge(res)
    if v.outcome == "clear" and named not in v.why:
        return Verdict("unclear", why=v.why)
    return Verdict(v.outcome, why=v.why)


def loop_cache(base: Path, tmp: Path, how: str) -> Verdict:
    """A cached simulation damaged (``how``): the re-run must redo it and finish."""
    run = tmp / "run"
    shutil.copytree(base, run)
    sims = sorted((run / "loop" / "sims").glob("*.json"))
    if not sims:
        return Verdict("unclear", why="no cached simulation to damage")
    p = sims[0]
    if how == "truncated":
        _truncate(p)
    else:
        d = json.loads(p.read_text())
        del d["arrive"]
        p.write_text(json.dumps(d))
    res = cli(*loop_args(run))
    v = judge(res)
    return Verdict(v.outcome, why=v.why)


def run_loop_cases(sumo_run: Path, city: Path, tmp: Path) -> list[tuple[str, Verdict]]:
    out = []
    for i, (name, damage, named) in enumerate(LOOP_DAMAGES):
        out.append((name, loop_damaged(sumo_run, tmp / f"d{i}", damage, named)))
    out.append(("cached simulation truncated", loop_cache(sumo_run, tmp / "k1", "truncated")))
    out.append(("cached simulation missing a field", loop_cache(sumo_run, tmp / "k2", "field")))
    v = judge(cli(*loop_args(sumo_run)[:-6], "--days", "²", "--window", "8-8.75"))
    out.append(("--days ²", Verdict(v.outcome, why=v.why)))
    v = judge(cli("loop", "--run", str(city)))
    advice = "simulate sumo --out " + str(city)
    out.append(("loop on a city run", Verdict("unclear" if advice in v.why else v.outcome,
                                                why=v.why)))  # fmt: skip
    return out
