"""The run directory: artifact names, atomic writes, the manifest."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

MANIFEST = "manifest.json"
POINTS = "points.parquet"
REJECTS = "rejects.parquet"
TRIPS = "trips.parquet"
MOVES = "moves.parquet"
TTM = "ttm.npz"
DEMOS = "demos.parquet"


class RunError(ValueError):
    """A run directory that lacks what a command needs."""


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path``; rename it onto ``path`` only if the block succeeds.

    An interrupted stage leaves a ``.tmp`` file, never a half-written artifact under the real name.
    """
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_parquet(table: pa.Table, path: Path) -> None:
    """Write ``table`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def write_npz(path: Path, **arrays: Any) -> None:
    """Write arrays to a compressed .npz atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")


def read_manifest(run: Path) -> dict[str, Any]:
    """Return the run's manifest, or raise RunError if the directory holds no run."""
    path = Path(run) / MANIFEST
    if not path.exists():
        raise RunError(
            f"{run}: no {MANIFEST}; is this a run directory? (create one with "
            "`cabbie ingest ... --out RUN`)"
        )
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
    return data
