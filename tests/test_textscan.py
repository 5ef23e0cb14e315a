"""The Cabspotting fast path: the compiled scanner and the by-vehicle clean stage give exactly
what the SQL definition of a fix and DuckDB's sorted stream give."""

from __future__ import annotations

import dataclasses
import gzip
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cabbie.db import connect
from cabbie.ingest import readers
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.readers import CABSPOTTING_SQL, open_source
from cabbie.ingest.textscan import scan_fixes
from cabbie.run import Run
from cabbie.simulate.sample import write_sample

T0 = 1211907600  # Tuesday 2008-05-27 10:00 PDT

#: Lines at the edges of the scanner's grammar: each is either parsed by it or left to the SQL.
TRICKY = [
    "37.75 -122.45 1 1211907000",
    "-0.0 0 0 1211907000",  # signed zero: (0, 0) is an invalid coordinate either way
    "0 0 1 1211907060",
    "37.123456789012 -122.4 0 1211907120",  # 15 digits: the scanner's limit
    "37.1234567890123 -122.4 0 1211907180",  # 16 digits: left to the SQL
    "37.75 -122.45 1 1211907240\r",  # CRLF
    "37.75 -122.45 1 1211907300\r\r",
    " 37.75 -122.45 1 1211907360",  # a leading space (the SQL trims it)
    "37.75 -122.45 1 1211907420 ",  # a trailing one
    "37.75  -122.45 1 1211907480",  # two spaces: unparseable
    "37.75 -122.45 01 1211907540",  # occupancy 01: unparseable
    "3.775e1 -122.45 1 1211907600",  # an exponent: the SQL's cast reads it
    "37. -122.45 1 1211907660",
    ".5 -122.45 1 1211907720",
    "+37.75 -122.45 1 1211907780",
    "37.75 -122.45 1 +1211907840",
    "37.75 -122.45 1 1211907900.0",
    "37.75 -122.45 1 12119079601234567890",  # overflows BIGINT
    "nan -122.45 1 1211908020",
    "inf -122.45 1 1211908080",
    "37.75 -122.45 1 100",  # invalid time
    "95 -122.45 1 1211908140",  # invalid coordinate
    "37.75 -122.45 1 -1211908200",
    "",  # blank: skipped
    "   ",
    "37.75\t-122.45\t1\t1211908260",
    "caf\xe9 -122.45 1 1211908320",  # not UTF-8 once written as latin-1
    "37.75 -122.45 1",
    "37.75 -122.45 2 1211908380",
]


def _sql_rows(files: list[tuple[str, bytes]]) -> list[tuple]:  # type: ignore[type-arg]
    """The SQL's rows of the files, each line split in Python as the format says."""
    fid, line, text = [], [], []
    for i, (_, content) in enumerate(files):
        body = content.decode("utf-8", errors="replace")
        lines = body[:-1].split("\n") if body.endswith("\n") else body.split("\n") if body else []
        for n, t in enumerate(lines, start=1):
            fid.append(i)
            line.append(n)
            text.append(t.rstrip("\r"))
    con = connect()
    con.register("lines", pa.table({"fid": pa.array(fid, pa.int32()), "line": line, "text": text}))
    cabs = [readers.cab_id(name) for name, _ in files]
    con.register("cab_ids", pa.table({"fid": pa.array(range(len(cabs)), pa.int32()), "cab": cabs}))
    return con.sql(f"SELECT * FROM ({CABSPOTTING_SQL}) ORDER BY fid, line").fetchall()


def _write(folder: Path, bodies: dict[str, bytes]) -> list[tuple[str, bytes]]:
    folder.mkdir(parents=True, exist_ok=True)
    for name, body in bodies.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(gzip.compress(body) if name.endswith(".gz") else body)
    return [(str(folder / n), bodies[n]) for n in sorted(bodies)]


def test_the_scanner_gives_the_rows_of_the_sql_definition(tmp_path: Path) -> None:
    body = "\n".join(TRICKY).encode("latin-1") + b"\n37.7 -122.4 0 1211909000"  # no final \n
    files = _write(tmp_path / "cabs", {"new_a.txt": body, "new_b.txt.gz": body, "new_c.txt": b""})
    con = connect()
    src = open_source(con, "cabspotting", tmp_path / "cabs")
    got = con.sql("SELECT * FROM src ORDER BY fid, line").fetchall()
    want = _sql_rows(files)
    assert [tuple(map(str, r)) for r in got] == [tuple(map(str, r)) for r in want]
    assert src.lines_skipped == 4 and src.by_vehicle is not None


