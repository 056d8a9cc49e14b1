"""One checksummed file, written atomically: the container of every file the service keeps.

Layout: a 20-byte header (8-byte magic naming the kind of file, uint32 format
version, uint64 payload length, little-endian), the SHA-256 of the payload,
then the payload. A write goes to a temporary file in the same folder, is
flushed to disk (``fsync``), renamed over the old file (``os.replace``, atomic
on POSIX) and the folder is synced, so a crash at any point leaves the old
file or the new one, never half of one. A read checks magic, version, length
and checksum, and raises :class:`ContainerError` naming the file and what
is wrong: a corrupt or truncated file is detected, never half-loaded.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
import time
from pathlib import Path
from typing import Final

__all__ = [
    "ContainerError",
    "fsync_directory",
    "read_checksummed",
    "set_aside",
    "write_atomic",
    "write_checksummed",
]

_HEADER: Final = struct.Struct("<8sIQ")  # magic, version, payload bytes
_DIGEST: Final = 32  # SHA-256


class ContainerError(ValueError):
    """A stored file cannot be read back: missing, truncated, corrupt, another kind or version."""


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically and durably (file and folder synced)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    # The rename is durable only once the folder's entry is on disk too.
    fsync_directory(path.parent)


def fsync_directory(path: str | Path) -> None:
    """``fsync`` a directory so a rename or a new file in it survives a power cut.

    Silently a no-op where directories cannot be opened (Windows).
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_checksummed(path: Path, *, magic: bytes, version: int, payload: bytes) -> int:
    """Write ``payload`` in the container; returns the file's size in bytes."""
    if len(magic) != 8:
        msg = f"magic must be 8 bytes, got {magic!r}"
        raise ValueError(msg)
    data = _HEADER.pack(magic, version, len(payload)) + hashlib.sha256(payload).digest() + payload
    write_atomic(path, data)
    return len(data)


def read_checksummed(path: Path, *, magic: bytes, version: int) -> bytes:
    """The payload of a container file written with ``magic`` at ``version``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        msg = f"{path}: cannot read ({exc.strerror or exc})"
        raise ContainerError(msg) from None
    head = _HEADER.size + _DIGEST
    if len(raw) < head:
        msg = f"{path}: truncated ({len(raw)} bytes, the header alone needs {head})"
        raise ContainerError(msg)
    got_magic, got_version, n = _HEADER.unpack_from(raw)
    if got_magic != magic:
        msg = f"{path}: not a {magic.decode(errors='replace')} file (magic {got_magic!r})"
        raise ContainerError(msg)
    if got_version != version:
        msg = f"{path}: format version {got_version}, this build reads version {version}"
        raise ContainerError(msg)
    payload = raw[head:]
    if len(payload) != n:
        msg = f"{path}: truncated (payload {len(payload)} of {n} bytes)"
        raise ContainerError(msg)
    if hashlib.sha256(payload).digest() != raw[_HEADER.size : head]:
        msg = f"{path}: checksum mismatch (the file is corrupt)"
        raise ContainerError(msg)
    return payload


def set_aside(path: Path) -> Path:
    """Rename a bad file to ``<name>.corrupt-<UTC time>[-n]``, kept for a post-mortem.

    Raises OSError if it cannot be renamed.
    """
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while aside.exists():
        aside = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
        n += 1
    path.replace(aside)
    return aside
