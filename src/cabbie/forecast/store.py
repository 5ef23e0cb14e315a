"""Saving and loading fitted forecasters without running code from the files.

A model folder holds ``model.json`` (the forecaster's settings), ``model.npz`` (plain arrays:
the scaler and, for the GP, its training inputs and weights) and, for the neural models,
``model.pt`` (a ``state_dict``). Checkpoints hold tensors, numbers, strings, lists and dicts only.
Nothing is unpickled: ``np.load`` refuses object arrays and ``torch.load`` runs with
``weights_only=True``, so a crafted file is refused with a :class:`CheckpointError` naming it.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cabbie.errors import CabbieError
from cabbie.run import atomic_path, write_json, write_npz

CONFIG = "model.json"
ARRAYS = "model.npz"
WEIGHTS = "model.pt"
#: What a damaged or hostile file raises while it is read (each becomes a CheckpointError).
READ_ERRORS = (
    pickle.UnpicklingError,
    zipfile.BadZipFile,
    EOFError,
    OSError,
    RuntimeError,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    AttributeError,
)


class CheckpointError(CabbieError):
    """A saved model or checkpoint that cannot be read safely (damaged, foreign or crafted)."""


def refused(path: Path, exc: BaseException) -> CheckpointError:
    """Return the error for ``path``, which could not be read (``exc`` says why)."""
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return CheckpointError(f"{path}: not a model file cabbie can load safely ({first[:200]})")


def save_torch(path: Path, obj: dict[str, Any]) -> None:
    """Write ``obj`` (tensors, numbers, strings, lists, dicts) to ``path`` atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_torch(path: Path, keys: tuple[str, ...]) -> dict[str, Any]:
    """Return the dict saved at ``path``, read with ``weights_only=True``; it must hold ``keys``."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except READ_ERRORS as exc:
        raise refused(path, exc) from exc
    return _with_keys(path, obj, keys)


def save_model(folder: Path, config: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write a fitted forecaster's settings (JSON) and arrays (.npz) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    write_npz(folder / ARRAYS, **arrays)
    write_json(folder / CONFIG, config)


def read_config(folder: Path, keys: tuple[str, ...] = ("name",)) -> dict[str, Any]:
    """Return the settings a forecaster saved in ``folder``; they must hold ``keys``."""
    path = folder / CONFIG
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise refused(path, exc) from exc
    return _with_keys(path, obj, keys)


def read_arrays(folder: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Return the arrays a forecaster saved in ``folder`` (no pickled objects accepted)."""
    path = folder / ARRAYS
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in keys}
    except READ_ERRORS as exc:
        raise refused(path, exc) from exc


def _with_keys(path: Path, obj: Any, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a model file (holds {type(obj).__name__}, not a dict)")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise CheckpointError(f"{path}: not a model file (no {', '.join(missing)})")
    return obj
