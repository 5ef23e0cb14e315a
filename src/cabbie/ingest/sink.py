"""The background Parquet writer of the clean stage: ordered, bounded, atomic."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from cabbie.run import atomic_path, stamp


class ParquetSink:
    """A Parquet writer to a temporary file, renamed onto ``path`` when the block succeeds.

    Writes run on ``pool`` (one background thread, which sinks may share, so that each keeps
    its order): Arrow releases the GIL while encoding, so writing overlaps the next batch's
    numpy work on the second core. At most two writes are in flight per sink, which bounds memory.
    Text and dictionary columns are dictionary-encoded, floats byte-stream-split, 64-bit
    integers and times delta-encoded (the rejects' line and time columns: smaller and 20% less
    CPU than plain), all zstd.
    """

    def __init__(
        self,
        path: Path,
        sch: pa.Schema,
        pool: ThreadPoolExecutor,
        *,
        fingerprint: str = "",
        dictionary: tuple[str, ...] = (),
    ) -> None:
        """``fingerprint`` is recorded in the file (what made it; see ``cabbie.run.made_with``).

        ``dictionary``: text columns that arrive as dictionary arrays and are written as they
        are (Parquet stores them dictionary-encoded either way; decoding millions of repeated
        file names first cost seconds). The file then keeps no Arrow schema, so every reader
        sees the plain text of ``sch``.
        """
        self._meta = stamp(fingerprint) if fingerprint else {}
        text = pa.dictionary(pa.int32(), pa.string())
        fields = [f.with_type(text) if f.name in dictionary else f for f in sch]
        self.path, self._pool, self._plain = path, pool, bool(dictionary)
        self.schema = pa.schema(fields) if self._plain else sch.with_metadata(self._meta)
        self._ctx = atomic_path(path)
        self._pending: list[Future[None]] = []

    def __enter__(self) -> ParquetSink:
        tmp = self._ctx.__enter__()
        strings = [
            f.name
            for f in self.schema
            if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)
        ]
        encoding = {f.name: _encoding(f.type) for f in self.schema if _encoding(f.type)}
        self._writer = pq.ParquetWriter(
            tmp,
            self.schema,
            compression="zstd",
            use_dictionary=strings,
            column_encoding=encoding,
            store_schema=not self._plain,
        )
        return self

    def write(self, table: pa.Table) -> None:
        """Queue ``table`` (cast to the sink's schema) for writing; skip an empty one."""
        if not len(table):
            return
        table = table.select(self.schema.names).cast(self.schema)
        while len(self._pending) >= 2:
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(self._writer.write_table, table))

    def __exit__(self, *exc: object) -> None:
        try:
            for f in self._pending:
                f.result()
        finally:
            if self._plain and self._meta:  # without a stored schema, the schema's metadata
                self._writer.add_key_value_metadata(self._meta)  # is not written: add it
            self._writer.close()
            self._ctx.__exit__(*exc)  # type: ignore[arg-type]


def _encoding(typ: pa.DataType) -> str | None:
    """Return the Parquet encoding of a column of type ``typ`` (None: the writer's default)."""
    if pa.types.is_floating(typ):
        return "BYTE_STREAM_SPLIT"
    if pa.types.is_int64(typ) or pa.types.is_timestamp(typ):
        return "DELTA_BINARY_PACKED"
    return None
