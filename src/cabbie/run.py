"""The run directory: every artifact path (``Run``), atomic writes, the manifest, stage
fingerprints and the one split of days (``split.json``) that forecast, train and evaluate share.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cabbie.errors import CabbieError

MANIFEST = "manifest.json"
POINTS = "points.parquet"
REJECTS = "rejects.parquet"
TRIPS = "trips.parquet"
MOVES = "moves.parquet"
TTM = "ttm.npz"
DEMOS = "demos.parquet"
SPLIT = "split.json"
STAGE = "stage.json"
#: The key under which an artifact records the fingerprint of the stage that made it (Parquet
#: key-value metadata; an entry of an .npz), so a stage trusts only its own artifacts.
FINGERPRINT_KEY = "cabbie_fingerprint"
#: A name the user gives (forecast, model, preset) becomes a directory only if it matches this.
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class RunError(CabbieError):
    """A run directory that lacks what a command needs."""


class ArtifactError(RunError):
    """An artifact of a run that is missing, damaged or not what cabbie writes there."""


#: What reading a damaged or foreign file raises (each becomes an ArtifactError naming it).
READ_ERRORS = (
    OSError,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AttributeError,
    zipfile.BadZipFile,
    zlib.error,
    pa.ArrowException,
)


def damaged(path: Path, exc: BaseException, made_by: str) -> ArtifactError:
    """Return the one-line error for ``path``, which could not be read (``exc`` says why)."""
    why = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
    if "weights_only" in str(exc):  # torch's refusal, whose advice is to run the pickled code
        why = "it holds pickled Python objects, which cabbie never loads"
    return ArtifactError(f"{path}: damaged or not written by cabbie ({why}); re-run `{made_by}`")


def _missing(path: Path, made_by: str) -> ArtifactError:
    return ArtifactError(f"{path}: missing; run `{made_by}` first")


def read_npz(path: Path, keys: tuple[str, ...], *, made_by: str) -> dict[str, np.ndarray]:
    """Return the arrays ``keys`` of the .npz at ``path`` (no pickled objects accepted).

    ArtifactError naming the file if it is missing (``made_by``: the command that writes it),
    truncated, not an .npz, or lacks one of ``keys``.
    """
    path = Path(path)
    if not path.is_file():
        raise _missing(path, made_by)
    try:
        with np.load(path, allow_pickle=False) as z:
            lacking = [k for k in keys if k not in z.files]
            if lacking:
                raise KeyError(f"no {', '.join(lacking)}")
            return {k: z[k] for k in keys}
    except READ_ERRORS as exc:
        raise damaged(path, exc, made_by) from None


def read_json(path: Path, keys: tuple[str, ...] = (), *, made_by: str) -> dict[str, Any]:
    """Return the JSON object at ``path``, which must hold ``keys``; ArtifactError naming the file
    if it is missing (``made_by``: the command that writes it), damaged or another shape."""
    path = Path(path)
    if not path.is_file():
        raise _missing(path, made_by)
    try:
        data = json.loads(path.read_text())
        lacking = [k for k in keys if k not in data]
        if not isinstance(data, dict) or lacking:
            raise KeyError(f"no {', '.join(lacking) or 'object'}")
        return data
    except READ_ERRORS as exc:
        raise damaged(path, exc, made_by) from None


def read_parquet(
    path: Path,
    columns: list[str] | None = None,
    *,
    made_by: str = "cabbie ingest",
    filters: Any = None,
) -> pa.Table:
    """Return the table at ``path`` (only ``columns``, if given, each of which it must hold).

    ArtifactError naming the file if it is missing (``made_by``: the command that writes it),
    truncated, not Parquet, or lacks a column.
    """
    path = Path(path)
    if not path.is_file():
        raise _missing(path, made_by)
    try:
        have = set(pq.read_schema(path).names)
        lacking = [c for c in columns or [] if c not in have]
        if lacking:
            raise KeyError(f"no column {', '.join(lacking)}")
        return pq.read_table(path, columns=columns, filters=filters)
    except READ_ERRORS as exc:
        raise damaged(path, exc, made_by) from None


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


def write_parquet(table: pa.Table, path: Path, *, fingerprint: str | None = None) -> None:
    """Write ``table`` to ``path`` atomically, recording ``fingerprint`` in it if given."""
    if fingerprint is not None:
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), **stamp(fingerprint)}
        )
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def stamp(fp: str) -> dict[str, str]:
    """Return the Parquet key-value metadata that records fingerprint ``fp`` in an artifact."""
    return {FINGERPRINT_KEY: fp}


def made_with(path: Path) -> str | None:
    """Return the fingerprint recorded inside the artifact at ``path`` (Parquet or .npz); None if
    it is missing, unreadable or records none (then no stage may trust it)."""
    try:
        if Path(path).suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return str(z[FINGERPRINT_KEY]) if FINGERPRINT_KEY in z.files else None
        meta = pq.read_metadata(path).metadata or {}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, pa.ArrowException):
        return None
    fp = meta.get(FINGERPRINT_KEY.encode())
    return fp.decode() if fp is not None else None


#: zlib's level for .npz artifacts: 1 deflates a run's maps 5x faster than numpy's default (6)
#: for files 13% larger (a 14-day ttm.npz: 0.4 s against 2.0 s, 3.0 MB against 2.6 MB), and the
#: maps' write is the ingest's serial tail.
NPZ_LEVEL = 1


def write_npz(path: Path, **arrays: Any) -> None:
    """Write arrays to a compressed .npz atomically (what ``np.savez_compressed`` writes, at
    ``NPZ_LEVEL``; ``np.load`` reads it; never pickled)."""
    with (
        atomic_path(path) as tmp,
        zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=NPZ_LEVEL) as zf,
    ):
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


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
    except (OSError, UnicodeDecodeError) as exc:
        raise damaged(path, exc, "cabbie ingest") from None
    if not isinstance(data, dict) or not all(isinstance(data.get(k), dict) for k in _HEAD):
        raise ArtifactError(
            f"{path}: not a cabbie manifest (no {' or '.join(_HEAD)}); re-run `cabbie ingest`"
        )
    return data


#: What every manifest holds from its first write on.
_HEAD = ("config", "grid")


def fingerprint(settings: Any, *inputs: Path) -> str:
    """Return a short hash of ``settings`` (JSON-able) and the bytes of each input file.

    A stage whose recorded fingerprint equals this one was made from exactly these settings and
    inputs, so it may be skipped; anything else (a changed setting, a re-made input) redoes it.
    """
    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for path in inputs:
        h.update(str(Path(path).name).encode())
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class Split:
    """Day indices (into the maps' day axis) of each role, in time order.

    ``history`` days (the first ``m``) have no forecast target; ``fit`` days train every model,
    ``val`` days choose epochs and settings, ``test`` days are only ever scored.
    """

    fit: tuple[int, ...]
    val: tuple[int, ...]
    test: tuple[int, ...]
    m: int = 4

    @property
    def train(self) -> tuple[int, ...]:
        """Return fit + validation days (the training range)."""
        return tuple(sorted(self.fit + self.val))

    def role(self, day: int) -> str:
        """Return 'fit', 'val', 'test' or 'history' (a day with no forecast target)."""
        for name in ("fit", "val", "test"):
            if day in getattr(self, name):
                return name
        return "history"

    def roles(self, n_days: int) -> list[str]:
        """Return the role of each of the ``n_days`` days."""
        return [self.role(d) for d in range(n_days)]


#: Days of history each forecast sample sees (the paper's m); the split starts after them.
HISTORY_DAYS = 4


class SplitError(RunError):
    """Too few days for the requested history and split."""


def split_days(n_days: int, *, m: int = HISTORY_DAYS, n_test: int = 3, n_val: int = 2) -> Split:
    """Return the time-ordered split of the target days ``m .. n_days-1``.

    With 21 days and m = 4 that is 17 target days: 14 for training (as in the paper; the last 2
    held out for validation) and the last 3 for testing.
    """
    if m < 1:
        raise SplitError(f"history of m={m} days: need m >= 1")
    targets = list(range(m, n_days))
    if len(targets) < n_test + n_val + 1:
        raise SplitError(
            f"{n_days} days leave {len(targets)} target days after m={m} days of history; "
            f"need at least {n_test + n_val + 1} (test {n_test}, validation {n_val}, fit >= 1)"
        )
    test = targets[len(targets) - n_test :]
    train = targets[: len(targets) - n_test]
    return Split(
        fit=tuple(train[: len(train) - n_val]),
        val=tuple(train[len(train) - n_val :]),
        test=tuple(test),
        m=m,
    )


class Run:
    """A run directory: where every artifact lives, and the state shared between stages.

    Every module asks a ``Run`` for a path instead of spelling a file name, so the layout
    (docs/architecture.md, "Run layout") is written down once, here.
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Run({str(self.root)!r})"

    # ingest artifacts
    @property
    def manifest(self) -> Path:
        """Return the path of manifest.json."""
        return self.root / MANIFEST

    @property
    def points(self) -> Path:
        """Return the path of the cleaned fixes."""
        return self.root / POINTS

    @property
    def rejects(self) -> Path:
        """Return the path of the rejected rows."""
        return self.root / REJECTS

    @property
    def trips(self) -> Path:
        """Return the path of trips.parquet."""
        return self.root / TRIPS

    @property
    def moves(self) -> Path:
        """Return the path of moves.parquet."""
        return self.root / MOVES

    @property
    def ttm(self) -> Path:
        """Return the path of the GPS-built traverse-time maps."""
        return self.root / TTM

    @property
    def demos(self) -> Path:
        """Return the path of the demonstrations."""
        return self.root / DEMOS

    @property
    def split_path(self) -> Path:
        """Return the path of split.json."""
        return self.root / SPLIT

    # simulator truth
    @property
    def truth_dir(self) -> Path:
        """Return RUN/truth (what only a simulator knows)."""
        return self.root / "truth"

    @property
    def truth_ttm(self) -> Path:
        """Return the path of the true maps."""
        return self.truth_dir / TTM

    @property
    def truth_paths(self) -> Path:
        """Return the path of the cells each driver drove, with entry times."""
        return self.truth_dir / "paths.parquet"

    @property
    def truth_trips(self) -> Path:
        """Return the path of the simulator's trips."""
        return self.truth_dir / TRIPS

    @property
    def has_truth(self) -> bool:
        """Return whether the run holds true maps (a simulated city)."""
        return self.truth_ttm.exists()

    # road networks (cabbie roads, cabbie match)
    @property
    def roads_dir(self) -> Path:
        """Return RUN/roads (the road network, its map matching and edge maps)."""
        return self.root / "roads"

    @property
    def road_nodes(self) -> Path:
        """Return the path of the road network's nodes."""
        return self.roads_dir / "nodes.parquet"

    @property
    def road_edges(self) -> Path:
        """Return the path of the road network's edges."""
        return self.roads_dir / "edges.parquet"

    @property
    def road_turns(self) -> Path:
        """Return the path of the turns the road network allows (SUMO's connections; absent:
        every turn at a junction allowed)."""
        return self.roads_dir / "turns.parquet"

    @property
    def traversals(self) -> Path:
        """Return the path of the map-matched edge traversals of every trip."""
        return self.roads_dir / "traversals.parquet"

    @property
    def match_rejects(self) -> Path:
        """Return the path of the trips map matching rejected, with the reason."""
        return self.roads_dir / "match_rejects.parquet"

    @property
    def match_dir(self) -> Path:
        """Return RUN/roads/match (the matching stage's stage.json and matcher cache)."""
        return self.roads_dir / "match"

    @property
    def etm(self) -> Path:
        """Return the path of the GPS-built edge traverse-time maps [day, slot, edge]."""
        return self.roads_dir / "etm.npz"

    @property
    def edge_demos(self) -> Path:
        """Return the path of the edge-level demonstrations."""
        return self.roads_dir / "demos.parquet"

    @property
    def truth_routes(self) -> Path:
        """Return the path of each simulated fare's true edge sequence."""
        return self.truth_dir / "routes.parquet"

    @property
    def truth_etm(self) -> Path:
        """Return the path of the true edge maps [day, slot, edge] (a simulator's)."""
        return self.truth_dir / "etm.npz"

    @property
    def road_forecast_root(self) -> Path:
        """Return RUN/roads/forecast (edge forecasts: one folder per forecaster)."""
        return self.roads_dir / "forecast"

    def road_forecast_npz(self, model: str) -> Path:
        """Return the path of an edge forecast's predictions [day, slot, edge]."""
        return self.forecast_npz(model, "roads")

    @property
    def road_models_root(self) -> Path:
        """Return RUN/roads/models (the learned routers on roads: one folder per model)."""
        return self.roads_dir / "models"

    @property
    def road_report_dir(self) -> Path:
        """Return RUN/roads/report (``cabbie evaluate --network roads``)."""
        return self.roads_dir / "report"

    # later stages
    @property
    def forecast_root(self) -> Path:
        """Return RUN/forecast (one folder per forecaster, plus table.md)."""
        return self.root / "forecast"

    def forecast_root_of(self, network: str) -> Path:
        """Return the forecasts' folder of ``network``: RUN/forecast (grid) or
        RUN/roads/forecast (roads)."""
        if network == "grid":
            return self.forecast_root
        if network == "roads":
            return self.road_forecast_root
        raise RunError(f"--network {network!r}: choose grid or roads")

    def forecast_dir(self, model: str, network: str = "grid") -> Path:
        """Return RUN/forecast/<model>, or RUN/roads/forecast/<model> for ``network`` roads
        (``model`` must be a plain name, never a path)."""
        return self.forecast_root_of(network) / safe_name(model, "forecast")

    def forecast_npz(self, model: str, network: str = "grid") -> Path:
        """Return the path of a forecast's predictions (on the grid or the roads)."""
        return self.forecast_dir(model, network) / "forecast.npz"

    def maps_of(self, network: str) -> Path:
        """Return the maps a forecast of ``network`` reads: RUN/ttm.npz or RUN/roads/etm.npz."""
        return self.etm if network == "roads" else self.ttm

    def truth_maps_of(self, network: str) -> Path:
        """Return the simulator's true maps of ``network``: RUN/truth/ttm.npz or etm.npz."""
        return self.truth_etm if network == "roads" else self.truth_ttm

    @property
    def vin_root(self) -> Path:
        """Return RUN/vin (one folder per trained VIN)."""
        return self.root / "vin"

    def vin_dir(self, name: str) -> Path:
        """Return RUN/vin/<name>."""
        return self.vin_root / safe_name(name, "model")

    @property
    def report_dir(self) -> Path:
        """Return RUN/report."""
        return self.root / "report"

    @property
    def results(self) -> Path:
        """Return RUN/report/results.json (every number of the evaluation)."""
        return self.report_dir / "results.json"

    def read_results(self) -> dict[str, Any]:
        """Return the evaluation's results.json, or raise RunError if there is none."""
        try:
            data: dict[str, Any] = json.loads(self.results.read_text())
        except FileNotFoundError:
            raise RunError(f"{self.results}: missing; run `cabbie evaluate` first") from None
        except json.JSONDecodeError as exc:
            raise RunError(f"{self.results}: line {exc.lineno}: not valid JSON") from exc
        return data

    def external_dir(self, name: str) -> Path:
        """Return RUN/external/<name> (trips of other fixes, ingested with this run's settings)."""
        return self.root / "external" / safe_name(name, "external input")

    def read_manifest(self) -> dict[str, Any]:
        """Return the manifest, or raise RunError if the directory holds no run."""
        return read_manifest(self.root)

    # the split of days, shared by every stage
    def split(self, n_days: int, *, m: int = HISTORY_DAYS) -> Split:
        """Return the run's split of days: read split.json, or make and write it the first time.

        A later call with another ``m`` or day count is a different experiment on the same run
        and raises ``RunError`` instead of silently mixing splits.
        """
        want = split_days(n_days, m=m)
        path = self.split_path
        if path.exists():
            have = read_split(path, n_days)
            if have != want:
                raise RunError(
                    f"{path} holds another split (m={have.m}, test days {list(have.test)}) than "
                    f"asked for (m={m}, {n_days} days); use a new run directory"
                )
            return have
        write_json(path, {"n_days": n_days, **asdict(want)})
        return want

    # stage fingerprints
    def stage_done(self, folder: Path, fp: str) -> bool:
        """Return whether ``folder``'s stage.json records a completed stage with fingerprint fp."""
        path = folder / STAGE
        if not path.exists():
            return False
        try:
            return bool(json.loads(path.read_text()).get("fingerprint") == fp)
        except json.JSONDecodeError:
            return False

    def mark_done(self, folder: Path, fp: str, **info: Any) -> None:
        """Record in ``folder``/stage.json that its stage finished with fingerprint ``fp``."""
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / STAGE, {"fingerprint": fp, **info})

    def clear_done(self, folder: Path) -> None:
        """Forget that ``folder``'s stage finished (called before a stage starts to redo it)."""
        (folder / STAGE).unlink(missing_ok=True)


