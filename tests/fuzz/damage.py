"""Damaged run artifacts and the commands that read them (shared by the tests and the survey).

Version-agnostic on purpose: ``survey.py`` runs the same cases against an old checkout.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbage(path: Path) -> None:
    size = max(path.stat().st_size, 64)
    path.write_bytes(np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8).tobytes())


def _foreign(path: Path) -> None:
    """A well-formed file of the right kind with none of the content cabbie wrote."""
    if path.suffix == ".parquet":
        pq.write_table(pa.table({"x": [1, 2, 3]}), path)
    elif path.suffix == ".npz":
        np.savez(path, x=np.arange(3))
    elif path.suffix == ".json":
        path.write_text(json.dumps([1, 2, 3]))
    else:
        path.write_bytes(b"PK\x03\x04 not really")


#: How an artifact is damaged: each takes the file's path and changes it in place.
DAMAGES: dict[str, Callable[[Path], None]] = {
    "missing": lambda p: p.unlink(),
    "empty": lambda p: p.write_bytes(b""),
    "truncated": _truncate,
    "garbage": _garbage,
    "foreign": _foreign,
}

#: The files each command reads (relative to the run).
_MODELS = ["forecast/ha/forecast.npz", "vin/ha-vin/model.pt", "vin/ha-vin/config.json"]
_MAXENT = ["maxent/maxent-irl/weights.npz", "maxent/maxent-irl/config.json"]
_TRUTH = ["truth/ttm.npz", "truth/trips.parquet", "truth/paths.parquet"]
_INGEST = ["ttm.npz", "trips.parquet", "moves.parquet", "demos.parquet", "split.json"]
_FAST = ["--preset", "fast"]
_TRAIN = ["ttm.npz", "trips.parquet", "demos.parquet", "split.json"]

#: Each command, its arguments (RUN stands for the run directory) and the artifacts it reads.
COMMANDS: dict[str, tuple[list[str], list[str]]] = {
    "info": (["info", "RUN"], ["manifest.json"]),
    "forecast": (
        ["forecast", "--run", "RUN", "--model", "ha"],
        ["ttm.npz", "split.json", "truth/ttm.npz"],
    ),
    "train": (
        ["train", "--run", "RUN", "--model", "double", "--forecast", "ha", "--epochs", "1", *_FAST],
        [*_TRAIN, "forecast/ha/forecast.npz"],
    ),
    "maxent": (["maxent", "--run", "RUN", "--epochs", "1"], _TRAIN),
    "evaluate": (
        ["evaluate", "--run", "RUN", "--max-cases", "10"],
        [*_INGEST, *_TRUTH, *_MODELS, *_MAXENT],
    ),
}

#: Steps that make a base run every command can read (a 6x6 city of 11 days, tiny models).
_CITY = ["--grid", "6x6", "--days", "11", "--trips-per-day", "60", "--no-report"]
BUILD = [
    ["simulate", "city", "--out", "RUN", *_CITY],
    COMMANDS["forecast"][0],
    COMMANDS["train"][0],
    COMMANDS["maxent"][0],
]


#: Files a run may lack (a command then makes them, or does without): missing is no damage.
OPTIONAL = {"split.json", *_TRUTH, "maxent/maxent-irl/weights.npz"}


def args_for(args: list[str], run: Path) -> list[str]:
    """Return ``args`` with RUN replaced by the run directory."""
    return [str(run) if a == "RUN" else a for a in args]


def damaged_copy(base: Path, out: Path, artifact: str, damage: str) -> Path | None:
    """Copy the run ``base`` to ``out`` with ``artifact`` damaged; None if base lacks it."""
    if not (base / artifact).exists():
        return None
    shutil.copytree(base, out)
    DAMAGES[damage](out / artifact)
    return out


def outcome(exit_code: int, output: str, exception: BaseException | None, artifact: str) -> str:
    """Return 'ok' (exit 0), 'crash' (a traceback), 'clear' (exit 2, one error line naming the
    file) or 'unclear' (any other refusal)."""
    if exit_code == 0:
        return "ok"
    if exception is not None and not isinstance(exception, SystemExit):
        return "crash"
    errors = [line for line in output.splitlines() if line.startswith("error:")]
    parts = Path(artifact).parts  # the file, or a folder that should hold it
    named = len(errors) == 1 and any(p in errors[0] for p in parts)
    return "clear" if exit_code == 2 and named and "Traceback" not in output else "unclear"
