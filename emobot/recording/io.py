"""The recordings' file layer: plain or gzip-compressed JSONL, written and read line by line.

``open_write(path)`` creates a new file (``O_EXCL``, mode 0600) and returns a text file object
(``write``, ``flush``, ``fileno``, ``close``, ``closed``); a name ending in ``.gz`` is written as a
gzip stream (RFC 1952), anything else as plain text flushed per line. ``open_read(path)`` returns
a binary file object (``readline``, iteration over lines, ``close``) and tells the two apart by
the gzip magic bytes, not by the name.

Compressed writing (why it is hand-written on :mod:`zlib` rather than :class:`gzip.GzipFile`):
a recording must stay readable after a crash (SIGKILL, power loss), so the deflate stream is
*sync-flushed* (``Z_SYNC_FLUSH``: every byte written so far becomes decodable) whenever
``flush_bytes`` of input are pending or ``flush_s`` seconds of wall time have passed since the last
flush, and on ``flush()``/``close()``. Sync-flushing after every line, as the plain format does,
costs about 6x the plain writer's time (measured on a simulated session: 124k lines, 20 MB), and
``GzipFile`` adds Python overhead per call; a flush every 64 KiB costs about 1.3x the plain
writer in isolation and compresses 20 MB to 2.4 MB (level 1); in the whole simulated session
(``bench/bench_sim.py --compress gzip|none``) the difference in CPU time is within the noise.
After a crash, at most the lines written since the last flush are lost; the gzip trailer is
missing, which :func:`open_read` accepts (the standard :mod:`gzip` reader raises ``EOFError``
there and loses its buffered tail, hence the small reader here). A torn last piece comes back
as a line without ``\\n``, like a torn plain line, so the recording reader reports it the same
way.
"""

from __future__ import annotations

import os
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Literal

GZIP_MAGIC = b"\x1f\x8b"
Compression = Literal["none", "gzip"]


def suffix(compress: Compression | str | None) -> str:
    """The file suffix of a recording written with ``compress``."""
    return ".jsonl.gz" if compress == "gzip" else ".jsonl"


def _create(path: Path) -> int:
    # O_EXCL: never append to (or clobber) someone else's recording.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.fchmod(fd, 0o600)  # the umask must not widen it
    return fd


