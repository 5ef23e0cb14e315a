"""RUN/live/: the durable live state, a journal of the batches applied.

A batch is written to RUN/live/journal/<seq>.arrow (Arrow IPC: the batch's columns, its id and
receipt time in the schema's metadata) before it is applied, and its answer is sent after: a
temporary file, fsync, rename, fsync of the folder (``run.atomic_path``'s rule), so a file in
the journal is a whole batch, and a SIGKILL leaves either the batch or nothing. The state is a
function of the batches in order (:class:`cabbie.live.state.LiveState`), so a restart stands
where it stood: no fix lost (an answered batch is in the journal; one that was not answered is
sent again by its client) and none counted twice (a batch id in the journal is applied once: a
retry gets the first answer again).

Every so many batches the state is written whole to RUN/live/snapshot.npz (its arrays, the
answers by batch id, the last journal entry it holds; atomic and durable as an entry), then
the entries it holds are deleted: a restart reads the snapshot and applies only the journal's
tail. A SIGKILL between the two leaves entries the snapshot holds, which a start skips.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from cabbie.errors import CabbieError
from cabbie.live.fixes import FixBatch, from_table
from cabbie.run import atomic_path

#: The most characters of a batch id.
MAX_BATCH_ID = 128


class JournalError(CabbieError):
    """A journal file that cannot be read (not written by cabbie, damaged by hand)."""


class Journal:
    """The batches of RUN/live/journal in the order they were applied."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.dir = self.root / "journal"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.snapshot_path = self.root / "snapshot.npz"
        self.held = self._snapshot_seq()  # the last entry the snapshot holds (0: none)
        self.next = 1 + max((int(p.stem) for p in self._files()), default=self.held)

    def _files(self) -> list[Path]:
        return sorted(p for p in self.dir.glob("*.arrow") if p.stem.isdigit())

    def append(self, batch_id: str, batch: FixBatch, received_at: float) -> Path:
        """Write a batch as the journal's next entry (atomic, durable); return its path."""
        table = batch.to_arrow()
        meta = {"batch_id": batch_id, "received_at": repr(received_at)}
        table = table.replace_schema_metadata({"cabbie": json.dumps(meta)})
        path = self.dir / f"{self.next:010d}.arrow"
        with atomic_path(path) as tmp:
            with pa.OSFile(str(tmp), "wb") as f, ipc.new_file(f, table.schema) as w:
                w.write_table(table)
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        _sync_dir(self.dir)
        self.next += 1
        return path

    def entries(self) -> Iterator[tuple[str, FixBatch, float]]:
        """Yield (batch id, batch, receipt time) of every entry the snapshot does not hold,
        in order."""
        for path in self._files():
            if int(path.stem) <= self.held:
                continue
            try:
                with pa.memory_map(str(path)) as src:
                    table = ipc.open_file(src).read_all()
                meta = json.loads((table.schema.metadata or {})[b"cabbie"])
                yield (
                    str(meta["batch_id"]),
                    from_table(table, str(path)),
                    float(meta["received_at"]),
                )
            except (pa.ArrowInvalid, KeyError, ValueError, OSError) as exc:
                raise JournalError(
                    f"{path}: not a journal entry cabbie wrote ({type(exc).__name__}); move "
                    "RUN/live away to start the live state afresh"
                ) from None

    # --- the snapshot ----------------------------------------------------------------------

    def write_snapshot(self, arrays: dict[str, np.ndarray], answers: dict[str, Any]) -> None:
        """Write the state after the journal's last entry (atomic, durable), then delete the
        entries it holds."""
        upto = self.next - 1
        meta = json.dumps({"held": upto, "answers": answers}).encode()
        payload: dict[str, Any] = {**arrays, "journal": np.frombuffer(meta, np.uint8)}
        with atomic_path(self.snapshot_path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **payload)
            f.flush()
            os.fsync(f.fileno())
        _sync_dir(self.root)
        self.held = upto
        for path in self._files():
            if int(path.stem) <= upto:
                path.unlink()

    def read_snapshot(self) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """Return (the state's arrays, the answers by batch id) of the snapshot, or None."""
        if not self.snapshot_path.exists():
            return None
        try:
            with np.load(self.snapshot_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(bytes(arrays.pop("journal")).decode())
            return arrays, dict(meta["answers"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise JournalError(self._damaged(self.snapshot_path, exc)) from None

    def _snapshot_seq(self) -> int:
        if not self.snapshot_path.exists():
            return 0
        try:
            with np.load(self.snapshot_path, allow_pickle=False) as z:
                return int(json.loads(bytes(z["journal"]).decode())["held"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise JournalError(self._damaged(self.snapshot_path, exc)) from None

    @staticmethod
    def _damaged(path: Path, exc: Exception) -> str:
        return (
            f"{path}: not a live snapshot cabbie wrote ({type(exc).__name__}); move RUN/live "
            "away to start the live state afresh"
        )


def _sync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = ["MAX_BATCH_ID", "Journal", "JournalError"]