def safe_name(name: str, what: str) -> str:
    """Return ``name`` if it can be a directory name inside a run; else raise RunError."""
    if not _SAFE_NAME.fullmatch(name) or name in {".", ".."}:
        raise RunError(f"{what} name {name!r}: use letters, digits, '-', '_' or '.' only")
    return name


def read_split(path: Path, n_days: int | None = None) -> Split:
    """Return the split recorded in ``path`` (split.json); with ``n_days`` (the maps' days),
    RunError unless it is a split of exactly that many days (a split.json left by another
    command's run must not index these maps)."""
    try:
        d = json.loads(Path(path).read_text())
        split = Split(
            fit=tuple(int(x) for x in d["fit"]),
            val=tuple(int(x) for x in d["val"]),
            test=tuple(int(x) for x in d["test"]),
            m=int(d["m"]),
        )
        recorded = int(d.get("n_days", -1))
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{path}: not a split file ({exc})") from None
    days = (*split.fit, *split.val, *split.test)
    if n_days is not None and (
        recorded not in (-1, n_days) or any(not 0 <= i < n_days for i in days)
    ):
        raise RunError(
            f"{path}: a split of {recorded if recorded >= 0 else max(days) + 1} days, but the "
            f"run's maps have {n_days}: it was made for other maps; use a new run directory"
        )
    return split