class GzipLineWriter:
    """A text file object that writes one gzip member, sync-flushed in batches (see module doc)."""

    def __init__(self, fd: int, *, level: int = 1, flush_bytes: int = 64 * 1024,
                 flush_s: float = 0.25) -> None:
        self._raw = os.fdopen(fd, "wb", buffering=0)
        # wbits 31: a gzip header and trailer around the deflate stream (RFC 1952).
        self._z = zlib.compressobj(level, zlib.DEFLATED, 31)
        self.flush_bytes = flush_bytes
        self.flush_s = flush_s
        self._pending = 0
        self._last_flush = time.monotonic()
        self._out: list[bytes] = []
        self._lines: list[str] = []

    def write(self, text: str) -> int:
        # Lines are kept as text and compressed together at the next sync: one compress call
        # per batch instead of one per line (the same stream once decompressed).
        self._lines.append(text)
        self._pending += len(text)
        if self._pending >= self.flush_bytes or time.monotonic() - self._last_flush >= self.flush_s:
            self._sync()
        return len(text)

    def _compress_lines(self) -> None:
        if self._lines:
            out = self._z.compress("".join(self._lines).encode("utf-8"))
            self._lines.clear()
            if out:
                self._out.append(out)

    def _sync(self) -> None:
        self._compress_lines()
        self._out.append(self._z.flush(zlib.Z_SYNC_FLUSH))
        self._raw.write(b"".join(self._out))
        self._out.clear()
        self._pending = 0
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Called by the recording writer after every line: batched (see the module doc)."""
        if self._pending and time.monotonic() - self._last_flush >= self.flush_s:
            self._sync()

    def sync(self) -> None:
        """Make everything written so far decodable on disk (before fsync)."""
        if self._pending or self._out:
            self._sync()

    def fileno(self) -> int:
        self.sync()
        return self._raw.fileno()

    @property
    def closed(self) -> bool:
        return self._raw.closed

    def close(self) -> None:
        if self._raw.closed:
            return
        self._compress_lines()
        self._out.append(self._z.flush(zlib.Z_FINISH))
        self._raw.write(b"".join(self._out))
        self._out.clear()
        os.fsync(self._raw.fileno())
        self._raw.close()


def open_write(path: str | os.PathLike[str]) -> IO[str] | GzipLineWriter:
    """Create ``path`` (0600, never an existing file): gzip when it ends in ``.gz``, else plain.

    Raises:
        FileExistsError: the file exists already.
    """
    p = Path(path)
    fd = _create(p)
    if p.name.endswith(".gz"):
        return GzipLineWriter(fd)
    return os.fdopen(fd, "w", encoding="utf-8", newline="\n")


class GzipLineReader:
    """Lines of a gzip stream, also one cut short by a crash (no trailer, torn last block).

    Memory stays bounded whatever the stream holds (a gzip bomb, one multi-GB line): the
    deflate stream is inflated at most ``chunk`` output bytes at a time
    (``decompressobj.decompress(data, max_length)``), and ``readline(limit)`` returns at most
    ``limit`` bytes, as :meth:`io.BufferedReader.readline` does, the rest of that line coming
    with the next calls; only the current line's unread part is held.
    """

    def __init__(self, path: Path, chunk: int = 256 * 1024) -> None:
        self._f = path.open("rb")
        self._chunk = chunk
        self._z = zlib.decompressobj(31)
        self._in = b""  # compressed input not yet inflated
        self._buf = bytearray()  # inflated, from ``_pos`` on not yet returned
        self._pos = 0
        self._scan = 0  # no newline in ``_buf[_pos:_scan]``
        self._eof = False
        self.truncated = False  # the stream ended without its gzip trailer
        self.error: str | None = None  # corrupt compressed data, if any

    def _more(self) -> bool:
        """Inflate up to ``chunk`` more bytes into the buffer; False at the end of the data."""
        while not self._eof:
            if self._z.eof:  # one member done; a second (concatenated) member may follow
                rest = self._z.unused_data or self._f.read(self._chunk)
                if not rest:
                    self._eof = True
                    break
                self._z = zlib.decompressobj(31)
                self._in = rest
            if not self._in:
                self._in = self._f.read(self._chunk)
                if not self._in:
                    self._eof = True
                    self.truncated = True
                    break
            try:
                out = self._z.decompress(self._in, self._chunk)
            except zlib.error as err:
                self.error = str(err)
                self._eof = True
                break
            self._in = self._z.unconsumed_tail
            if out:
                self._buf += out
                return True
        return False

    def readline(self, limit: int = -1) -> bytes:
        """The next line with its ``\\n`` (or a torn last one without), at most ``limit`` bytes
        when ``limit >= 0``; ``b""`` at the end."""
        start = self._pos
        while True:
            nl = self._buf.find(b"\n", self._scan)
            if nl >= 0:
                end = nl + 1
                break
            self._scan = len(self._buf)
            if 0 <= limit <= len(self._buf) - start or not self._more():
                end = len(self._buf)
                break
        if limit >= 0:
            end = min(end, start + limit)
        with memoryview(self._buf) as view:  # one copy (slicing the bytearray would make two)
            line = bytes(view[start:end])
        self._pos = self._scan = end
        if self._pos >= self._chunk:  # drop what was returned (keeps the buffer one line long)
            del self._buf[: self._pos]
            self._pos = self._scan = 0
        return line

    def __iter__(self) -> Iterator[bytes]:
        while line := self.readline():
            yield line

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> GzipLineReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_read(path: str | os.PathLike[str]) -> Any:
    """A binary line reader of a recording, plain or gzip (told apart by its first bytes).

    Raises:
        OSError: the file cannot be opened (``FileNotFoundError`` when it does not exist).
    """
    p = Path(path)
    with p.open("rb") as f:
        magic = f.read(2)
    if magic == GZIP_MAGIC:
        return GzipLineReader(p)
    return p.open("rb")


def is_recording_name(name: str) -> bool:
    """A file name a recording can have (``*.jsonl`` or ``*.jsonl.gz``)."""
    return name.endswith((".jsonl", ".jsonl.gz"))
