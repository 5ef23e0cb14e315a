"""The Cabspotting reader (San Francisco taxis): files, gzip, archives, damaged lines, holidays."""

from __future__ import annotations

import gzip
import io
import random
import tarfile
import zipfile
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from cabbie.db import connect
from cabbie.ingest import archives
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.ingest.readers import cab_id, open_source
from cabbie.ingest.schema import InputError

TUESDAY_10_PDT = 1211907600  # 2008-05-27 10:00 PDT = 17:00 UTC
MEMORIAL_DAY_10_PDT = TUESDAY_10_PDT - 86400  # Monday 2008-05-26, a holiday


def _drive(t0: int, lat: float, occupied_steps: int, steps: int = 20) -> list[str]:
    """One cab driving east across San Francisco, a fix a minute (about 500 m per step)."""
    return [
        f"{lat:.5f} {-122.50 + 0.0057 * i:.5f} {int(i < occupied_steps)} {t0 + 60 * i}"
        for i in range(steps)
    ]


DAMAGED = [
    "37.75 -122.45 2 1211907000",  # occupancy neither 0 nor 1
    "37.75 -122.45 1",  # three fields
    "garbage",
    "37.75\t-122.45\t1\t1211907000",  # tabs, not spaces
    "37.75 -122.45 1 12119O7000",  # letter O in the time
]


def _cab_lines(seed: int) -> tuple[list[str], list[str]]:
    """Return (good lines, damaged lines) of one cab, shuffled (the format allows any order)."""
    good = _drive(TUESDAY_10_PDT, 37.75, occupied_steps=12)
    good += _drive(TUESDAY_10_PDT + 7200, 37.78, occupied_steps=20)
    good += ["50.30546 -127.08143 1 1211910000"]  # a far-away garbage fix
    good += _drive(MEMORIAL_DAY_10_PDT, 37.75, occupied_steps=20, steps=5)
    lines = good + DAMAGED
    random.Random(seed).shuffle(lines)
    return lines, DAMAGED


def _write_cabs(folder: Path, *, gz: bool) -> int:
    folder.mkdir(parents=True, exist_ok=True)
    total = 0
    for seed, cab in enumerate(("abboip", "ojvowi")):
        lines, _ = _cab_lines(seed)
        body = ("\n".join(lines) + "\n\n").encode()  # a trailing blank line is skipped
        total += len(lines)
        if gz:
            (folder / f"new_{cab}.txt.gz").write_bytes(gzip.compress(body))
        else:
            (folder / f"new_{cab}.txt").write_bytes(body)
    (folder / "README").write_text("not a cab file\n")  # other files are ignored
    return total


def _rows(con) -> list[dict]:  # type: ignore[no-untyped-def]
    return con.sql("SELECT * FROM src ORDER BY fid, line").to_arrow_table().to_pylist()


@pytest.mark.parametrize("gz", [False, True])
def test_plain_and_gzip_files_give_the_same_rows(tmp_path: Path, gz: bool) -> None:
    total = _write_cabs(tmp_path / "cabs", gz=gz)
    con = connect()
    src = open_source(con, "cabspotting", tmp_path / "cabs")
    rows = _rows(con)
    assert len(rows) == total and src.lines_skipped == 2  # one blank line per file
    assert {r["vehicle"] for r in rows} == {"abboip", "ojvowi"}
    bad = [r for r in rows if r["reason"]]
    assert len(bad) == 2 * len(DAMAGED) and all(r["reason"] == "unparseable" for r in bad)
    assert sorted(r["raw"] for r in bad) == sorted(DAMAGED * 2)
    good = [r for r in rows if not r["reason"]]
    assert all(r["occupied"] in (True, False) and r["raw"] is None for r in good)
    first = min(
        (r for r in good if r["vehicle"] == "abboip"),
        key=lambda r: (r["t"], r["lon"]),
    )
    assert first["t"] == MEMORIAL_DAY_10_PDT and first["lat"] == 37.75 and first["occupied"]


def test_zip_and_tar_gz_archives_and_one_file(tmp_path: Path) -> None:
    _write_cabs(tmp_path / "cabs", gz=True)
    want = _rows(_open(tmp_path / "cabs"))
    zpath, tpath = tmp_path / "cabs.zip", tmp_path / "cabs.tar.gz"
    with zipfile.ZipFile(zpath, "w") as zf, tarfile.open(tpath, "w:gz") as tf:
        for p in sorted((tmp_path / "cabs").iterdir()):
            zf.write(p, f"cabspottingdata/{p.name}")
            tf.add(p, f"cabspottingdata/{p.name}")
    for archive in (zpath, tpath):
        got = _rows(_open(archive))
        assert [(r["vehicle"], r["line"], r["t"], r["reason"]) for r in got] == [
            (r["vehicle"], r["line"], r["t"], r["reason"]) for r in want
        ]
    single = _rows(_open(tmp_path / "cabs" / "new_ojvowi.txt.gz"))
    assert {r["vehicle"] for r in single} == {"ojvowi"}


