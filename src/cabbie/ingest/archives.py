"""Text inputs in their containers: files, directory trees, zips, tars and gzip, read safely.

:func:`text_files` yields ``(name, bytes)`` for every text file of an input: a file, a directory
(searched recursively), a ``.zip`` or a ``.tar`` / ``.tar.gz`` / ``.tgz`` archive; a file or
member whose name ends in ``.gz`` is decompressed. Compressed content is streamed and refused
beyond :data:`MAX_MEMBER_BYTES` expanded or :data:`MAX_RATIO` times its compressed size (a zip
or gzip bomb), checked on the bytes actually produced, not on sizes a header claims.
"""

from __future__ import annotations

import tarfile
import zipfile
import zlib
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import IO, NamedTuple, cast

from isal import isal_zlib

from cabbie.ingest.schema import InputError

#: Bombs: a member is refused when it expands beyond this many bytes...
MAX_MEMBER_BYTES = 2 * 1024**3
#: ... or, once past RATIO_MIN_BYTES, beyond this many times its compressed size
#: (text GPS logs compress about 4-20x; a run of one repeated byte, about 1000x).
MAX_RATIO = 200
RATIO_MIN_BYTES = 1024**2
CHUNK = 1024**2
_ISAL_ERROR = cast("type[Exception]", isal_zlib.error)  # its stub calls it an instance
TAR_SUFFIXES = (".tar", ".tar.gz", ".tgz")


def text_files(paths: list[Path], suffixes: tuple[str, ...]) -> Iterator[tuple[str, bytes]]:
    """Yield (name, content) of each file at ``paths`` whose name ends in one of ``suffixes``.

    A path given as a file is read whatever its name; inside directories and archives only the
    names with those suffixes are. Names of members are ``archive!member``.
    """
    for item in stored(paths, suffixes):
        yield item.name, expand(item.name, item.read())


class Stored(NamedTuple):
    """One input file as stored: its name, its stored size and how to read its bytes."""

    name: str
    size: int
    read: Callable[[], bytes]  # the stored bytes (a .gz still compressed)


def stored(paths: list[Path], suffixes: tuple[str, ...]) -> Iterator[Stored]:
    """Yield the files of :func:`text_files`, unread where they are plain files.

    A plain file is read when its ``read`` is called (a reader may do that, and ``expand``, on
    several threads at once: file reads and ISA-L release the GIL), so a directory of many
    files is never held whole; members of a zip or tar are read here, in archive order.
    """
    for path in paths:
        yield from _one_path(path, suffixes)


def expand(name: str, data: bytes) -> bytes:
    """Return the text of a stored file: ``data`` gunzipped if ``name`` ends in ``.gz``."""
    return gunzip(name, data) if name.endswith(".gz") else data


def _one_path(path: Path, suffixes: tuple[str, ...]) -> Iterator[Stored]:
    wanted = " or ".join(f"*{s}" for s in suffixes)
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.name.endswith(suffixes) and p.is_file())
        if not files:
            raise InputError(f"{path}: no {wanted} files in this directory")
        for p in files:
            yield _plain(p)
    elif path.name.endswith(TAR_SUFFIXES):
        yield from _held(_tar_members(path, suffixes, wanted))
    elif zipfile.is_zipfile(path):
        yield from _held(_zip_members(path, suffixes, wanted))
    else:
        yield _plain(path)


def _plain(p: Path) -> Stored:
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from exc
    return Stored(str(p), size, partial(_read_bytes, p))


def _held(members: Iterator[tuple[str, bytes]]) -> Iterator[Stored]:
    for name, data in members:
        yield Stored(name, len(data), partial(bytes, data))  # bytes(b) returns b itself


def _zip_members(path: Path, suffixes: tuple[str, ...], wanted: str) -> Iterator[tuple[str, bytes]]:
    try:
        with zipfile.ZipFile(path) as zf:
            infos = sorted(
                (i for i in zf.infolist() if i.filename.endswith(suffixes) and not i.is_dir()),
                key=lambda i: i.filename,
            )
            if not infos:
                raise InputError(f"{path}: no {wanted} files in this zip")
            for info in infos:
                name = f"{path}!{info.filename}"
                check_size(name, info.compress_size, info.file_size)
                with zf.open(info) as fh:
                    data = _read_stream(name, fh, info.compress_size)
                yield name, data
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read zip ({exc})") from exc


def _tar_members(path: Path, suffixes: tuple[str, ...], wanted: str) -> Iterator[tuple[str, bytes]]:
    # Read as a stream in archive order (a compressed tar cannot seek back cheaply), then sort.
    found: list[tuple[str, bytes]] = []
    try:
        with tarfile.open(path, "r|*") as tf:
            for m in tf:
                if not (m.isfile() and m.name.endswith(suffixes)):
                    continue
                name = f"{path}!{m.name}"
                fh = tf.extractfile(m)
                if fh is None:  # pragma: no cover - isfile() members always have content
                    continue
                found.append((name, _read_stream(name, fh, max(path.stat().st_size, 1))))
    except (tarfile.TarError, OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read tar archive ({exc})") from exc
    if not found:
        raise InputError(f"{path}: no {wanted} files in this archive")
    yield from sorted(found)


def _read_stream(name: str, fh: IO[bytes], compressed: int) -> bytes:
    """Return a stream's bytes, read in chunks and checked against the bomb limits as they come."""
    chunks, total = [], 0
    while chunk := fh.read(CHUNK):
        total += len(chunk)
        check_size(name, compressed, total)
        chunks.append(chunk)
    return b"".join(chunks)


def gunzip(name: str, data: bytes) -> bytes:
    """Return the decompressed content of gzip ``data`` (every member), within the bomb limits.

    A damaged or truncated gzip stream raises InputError naming ``name``.
    """
    if not data:  # gzip has a header even for no content: a 0-byte .gz is no gzip file
        raise InputError(f"{name}: empty file (0 bytes), not a gzip file")
    out: list[bytes] = []
    total = 0
    rest = data
    try:
        while rest:
            # ISA-L's inflate: the same bytes as zlib's at three times the speed, GIL released.
            d = isal_zlib.decompressobj(wbits=31)
            buf = rest
            while not d.eof:
                chunk = d.decompress(buf, CHUNK)
                total += len(chunk)
                check_size(name, len(data), total)
                out.append(chunk)
                buf = d.unconsumed_tail
                if not buf and not chunk and not d.eof:
                    raise InputError(f"{name}: truncated gzip file (the stream ends early)")
            rest = d.unused_data
    except (zlib.error, _ISAL_ERROR) as exc:
        raise InputError(f"{name}: not a valid gzip file ({exc})") from exc
    return b"".join(out)


def check_size(name: str, compressed: int, size: int) -> None:
    """Raise InputError when ``size`` expanded bytes from ``compressed`` look like a bomb."""
    ratio = size / max(compressed, 1)
    if size > MAX_MEMBER_BYTES or (size > RATIO_MIN_BYTES and ratio > MAX_RATIO):
        raise InputError(
            f"{name}: expands to over {size:,} bytes from {compressed:,} (limits: "
            f"{MAX_MEMBER_BYTES:,} bytes, {MAX_RATIO}x compression); refusing a possible "
            "zip or gzip bomb, decompress it yourself"
        )


def _read_bytes(p: Path) -> bytes:
    try:
        return p.read_bytes()
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from exc