def test_scanned_values_are_the_casts_of_duckdb() -> None:
    rng = random.Random(1)
    values = []
    for _ in range(20_000):
        digits = "".join(rng.choice("0123456789") for _ in range(rng.randint(1, 15)))
        cut = rng.randint(0, len(digits) - 1)
        v = digits[:cut] + "." + digits[cut:] if cut else digits
        values.append(("-" if rng.random() < 0.5 else "") + v)
    text = "".join(f"{v} {v} 1 {i}\n" for i, v in enumerate(values)).encode()
    s = scan_fixes(text)
    assert len(s.line) == len(values) and not len(s.other_line)
    con = connect()
    con.register("v", pa.table({"s": values}))
    want = con.sql("SELECT try_cast(s AS DOUBLE) AS x FROM v").fetchnumpy()["x"]
    assert np.array_equal(s.lat, want) and np.array_equal(np.signbit(s.lat), np.signbit(want))


def _cab(t0: int, lat: float, steps: int, seed: int) -> list[str]:
    """A cab crossing the city east with fares, a duplicate, a time conflict and a spike."""
    rng = random.Random(seed)
    lines = [
        f"{lat + rng.uniform(-1e-3, 1e-3):.5f} {-122.50 + 0.0057 * i:.5f} "
        f"{int(i % 15 < 10)} {t0 + 60 * i}"
        for i in range(steps)
    ]
    lines += [lines[3], f"{lat:.5f} -122.40000 1 {t0 + 60 * 5}", f"37.79 -122.39 1 {t0 + 630}"]
    lines += ["37.75 -122.45 1 banana", "", "0 0 1 1211907600", f"37.75 -122.45 1 {t0 + 86400}"]
    rng.shuffle(lines)
    return lines


@pytest.mark.parametrize(("batch_rows", "bbox"), [(7, "sf"), (1_000_000, "sf"), (7, "data")])
def test_the_by_vehicle_path_writes_what_the_duckdb_sort_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, batch_rows: int, bbox: str
) -> None:
    """Streamed (``--bbox sf``) or read whole for the view ``src`` (``--bbox data``)."""
    bodies = {
        f"new_{cab}.txt.gz": "\n".join(_cab(T0 + 3600 * k, 37.76, 40, k)).encode()
        for k, cab in enumerate(("b", "a", "a-b", "c_d"))
    }
    bodies["more/new_a.txt"] = "\n".join(_cab(T0 + 7200, 37.77, 30, 9)).encode()  # cab a again
    _write(tmp_path / "cabs", bodies)
    cfg = IngestConfig(tz="America/Los_Angeles", holidays=("2008-05-28",))

    def ingest(out: str) -> Run:
        req = IngestRequest("cabspotting", tmp_path / "cabs", tmp_path / out, bbox=bbox, cfg=cfg)
        run_ingest(req, batch_rows=batch_rows)
        return Run(tmp_path / out)

    fast = ingest("fast")
    reader = readers.READERS["cabspotting"]

    class ViaDuckDB:
        name, default_tz, uses_columns = reader.name, reader.default_tz, reader.uses_columns

        def register(self, con, paths, columns):  # type: ignore[no-untyped-def]
            return dataclasses.replace(reader.register(con, paths, columns), by_vehicle=None)

    monkeypatch.setitem(readers.READERS, "cabspotting", ViaDuckDB())
    slow = ingest("slow")
    con = connect()
    for name in ("points", "rejects", "trips", "moves", "demos"):
        # The same rows in the same order; the rejects in another order (each batch's own).
        order = " ORDER BY ALL" if name == "rejects" else ""
        a, b = (
            con.sql(f"SELECT * FROM read_parquet('{r.root}/{name}.parquet'){order}").fetchall()
            for r in (fast, slow)
        )
        assert a == b, name
    reasons = {r for (r,) in con.sql(f"SELECT DISTINCT reason FROM '{fast.rejects}'").fetchall()}
    assert {"duplicate", "time_conflict", "unparseable", "invalid_coordinate"} <= reasons
    m = fast.read_manifest()["stages"]["clean"]
    assert m["rows_in"] == m["rows_kept"] + m["rows_rejected"] and m["lines_skipped"] == 5
    with np.load(fast.ttm) as x, np.load(slow.ttm) as y:
        assert all(np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x.files)


def test_a_parquet_ingest_never_loads_numba(tmp_path: Path) -> None:
    """numba (the text scanner's compiler, 0.4 s of start-up) is loaded for the text formats
    only: a Parquet ingest in a fresh process, as `cabbie ingest` runs it, never imports it."""
    raw = tmp_path / "fixes.parquet"
    write_sample(raw, 2_000, seed=1)
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from cabbie.ingest.config import IngestConfig\n"
        "from cabbie.ingest.job import IngestRequest, run_ingest\n"
        f"run_ingest(IngestRequest('parquet', Path({str(raw)!r}), Path({str(tmp_path / 'run')!r}),"
        " cfg=IngestConfig(tz='Asia/Shanghai')))\n"
        "print(sorted(m for m in ('numba', 'torch', 'sklearn') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().splitlines()[-1] == "[]"
    assert Run(tmp_path / "run").ttm.exists()  # the ingest ran to its maps
