"""Reading a user's input file: a regular file, never something that blocks or never ends.

`autopilot run fifo` would wait forever for a writer, and `replay /dev/zero` would read until
memory runs out. Every input the user names (scenarios, profiles, campaigns, gains overlays,
fuzzy rule tables, run logs) is read through `read_file`, which opens without blocking and
refuses what is not a regular file before reading a byte.

The caches (trims and linearisations, gain schedules, fuzzy surfaces) store their entries
through `write_npz`: whole or not at all, so a reader finds the old entry, the new one or
none, never half of one.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["CacheWarning", "FileTooLarge", "NotARegularFile", "default_cache_dir", "read_file",
           "write_npz"]


class CacheWarning(UserWarning):
    """A cache file was unreadable or stale and has been recomputed."""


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


def default_cache_dir() -> Path | None:
    """The user's cache folder, for the caches' entries made outside a campaign:
    ``$AUTOPILOT_CACHE_DIR``, else ``$XDG_CACHE_HOME/autopilot``, else ``~/.cache/autopilot``;
    None when there is no home to name it by (no ``HOME`` and a user the password database
    does not know, a container run as an arbitrary uid): the caches keep to memory."""
    env = os.environ.get("AUTOPILOT_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "autopilot"
    try:
        return Path.home() / ".cache" / "autopilot"
    except (RuntimeError, OSError):     # "Could not determine home directory."
        return None


def write_npz(path: Path, arrays: Mapping[str, np.ndarray], *, what: str) -> None:
    """Store a cache entry whole or not at all: a private temporary file in the same folder,
    renamed over ``path``; a folder that cannot be written warns (CacheWarning) and the
    entry stays in memory only."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem[:16]}-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    except OSError as exc:
        warnings.warn(f"{what}: cannot write {path} ({exc}); keeping it in memory only",
                      CacheWarning, stacklevel=4)