#: RUN/.cabbie-run.json: which command made the run, with which settings (``claim_run``).
RUN_KIND = ".cabbie-run.json"
#: What each kind of run is made by (for the messages).
MADE_BY = {
    "city": "cabbie simulate city",
    "sumo": "cabbie simulate sumo",
    "ingest": "cabbie ingest",
}


def run_kind(root: Path) -> tuple[str | None, str | None]:
    """Return (kind, fingerprint) of the run at ``root``: from its RUN/.cabbie-run.json, or
    for a run made before that file, from what it holds (the fingerprint None where it records
    none); (None, None) for a missing or empty directory, ("other", None) for one cabbie did
    not make."""
    if not root.is_dir():
        return None, None
    try:
        d = json.loads((root / RUN_KIND).read_text())
        return str(d["kind"]), (str(d["fingerprint"]) if d.get("fingerprint") else None)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if (root / "sumo").is_dir():  # the settings are those its net was built with
        return "sumo", _recorded(root / "sumo" / "net" / STAGE, lambda d: d["fingerprint"])
    if (root / "truth" / "city.npz").exists():  # those of its scenario, as claim_run hashes them
        return "city", _recorded(
            root / "truth" / "scenario.json", lambda d: fingerprint({"city": d["config"]})
        )
    if (root / MANIFEST).exists():
        return "ingest", None
    left = [p for p in root.iterdir() if p.name not in (".duckdb_tmp", RUN_KIND)]
    return ("other", None) if left else (None, None)


