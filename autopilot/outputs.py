"""Output paths checked before any work starts: never onto an input, a non-file, or nowhere.

`run`, `replay` and `campaign` call `check_outputs` with every path they will write and every
path they read, before a flight (or a replay) begins, so that a bad ``--out``, ``--plot`` or
``--csv`` costs one line and exit 2 instead of a finished flight thrown away, an input
overwritten, or a symlink, FIFO or device replaced by a file.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import stat
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.errors import ConfigError

__all__ = ["check_output", "check_outputs", "check_folder", "finite_json", "json_text", "one_line"]


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _writable_folder(what: str, path: Path, folder: Path, *, create: bool = True,
                     noun: str | None = None) -> None:
    """Raise unless `folder` exists (or, with `create`, can be made) as a folder a file can be
    created in: probed by creating a file, since permission bits say nothing to root or /proc."""
    probe = folder
    while not probe.exists() and not probe.is_symlink():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ConfigError(f"{what} = {str(path)!r}: {str(probe)!r} is a file, expected a folder")
    if not create and not folder.is_dir():   # the words of write_csv's and the plot's own check
        raise ConfigError(f"{what} = {str(path)!r}: {noun or 'output'} path {str(path)!r}: "
                          f"folder {str(folder)!r} does not exist")
    # A missing folder is not made here (a run refused later would leave it behind): the
    # nearest existing one is probed instead, where the writer's mkdir will start.
    where = folder if folder.is_dir() else probe
    try:
        fd, tmp = tempfile.mkstemp(dir=where, prefix=".autopilot-probe-")
    except OSError as err:
        if where == folder:
            raise ConfigError(f"{what} = {str(path)!r}: cannot write in folder {str(folder)!r}: "
                              f"{err.strerror or err}") from None
        raise ConfigError(f"{what} = {str(path)!r}: cannot create folder {str(folder)!r}: "
                          f"{err.strerror or err} in {str(where)!r}") from None
    os.close(fd)
    os.unlink(tmp)


def _not_locked(what: str, p: Path) -> None:
    """Refuse a run log another run holds (`autopilot.log` locks the file it writes)."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return   # unreadable: the writer will say so
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise ConfigError(f"{what} = {str(p)!r}: another run is writing it; expected a "
                          "file no other run is using") from None
    except OSError:
        pass
    finally:
        os.close(fd)


def check_folder(what: str, path: str | os.PathLike) -> Path:
    """An output folder (a campaign's DIR): a folder, or creatable, and writable."""
    p = Path(_text(what, path))
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} = {str(p)!r}: is a file, expected a folder")
    _writable_folder(what, p, p)
    return p


def _text(what: str, path: str | os.PathLike) -> str:
    text = os.fspath(path)
    if not text:
        raise ConfigError(f"{what} = '': expected a file path")
    if "\x00" in text:
        raise ConfigError(f"{what} = {text!r}: a path cannot hold a NUL byte")
    return text


def check_output(what: str, path: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (),
                 suffix: str | None = None, create_folder: bool = True,
                 noun: str | None = None) -> Path:
    """Check one output file path before anything is written.

    Parameters
    ----------
    what : str
        The option, as the user typed it (``"--out"``), for the message.
    path : path
        Where the output goes.
    inputs : iterable of path
        Files the command reads: the output may not be one of them.
    suffix : str, optional
        The extension the writer requires (``".png"``).
    create_folder : bool
        Whether the writer creates a missing folder (the run log does; the plot and CSV
        writers do not).

    Returns
    -------
    Path

    Raises
    ------
    ConfigError
        One line: the path is an input, is a folder, a symlink, a FIFO, a device or another
        non-regular file, or its folder cannot be made or written in.
    """
    p = Path(_text(what, path))
    if suffix is not None and p.suffix.lower() != suffix:
        raise ConfigError(f"{what} = {str(p)!r}: expected a file name ending in {suffix}")
    for src in inputs:
        if _same(p, Path(src)):
            raise ConfigError(f"{what} = {str(p)!r}: is the input {str(src)!r}; "
                              "expected a new file, an input is never overwritten")
    try:
        st = os.lstat(p)
    except (FileNotFoundError, NotADirectoryError):
        st = None   # the folder check below names what is missing or not a folder
    except OSError as err:
        raise ConfigError(f"{what} = {str(p)!r}: cannot be checked: {err.strerror}") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise ConfigError(f"{what} = {str(p)!r}: is a symbolic link; expected a regular "
                              "file or a new name (a link is never replaced)")
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{what} = {str(p)!r}: is a folder; expected a file name")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{what} = {str(p)!r}: is not a regular file (a FIFO, socket or "
                              "device); expected a regular file or a new name")
        _not_locked(what, p)
    _writable_folder(what, p, p.parent, create=create_folder, noun=noun)
    return p


# --plot gets its folder made, like --out: the README's first command plots into runs/ before
# the run has made it. A folder that cannot be made is still refused before the flight.
_KINDS = {"--plot": {"suffix": ".png", "create_folder": True, "noun": "plot"},
          "--csv": {"create_folder": False, "noun": "csv"}}


def check_outputs(outputs: Mapping[str, str | os.PathLike | None], *,
                  inputs: Iterable[str | os.PathLike | None] = ()) -> None:
    """`check_output` for each (option -> path) given, and no two options on one file.

    ``--plot`` must end in .png; ``--csv`` needs an existing folder, as its writer does; any
    other option (``--out``, ``--plot``) gets its folder created.
    """
    inputs = [i for i in inputs if i is not None]
    seen: dict[str, Path] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        p = check_output(what, path, inputs=inputs, **_KINDS.get(what, {}))
        for other, q in seen.items():
            if _same(p, q):
                raise ConfigError(f"{what} = {str(p)!r}: is also the {other} file; expected "
                                  "two different files")
        seen[what] = p


def finite_json(value: Any) -> Any:
    """`value` with every non-finite float (inf, -inf, NaN) replaced by None, recursively.

    JSON has no infinity: a metric that is infinite (an overshoot over a zero step, a ratio
    over nothing) is "not measurable", which the documents already write as null.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    if isinstance(value, np.generic):
        return finite_json(value.item())
    return value


def json_text(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of `finite_json(value)`: always valid JSON (allow_nan=False holds)."""
    return json.dumps(finite_json(value), allow_nan=False, **kwargs)


def one_line(text: str) -> str:
    """`text` on one line: line breaks (from a file name, a key or a value) shown escaped."""
    return text.replace("\r", "\\r").replace("\n", "\\n")
