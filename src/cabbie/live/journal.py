"""RUN/live/: the durable live state, a journal of the batches applied.

A batch is written to RUN/live/journal/<seq>.arrow (Arrow IPC: the batch's columns, its id and
receipt time in the schema's metadata) before it is applied, and its answer is sent after: a
temporary file, fsync, rename, fsync of the folder (``run.atomic_path``'s rule), so a file in
the journal is a whole batch, and a SIGKILL leaves either the batch or nothing. The state is a
function of the batches in order (:class:`cabbie.live.state.LiveState`), so a restart applies
the journal again and stands where it stood: no fix lost (an answered batch is in the journal;
one that was not answered is sent again by its client) and none counted twice (a batch id in
the journal is applied once: a retry gets the first answer again).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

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
        self.next = 1 + max((int(p.stem) for p in self._files()), default=0)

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
        """Yield (batch id, batch, receipt time) of every entry, in order."""
        for path in self._files():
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


def _sync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


__all__ = ["MAX_BATCH_ID", "Journal", "JournalError"]