def _recorded(path: Path, read: Any) -> str | None:
    """Return ``read(the JSON at path)`` as a string; None where it cannot be read."""
    try:
        return str(read(json.loads(path.read_text())))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def claim_run(root: Path, kind: str, fp: str | None, *, force: bool = False) -> None:
    """Make ``root`` a run of ``kind`` (made with settings fingerprint ``fp``), or refuse.

    A command never overwrites another command's run: a non-empty run of another kind, or of
    this kind made with other settings (both ``fp`` known and different), is refused with a
    RunError unless ``force``; then it is emptied first (``ingest``: its stages are redone
    instead, since its input may live inside the run). A file is always refused, and so is a
    directory cabbie did not make, except by ``ingest``.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise RunError(f"--out {root}: a file, not a run directory")
    have, have_fp = run_kind(root)
    if have == "other" and kind != "ingest":  # ingest may write next to its input, as always
        raise RunError(f"--out {root}: not empty and not a cabbie run; choose a new directory")
    made_by = MADE_BY.get(have or "")
    other = made_by is not None and (have != kind or bool(fp and have_fp and fp != have_fp))
    if other and not force:
        what = "made with other settings" if have == kind else f"made by `{made_by}`"
        raise RunError(
            f"--out {root}: a run {what}; writing `{MADE_BY[kind]}` over it would mix the two "
            "(use a new directory, or --force to replace it)"
        )
    if kind == "ingest":  # its run is known by its manifest; it writes nothing before reading
        return
    if other:
        for p in root.iterdir():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    root.mkdir(parents=True, exist_ok=True)
    write_json(root / RUN_KIND, {"kind": kind, "fingerprint": fp})
