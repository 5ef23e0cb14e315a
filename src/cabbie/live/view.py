"""The live knowledge that routes read, published by the process that ingests for other processes.

``cabbie serve --live --workers N`` answers routes in worker processes apart from the one that
applies the fleet's batches (``serve.workers``). What a route for now reads of the live state
is small: the maps of the live days (per slot, the sum and count of the traverse times), the
moves of the "last 5 minutes" map (committed and open trips'), the newest fix, the batches
applied; and the forecasts made from them at slot boundaries. The ingest process writes these,
and only these, to RUN/live/view.npz (``write_view``: a temporary file renamed over the old
one, so a reader sees a whole view or the previous one; not fsynced: it is remade from the
durable state at every start), each with a generation one higher than the last.

A worker reads it back (``read_view``) into a :class:`~cabbie.live.state.LiveState` that holds
the maps part only (no pending fixes: it is never applied to), so the worker's routes are made
by the same code, on the same arrays, as the ingest process's own would be.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.live.state import LiveState

#: The view's file name in RUN/live/.
VIEW_NAME = "view.npz"
_PARTS = ("day", "key", "ns", "exit_t")
_MOVES = ("recent", "provisional")


class ViewError(CabbieError):
    """A view file that cannot be read (not written by this version of cabbie, or damaged)."""


@dataclass(frozen=True)
class View:
    """A published view: the maps-only live state, the forecasts made, its generation."""

    state: LiveState
    forecasts: dict[tuple[date, int], dict[str, np.ndarray]]
    generation: int


def view_arrays(
    state: LiveState,
    forecasts: dict[tuple[date, int], dict[str, np.ndarray]],
    generation: int,
) -> dict[str, np.ndarray]:
    """Return what routes read of ``state`` and the forecasts made from it, as named arrays
    (copies: the state goes on changing once they are made)."""
    days = sorted(state.sums)
    out: dict[str, np.ndarray] = {
        "days": np.array(days, np.int64),
        "sums": np.array([state.sums[d] for d in days], np.int64).reshape(-1, state.size),
        "counts": np.array([state.counts[d] for d in days], np.int32).reshape(-1, state.size),
    }
    for name in _MOVES:
        m = getattr(state, name)
        for part in _PARTS:
            out[f"{name}_{part}"] = np.array(getattr(m, part))
    keys = []
    for i, ((day, slot), preds) in enumerate(sorted(forecasts.items())):
        for model, pred in sorted(preds.items()):
            keys.append({"day": day.isoformat(), "slot": slot, "model": model, "i": i})
            out[f"forecast_{len(keys) - 1}"] = np.asarray(pred)
    scalars = {
        "generation": generation,
        "watermark": float(state.watermark),
        "batches": state.batches,
        "shape": list(state.shape),
        "forecasts": keys,
    }
    out["scalars"] = np.frombuffer(json.dumps(scalars).encode(), np.uint8)
    return out


def write_view(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a view atomically for readers on this machine (a temporary file, renamed)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, path)


def read_view(path: Path, grid: Grid, cfg: IngestConfig) -> View:
    """Return the view at ``path``; ViewError naming the file if it cannot be read or was
    made for other maps."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        scalars = json.loads(bytes(arrays["scalars"]).decode())
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise ViewError(f"{path}: not a live view ({type(exc).__name__}: {exc})") from None
    st = LiveState(grid, cfg)
    if tuple(scalars["shape"]) != st.shape:
        raise ViewError(f"{path}: the view's maps are {scalars['shape']}, this run's {st.shape}")
    for d, s, c in zip(arrays["days"].tolist(), arrays["sums"], arrays["counts"], strict=True):
        st.sums[int(d)], st.counts[int(d)] = s, c
    for name in _MOVES:
        moves = {p: arrays[f"{name}_{p}"] for p in _PARTS}
        setattr(st, name, replace(getattr(st, name), **moves))
    st.watermark = float(scalars["watermark"])
    st.batches = int(scalars["batches"])
    forecasts: dict[tuple[date, int], dict[str, np.ndarray]] = {}
    for j, key in enumerate(scalars["forecasts"]):
        k = (date.fromisoformat(key["day"]), int(key["slot"]))
        forecasts.setdefault(k, {})[key["model"]] = arrays[f"forecast_{j}"]
    return View(st, forecasts, int(scalars["generation"]))


def view_stamp(path: Path) -> Any:
    """Return what tells a new view from the one read (None: no view yet)."""
    try:
        s = path.stat()
    except FileNotFoundError:
        return None
    return (s.st_ino, s.st_mtime_ns, s.st_size)


__all__ = ["VIEW_NAME", "View", "ViewError", "read_view", "view_arrays", "view_stamp", "write_view"]
