"""Ingest throughput and memory: generated fixes (Parquet) -> RUN/ttm.npz and demos.

Usage: python bench/ingest.py [--fixes 10000000] [--repeat 3] [--dir /tmp/cabbie-bench] [--smoke]
[--whole]

Prints, for the same Parquet file in the same run:
- end-to-end ingest time (Parquet -> points, rejects, trips, moves, ttm.npz, demos) and fixes/s;
- the baseline: DuckDB alone reading the file and sorting it by (vehicle, time) into Arrow,
  the floor that any ingest pays; the ratio ingest / baseline says what cleaning, trips,
  matching, maps and writing cost on top;
- the whole process: ``cabbie ingest`` as a user runs it (interpreter start, imports, the
  ingest) against ``bench/baselines/pandas_ttm.py``, a vectorised pandas script doing less (no
  cleaning, trips, rejects or demos), also a whole process, run alternately with cabbie
  (--repeat times each); every time, the medians and the ratio of the medians pandas / cabbie
  (goal >= 2x); ``--whole``: only this comparison;
- peak resident memory of an ingest of N/4 and of N fixes (separate processes), to show that
  memory stays flat as N grows (the input is streamed in batches of whole vehicles; DuckDB's
  sort spills to disk beyond its memory limit).
Other times are the best of --repeat runs; this machine is noisy, so read ratios, not absolutes.

``--cabspotting PATH`` (the San Francisco taxis' directory of ``new_<cab>.txt.gz``, e.g.
runs/sf-input/train): the whole ``cabbie ingest --format cabspotting --bbox sf`` in a fresh
process (ingest time, fixes/s, peak memory, and the process's wall time with interpreter start
and imports), the CPU time spent decompressing and parsing the text (on the reader's threads,
which run beside the cleaning) as a share of the ingest's CPU and wall time, the clean stage's
step timings, and the baseline of DuckDB merely reading the same files (``read_csv`` of the
gzip text into four typed columns), measured alternately with the ingest; the ratio says what
cabbie costs on top of reading.
``--smoke``: 40,000 fixes, one repeat, a fresh temporary directory (seconds; for the test that
keeps this script working, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cabbie.db import connect, literal
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.run import Run
from cabbie.simulate.sample import write_sample

SMOKE_FIXES = 40_000


def _ingest_once(raw: Path, out: Path) -> dict:
    t = time.perf_counter()
    m = run_ingest(
        IngestRequest("parquet", raw, out, cfg=IngestConfig(tz="Asia/Shanghai")), force=True
    )
    return {"seconds": time.perf_counter() - t, "manifest": m}


def _baseline_once(raw: Path) -> float:
    con = connect()
    t = time.perf_counter()
    reader = con.sql(
        f"SELECT * FROM read_parquet({literal(raw)}) ORDER BY vehicle_id, ts"
    ).to_arrow_reader(1_000_000)
    rows = sum(len(b) for b in reader)
    assert rows > 0
    return time.perf_counter() - t


#: The grid both whole-process runs use (the sample's city).
BBOX, SIZE = (116.27, 39.83, 116.49, 39.99), (20, 20)


def _cli_once(raw: Path, out: Path) -> float:
    """Return the wall seconds of one ``cabbie ingest`` process, as a user runs it."""
    cabbie = Path(sys.executable).parent / "cabbie"
    bbox = ",".join(str(v) for v in BBOX)
    cmd = [str(cabbie), "ingest", str(raw), "--out", str(out), "--format", "parquet"]
    cmd += ["--tz", "Asia/Shanghai", "--bbox", bbox, "--grid", "x".join(map(str, SIZE))]
    t = time.perf_counter()
    subprocess.run([*cmd, "--force"], check=True, capture_output=True)
    return time.perf_counter() - t


def _pandas_once(raw: Path, out: Path) -> float:
    """Return the wall seconds of one process of the pandas baseline script."""
    script = Path(__file__).parent / "baselines" / "pandas_ttm.py"
    args = [str(v) for v in (*BBOX, *SIZE)]
    t = time.perf_counter()
    subprocess.run([sys.executable, str(script), str(raw), str(out), *args], check=True)
    return time.perf_counter() - t


def _whole_process(raw: Path, work: Path, repeat: int) -> None:
    """Time ``cabbie ingest`` and the pandas script as whole processes, alternately (cabbie,
    pandas, cabbie, pandas, ...: both see the same load on this shared machine), and print
    every time, the medians and the ratio of the medians."""
    cli, pandas = [], []
    for _ in range(repeat):
        cli.append(_cli_once(raw, work / "run-cli"))
        pandas.append(_pandas_once(raw, work / "pandas-ttm.npz"))
    cli_s, pandas_s = statistics.median(cli), statistics.median(pandas)
    every = ", ".join(f"{a:.2f} / {b:.2f}" for a, b in zip(cli, pandas, strict=True))
    print(f"whole process, alternately (cabbie / pandas, s): {every}")
    print(f"whole process, cabbie ingest (start-up included): median {cli_s:.2f} s")
    print(f"whole process, pandas script (bench/baselines/pandas_ttm.py): median {pandas_s:.2f} s")
    print(f"ratio whole process pandas / cabbie: {pandas_s / cli_s:.2f}x   (goal: >= 2x)")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


def _child(raw: Path, out: Path) -> None:
    r = _ingest_once(raw, out)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": r["seconds"], "peak_mb": peak_mb}))


def _peak(raw: Path, out: Path) -> dict:
    res = subprocess.run(
        [sys.executable, __file__, "--child", str(raw), str(out)],
        check=True,
        capture_output=True,
        text=True,
    )
    data: dict = json.loads(res.stdout.strip().splitlines()[-1])
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=10_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()) / "cabbie-bench")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check the script runs")
    ap.add_argument(
        "--whole", action="store_true", help="only the whole-process comparison with pandas"
    )
    ap.add_argument("--cabspotting", type=Path, help="bench the SF taxis' text files instead")
    ap.add_argument("--child", nargs=2, type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--cab-child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(*args.child)
        return
    if args.cab_child:
        _cab_child(*args.cab_child)
        return
    if args.cabspotting:
        _bench_cabspotting(args.cabspotting, args.repeat, args.dir)
        return
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="cabbie-bench-smoke-") as tmp:
            _bench(SMOKE_FIXES, 1, Path(tmp), whole_only=args.whole)
    else:
        _bench(args.fixes, args.repeat, args.dir, whole_only=args.whole)


def _bench(n_fixes: int, repeat: int, work: Path, *, whole_only: bool = False) -> None:
    work.mkdir(parents=True, exist_ok=True)
    sizes = {"N": n_fixes} if whole_only else {"N/4": n_fixes // 4, "N": n_fixes}
    raws = {}
    for label, n in sizes.items():
        raw = work / f"fixes-{n}.parquet"
        if not raw.exists():
            t = time.perf_counter()
            write_sample(raw, n, seed=1)
            print(f"generated {n:,} fixes in {time.perf_counter() - t:.1f} s -> {raw}")
        raws[label] = raw

    raw, out = raws["N"], work / "run"
    if whole_only:
        _whole_process(raw, work, repeat)
        return
    ingest_s = min(_ingest_once(raw, out)["seconds"] for _ in range(repeat))
    base_s = min(_baseline_once(raw) for _ in range(repeat))
    m = Run(out).read_manifest()
    c = m["stages"]["clean"]
    print(
        f"\nfixes: {c['rows_in']:,}  kept: {c['rows_kept']:,}  trips: {c['trips']:,}  "
        f"moves: {c['moves']:,}"
    )
    print(f"clean-stage step timings (last run): {c['timings_s']}")
    print(
        f"ingest (Parquet -> ttm.npz + demos): {ingest_s:.2f} s = "
        f"{c['rows_in'] / ingest_s / 1e6:.2f} M fixes/s   (goal: >= 2 M fixes/s)"
    )
    print(
        f"baseline (DuckDB read + sort only):  {base_s:.2f} s = "
        f"{c['rows_in'] / base_s / 1e6:.2f} M fixes/s"
    )
    print(f"ratio ingest / baseline: {ingest_s / base_s:.2f}x")
    _whole_process(raw, work, repeat)

    peaks = {label: _peak(raws[label], work / f"run-{label.replace('/', '')}") for label in sizes}
    for label, p in peaks.items():
        print(f"peak RSS, ingest of {sizes[label]:>11,} fixes ({label}): {p['peak_mb']:7.0f} MB")
    ratio = peaks["N"]["peak_mb"] / peaks["N/4"]["peak_mb"]
    print(f"peak memory ratio N / (N/4): {ratio:.2f}x for 4x the fixes")
    points_mb = Run(out).points.stat().st_size / 1e6
    print(f"output points.parquet for N: {points_mb:.0f} MB")


def _cab_child(raw: Path, out: Path) -> None:
    """One whole ingest process of the Cabspotting files (for its time and peak memory)."""
    t = time.perf_counter()
    req = IngestRequest(
        "cabspotting", raw, out, bbox="sf", cfg=IngestConfig(tz="America/Los_Angeles")
    )
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu0 = usage.ru_utime + usage.ru_stime
    m = run_ingest(req, force=True)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    clean = m["stages"]["clean"]
    timings = clean.get("timings_s", {})
    print(
        json.dumps(
            {
                "seconds": time.perf_counter() - t,
                "cpu_s": usage.ru_utime + usage.ru_stime - cpu0,
                "peak_mb": usage.ru_maxrss / 1024,
                "rows": clean["rows_in"],
                # CPU seconds of decompressing and parsing on the reader's threads (the
                # stream), else the wall seconds of reading the input into ``src``
                "read_cpu_s": timings.get("read_cpu", float("nan")),
                "read_s": timings.get("read", float("nan")),
                "timings_s": timings,
            }
        )
    )


def _cab_baseline_once(raw: Path) -> tuple[float, int]:
    """Return (seconds, rows) of DuckDB alone reading the gzip text into typed columns."""
    con = connect()
    t = time.perf_counter()
    files = sorted(str(p) for p in raw.glob("*.txt*"))
    rows = con.sql(
        f"SELECT count(*), sum(t) FROM read_csv({files!r}, delim=' ', header=false, "
        "columns={'lat': 'DOUBLE', 'lon': 'DOUBLE', 'occ': 'INTEGER', 't': 'BIGINT'})"
    ).fetchall()[0]
    assert rows[0] > 0
    return time.perf_counter() - t, int(rows[0])


def _cab_process(raw: Path, out: Path) -> dict:
    """Run one ingest in a fresh process; add its wall time from start to exit (imports too)."""
    t = time.perf_counter()
    res = subprocess.run(
        [sys.executable, __file__, "--cab-child", str(raw), str(out)],
        check=True,
        capture_output=True,
        text=True,
    )
    data: dict = json.loads(res.stdout.strip().splitlines()[-1])
    data["process_s"] = time.perf_counter() - t
    return data


def _bench_cabspotting(raw: Path, repeat: int, work: Path) -> None:
    if not raw.is_dir():
        sys.exit(f"{raw}: not a directory of new_<cab>.txt[.gz] files")
    work.mkdir(parents=True, exist_ok=True)
    runs, bases = [], []
    for _ in range(repeat):  # interleaved, so both see the same load on this shared machine
        runs.append(_cab_process(raw, work / "sf"))
        bases.append(_cab_baseline_once(raw))
    best = min(runs, key=lambda r: r["seconds"])
    base = min(bases)
    rows = best["rows"]
    assert base[1] == rows, f"DuckDB read {base[1]:,} rows, the ingest {rows:,}"
    print(
        f"Cabspotting: {rows:,} fixes in {len(list(raw.glob('*.txt*')))} files (best of {repeat})"
    )
    print(
        f"ingest (text.gz -> run): {best['seconds']:.2f} s = "
        f"{rows / best['seconds'] / 1e6:.2f} M fixes/s (goal: >= 2.5 M fixes/s); "
        f"peak RSS {best['peak_mb']:.0f} MB"
    )
    print(
        f"  whole process, interpreter start and imports included: {best['process_s']:.2f} s "
        f"= {rows / best['process_s'] / 1e6:.2f} M fixes/s"
    )
    print(
        f"  CPU time of the ingest: {best['cpu_s']:.2f} s; of which decompress + parse (on the "
        f"reader's threads, beside the cleaning): {best['read_cpu_s']:.2f} s "
        f"({best['read_cpu_s'] / best['cpu_s']:.0%} of the CPU time, "
        f"{best['read_cpu_s'] / best['seconds']:.0%} of the ingest's wall time)"
    )
    print(f"  waiting for parsed files (wall): {best['read_s']:.2f} s")
    print(f"  clean-stage steps (s): {best['timings_s']}")
    print(f"baseline (DuckDB read_csv of the same files): {base[0]:.2f} s")
    print(f"ratio ingest / baseline: {best['seconds'] / base[0]:.2f}x")
    if len(runs) > 1:
        every = ", ".join(f"{r['seconds']:.2f}" for r in runs)
        print(f"  every ingest (s): {every}")


if __name__ == "__main__":
    main()