def _open(path: Path):  # type: ignore[no-untyped-def]
    con = connect()
    open_source(con, "cabspotting", path)
    return con


def test_cab_id_comes_from_the_file_name() -> None:
    assert cab_id("/data/cabspottingdata/new_abboip.txt.gz") == "abboip"
    assert cab_id("cabs.zip!cabspottingdata/new_ojvowi.txt") == "ojvowi"
    assert cab_id("taxi7.txt") == "taxi7"


def test_damaged_gzip_and_gzip_bomb_are_refused_by_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "cabs"
    folder.mkdir()
    body = gzip.compress(("\n".join(_drive(TUESDAY_10_PDT, 37.75, 5)) + "\n").encode())
    (folder / "new_cut.txt.gz").write_bytes(body[: len(body) // 2])
    with pytest.raises(InputError, match=r"new_cut\.txt\.gz: truncated gzip"):
        open_source(connect(), "cabspotting", folder)
    (folder / "new_cut.txt.gz").write_bytes(b"\x1f\x8b\x08\x00garbage that is not deflate")
    with pytest.raises(InputError, match=r"new_cut\.txt\.gz: not a valid gzip"):
        open_source(connect(), "cabspotting", folder)
    bomb = gzip.compress(b"0" * 3 * 1024**2)
    (folder / "new_cut.txt.gz").write_bytes(bomb)
    with pytest.raises(InputError, match=r"new_cut\.txt\.gz: expands .*200x"):
        open_source(connect(), "cabspotting", folder)
    monkeypatch.setattr(archives, "MAX_RATIO", 10**6)
    monkeypatch.setattr(archives, "MAX_MEMBER_BYTES", 1024**2)
    with pytest.raises(InputError, match=r"new_cut\.txt\.gz: expands .*limits: 1,048,576"):
        open_source(connect(), "cabspotting", folder)


def test_a_two_member_gzip_is_read_whole() -> None:
    data = gzip.compress(b"a\n") + gzip.compress(b"b\n")
    assert archives.gunzip("x.gz", data) == b"a\nb\n"
    text = random.Random(0).randbytes(3 * archives.CHUNK + 5)  # more than one output chunk
    big = io.BytesIO()
    with gzip.GzipFile(fileobj=big, mode="wb") as fh:
        fh.write(text)
    assert archives.gunzip("big.gz", big.getvalue()) == text


def test_ingest_accounts_for_every_line_and_keeps_only_fares(tmp_path: Path) -> None:
    total = _write_cabs(tmp_path / "cabs", gz=True)
    m = run_ingest(
        IngestRequest(
            "cabspotting",
            tmp_path / "cabs",
            tmp_path / "run",
            bbox="sf",
            cfg=IngestConfig(tz="America/Los_Angeles", holidays=("2008-05-26",)),
        )
    )
    clean = m["stages"]["clean"]
    assert clean["rows_in"] == total == clean["rows_kept"] + clean["rows_rejected"]
    reasons = Counter(
        r["reason"] for r in pq.read_table(tmp_path / "run" / "rejects.parquet").to_pylist()
    )
    assert reasons == {"unparseable": 10, "outside_bbox": 2, "holiday": 10}
    trips = pq.read_table(tmp_path / "run" / "trips.parquet").to_pylist()
    # Per cab: the first drive's 12 occupied minutes and the second drive's 20; the empty
    # cruising of the first drive (8 fixes) is no trip.
    assert len(trips) == 4 and {t["vehicle_id"] for t in trips} == {"abboip", "ojvowi"}
    assert (
        sorted(t["end"].timestamp() - t["start"].timestamp() for t in trips)
        == [660] * 2 + [1140] * 2
    )
    every = run_ingest(
        IngestRequest(
            "cabspotting",
            tmp_path / "cabs",
            tmp_path / "run-all",
            bbox="sf",
            cfg=IngestConfig(
                tz="America/Los_Angeles", holidays=("2008-05-26",), occupied_only=False
            ),
        )
    )
    assert every["stages"]["clean"]["rows_in"] == total
    assert len(pq.read_table(tmp_path / "run-all" / "trips.parquet")) == 6  # + the empty runs
