"""Raw-byte recording of the serial link, and reading records back for replay.

The reader thread writes every chunk it receives *before* decoding it, so a record holds
exactly the bytes on the wire: corrupted frames, keep-alives and all, and nothing is lost
when the solver falls behind (the solver never sees the recorder). Files rotate at a
size limit and are named so that sorting by name sorts by time::

    <dir>/<gateway id>-<UTC yyyymmddTHHMMSSZ>-<counter>.bin

A record is a capture: ``uwb-gateway replay DIR_OR_FILE`` and ``uwb-gateway decode`` read it.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from gateway.errors import CaptureError, RecordError

#: File suffix of record files.
SUFFIX = ".bin"

_log = logging.getLogger(__name__)


class Recorder:
    """Rotating raw-byte recorder (used by one thread).

    Args:
        directory: where files go (created if missing).
        prefix: file-name prefix, normally the gateway id.
        max_file_bytes: rotate once a file reaches this size.
        max_files: keep at most this many files of this prefix (0 = keep all).
        retry_s: after a failed write (a full disk, a file size limit), the chunks of
            the next ``retry_s`` seconds are not tried but counted as lost
            (``bytes_lost``), and then writing is tried again, into the same file.

    Raises:
        RecordError: the directory cannot be created or written.
    """

    def __init__(self, directory: str | Path, prefix: str = "uwb",
                 max_file_bytes: int = 64 << 20, max_files: int = 100,
                 retry_s: float = 1.0) -> None:
        if max_file_bytes < 1:
            raise ValueError(f"max_file_bytes must be positive, got {max_file_bytes}")
        if not retry_s >= 0:
            raise ValueError(f"retry_s must be >= 0, got {retry_s}")
        self.directory = Path(directory)
        self.prefix = prefix
        self.max_file_bytes = max_file_bytes
        self.max_files = max_files
        self.retry_s = retry_s
        self.bytes_written = 0
        #: bytes received but not in the record (writes that failed, or skipped while
        #: waiting to retry)
        self.bytes_lost = 0
        self.files_opened = 0
        self.errors = 0
        self.last_error: str | None = None
        self._retry_at: float | None = None  # set while failing: when to try again
        self._lost_in_episode = 0
        self._file: BinaryIO | None = None
        self._file_bytes = 0
        self._counter = 0
        if self.directory.exists() and not self.directory.is_dir():
            raise RecordError(f"record.dir {self.directory}: exists and is not a directory")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordError(f"record.dir {self.directory}: cannot create: {exc}") from exc
        if not os.access(self.directory, os.W_OK):
            raise RecordError(f"record.dir {self.directory}: not writable")

    @property
    def current_path(self) -> Path | None:
        """The file being written, if any."""
        return None if self._file is None else Path(self._file.name)

    def write(self, chunk: bytes) -> None:
        """Append bytes as received. Never raises: a full disk must not stop the gateway.

        A failure is counted (``errors``, ``last_error``, ``bytes_lost``) and logged once
        per episode; the file stays open and is tried again after ``retry_s``, so a full
        disk neither opens a new file per chunk nor, through ``max_files``, deletes good
        records to make room for empty ones. Recovery is logged with the bytes lost.
        """
        if not chunk:
            return
        if self._retry_at is not None and time.monotonic() < self._retry_at:
            self.bytes_lost += len(chunk)
            self._lost_in_episode += len(chunk)
            return
        done = 0
        try:
            if self._file is None or self._file_bytes >= self.max_file_bytes:
                self._rotate()
            assert self._file is not None
            # Unbuffered: each chunk reaches the kernel at once, so a crash loses nothing.
            # A raw write may take only part of the chunk (a disk filling up): go on until
            # all is written or the kernel says why not.
            view = memoryview(chunk)
            while done < len(chunk):
                n = self._file.write(view[done:])
                if not n:
                    raise OSError(f"wrote {done} of {len(chunk)} bytes, then nothing")
                done += n
                self._file_bytes += n
                self.bytes_written += n
        except OSError as exc:
            self.errors += 1
            self.last_error = str(exc)
            lost = len(chunk) - done
            self.bytes_lost += lost
            if self._retry_at is None:
                _log.warning("record: writing to %s failed (%s); the bytes received meanwhile "
                             "are not recorded; retrying every %.1f s", self.directory, exc,
                             self.retry_s)
                self._lost_in_episode = 0
            self._lost_in_episode += lost
            self._retry_at = time.monotonic() + self.retry_s
            return
        if self._retry_at is not None:
            _log.warning("record: writing again; %d bytes were not recorded",
                         self._lost_in_episode)
            self._retry_at = None

    def _rotate(self) -> None:
        self._close_file()
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        while True:
            self._counter += 1
            path = self.directory / f"{self.prefix}-{stamp}-{self._counter:04d}{SUFFIX}"
            if not path.exists():
                break
        self._file = open(path, "xb", buffering=0)  # noqa: SIM115 - kept open across writes
        self._file_bytes = 0
        self.files_opened += 1
        self._prune()

    def _prune(self) -> None:
        if self.max_files <= 0:
            return
        files = sorted(self.directory.glob(f"{self.prefix}-*{SUFFIX}"))
        for old in files[: max(0, len(files) - self.max_files)]:
            if self._file is not None and old == Path(self._file.name):
                continue
            try:
                old.unlink()
            except OSError as exc:
                self.errors += 1
                self.last_error = str(exc)

    def _close_file(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                self.errors += 1
                self.last_error = str(exc)
            self._file = None

    def close(self) -> None:
        """Close the current file."""
        self._close_file()

    def stats(self) -> dict[str, object]:
        """Counters for the status message."""
        return {
            "dir": str(self.directory),
            "file": None if self._file is None else os.path.basename(self._file.name),
            "bytes": self.bytes_written,
            "bytes_lost": self.bytes_lost,
            "files": self.files_opened,
            "errors": self.errors,
            "last_error": self.last_error,
        }


def capture_files(path: str | Path) -> list[Path]:
    """The files of a capture: the file itself, or a record directory's ``*.bin`` in order.

    Raises:
        CaptureError: the path does not exist or the directory holds no record files.
    """
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob(f"*{SUFFIX}"))
        if not files:
            raise CaptureError(f"{p}: directory holds no {SUFFIX} record files")
        return files
    if not p.exists():
        raise CaptureError(f"{p}: no such capture file or record directory")
    return [p]


def read_capture(path: str | Path, chunk_bytes: int = 65536) -> Iterator[bytes]:
    """Yield the bytes of a capture (file or record directory) in order, chunk by chunk.

    Raises:
        CaptureError: a file cannot be read.
    """
    for f in capture_files(path):
        try:
            with open(f, "rb") as fh:
                while chunk := fh.read(chunk_bytes):
                    yield chunk
        except OSError as exc:
            raise CaptureError(f"{f}: cannot read: {exc.strerror or exc}") from exc
