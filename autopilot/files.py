"""Reading a user's input file: a regular file, never something that blocks or never ends.

`autopilot run fifo` would wait forever for a writer, and `replay /dev/zero` would read until
memory runs out. Every input the user names (scenarios, profiles, campaigns, gains overlays,
fuzzy rule tables, run logs) is read through `read_file`, which opens without blocking and
refuses what is not a regular file before reading a byte.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

__all__ = ["FileTooLarge", "NotARegularFile", "read_file"]


class NotARegularFile(OSError):
    """The path is a FIFO, socket or device: reading it could block or never end."""

    def __init__(self, path: str | Path, kind: str) -> None:
        super().__init__(errno.EINVAL, f"is a {kind}, not a regular file", str(path))
        self.kind = kind


class FileTooLarge(OSError):
    """The file is larger than what its reader takes (a TOML document of gigabytes)."""

    def __init__(self, path: str | Path, size: int, limit: int) -> None:
        super().__init__(errno.EFBIG, f"is {size:,} bytes (over {limit:,})",
                         str(path))


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "FIFO"
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    return "special file"


def read_file(path: str | Path, *, max_bytes: int | None = None) -> bytes:
    """The bytes of the regular file ``path``.

    Raises FileNotFoundError, IsADirectoryError, NotARegularFile (a FIFO, socket or device),
    FileTooLarge (over ``max_bytes``) or another OSError; a FIFO is opened without waiting
    for a writer.
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
        if not stat.S_ISREG(mode):
            raise NotARegularFile(path, _kind(mode))
        size = os.fstat(fd).st_size
        if max_bytes is not None and size > max_bytes:
            raise FileTooLarge(path, size, max_bytes)
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb") as f:
            fd = -1
            return f.read()
    finally:
        if fd >= 0:
            os.close(fd)
