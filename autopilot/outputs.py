"""Output files: checked before any work starts, reserved, and written whole or not at all.

`run`, `replay` and `campaign` call `check_outputs` with every path they will write and every
path they read, before a flight (or a replay) begins, so that a bad ``--out``, ``--plot`` or
``--csv`` costs one line and exit 2 instead of a finished flight thrown away, an input
overwritten, or a symlink, FIFO or device replaced by a file.

Every file the command line writes (plots, CSV, JSON, TOML, Markdown; not the run log, which
is streamed in place under its own lock so that a killed run leaves a readable log) goes
through `OutputFile`: the file is written beside itself as a hidden ``.NAME.autopilot-part``
held under an exclusive lock, then renamed over NAME, so that a reader sees the old file or
the new one and never half of one, and a second writer of NAME is refused with one line while
the first holds it. The commands that write into a folder (a campaign's, a tune's, the
paper's DIR) hold `folder_lock` on it for as long as they run. A path the user names as an
output (or the command's documented default) is replaced; nothing else is written over.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import fnmatch
import io
import json
import math
import os
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from autopilot.errors import ConfigError

__all__ = ["check_output", "check_outputs", "check_folder", "finite_json", "json_text", "one_line",
           "OutputFile", "write_output", "text_writer", "folder_lock", "PART_SUFFIX"]

PART_SUFFIX = ".autopilot-part"
"""The hidden file ``.NAME.autopilot-part`` is NAME being written (under a lock)."""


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
    if not create and not folder.is_dir():
        raise ConfigError(f"{what} = {str(path)!r}: folder {str(folder)!r} does not exist; "
                          f"expected an existing folder (a {noun or 'output'} file's folder is "
                          "not made)")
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
    """Refuse a run log another run holds (`autopilot.log.writer` locks the file it writes)."""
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
    p = Path(_text(what, path, "folder"))
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} = {str(p)!r}: is a file, expected a folder")
    _writable_folder(what, p, p)
    return p


def _text(what: str, path: str | os.PathLike, noun: str = "file") -> str:
    text = os.fspath(path)
    if not text:
        raise ConfigError(f"{what} = '': expected a {noun} path")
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


def _named(what: str | None, path: Path) -> str:
    """How a message names an output: the option and its value, or the file alone."""
    return f"{what} = {str(path)!r}" if what else repr(str(path))


def _busy(what: str | None, path: Path) -> ConfigError:
    return ConfigError(f"{_named(what, path)}: another autopilot process is writing it; "
                       "expected a file no other run is using")


def _lock(fd: int) -> bool:
    """Take the exclusive lock without waiting; False when another process holds it. Where
    the file system has no locks (some network mounts), the file is written unlocked."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:
        if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
            raise
    return True


def _part_name(name: str) -> str:
    """``.NAME.autopilot-part``; for a name near the 255-byte limit, a digest of it instead
    (the same for every writer of NAME, so that they still meet on one lock)."""
    part = f".{name}{PART_SUFFIX}"
    if len(os.fsencode(part)) <= 255:
        return part
    import hashlib

    return f".{hashlib.sha256(os.fsencode(name)).hexdigest()[:32]}{PART_SUFFIX}"


class OutputFile:
    """One output file, reserved now and written whole later, or not at all.

    Reserving makes the folder if need be (removed again by `discard` if it was made for
    nothing), and creates and locks the hidden part file beside `path`: while this object
    holds it, another `OutputFile` of the same path, in any process, is refused with one line.
    `commit` fills the part, flushes it to disk and renames it over `path` (``os.replace``),
    checking once more that `path` is not a link, folder, FIFO or device.

    Parameters
    ----------
    what : str or None
        The option as the user typed it (``"--plot"``), for the messages; None for a file
        inside an output folder, named by its path alone.
    path : path
        The file to write.

    Raises
    ------
    ConfigError
        Another process is writing `path`, or its folder cannot be made or written in.

    Examples
    --------
    >>> with OutputFile("--plot", "runs/a.png") as out:    # reserved before the flight
    ...     fly()
    ...     out.commit(lambda f: fig.savefig(f, format="png"))
    """

    def __init__(self, what: str | None, path: str | os.PathLike) -> None:
        self.what = what
        self.path = Path(_text(what or "output", path))
        self.part = self.path.with_name(_part_name(self.path.name))
        self._made = self._make_folder()
        try:
            self._fd: int | None = self._reserve()
        except BaseException:
            self._remove_made()
            raise

    def _make_folder(self) -> list[Path]:
        made = []
        folder = self.path.parent
        while not folder.exists() and folder != folder.parent:
            made.append(folder)
            folder = folder.parent
        if not folder.is_dir():
            raise ConfigError(f"{_named(self.what, self.path)}: cannot make folder "
                              f"{str(self.path.parent)!r}: {str(folder)!r} is a file, expected "
                              "a folder")
        for f in reversed(made):
            try:
                f.mkdir()
            except FileExistsError:
                pass
            except OSError as err:
                raise ConfigError(f"{_named(self.what, self.path)}: cannot make folder "
                                  f"{str(f)!r}: {err.strerror or err}") from None
        return made

    def _reserve(self) -> int:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        for _ in range(100):
            try:
                fd = os.open(self.part, flags, 0o666)   # the umask applies, as for open()
            except OSError as err:
                raise ConfigError(f"{_named(self.what, self.path)}: cannot write in folder "
                                  f"{str(self.path.parent)!r}: {err.strerror or err}") from None
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                os.close(fd)
                raise ConfigError(f"{_named(self.what, self.path)}: {str(self.part)!r} is not "
                                  "a regular file; expected nothing or a file there")
            if not _lock(fd):
                os.close(fd)
                raise _busy(self.what, self.path)
            # The holder before us may have renamed this very file onto `path` and let go:
            # then the part name is free again, or another's; start over on what it names now.
            try:
                now = os.stat(self.part, follow_symlinks=False)
            except FileNotFoundError:
                now = None
            if now is not None and (now.st_ino, now.st_dev) == (st.st_ino, st.st_dev):
                os.ftruncate(fd, 0)   # a part a killed writer left behind is taken over
                return fd
            os.close(fd)
        raise _busy(self.what, self.path)

    def commit(self, fill: Callable[[IO[bytes]], Any]) -> Path:
        """Write the file with ``fill(binary_file)``, then put it in place of `path`."""
        if self._fd is None:
            raise ConfigError(f"{_named(self.what, self.path)}: already written or discarded")
        try:
            with os.fdopen(os.dup(self._fd), "wb") as f:
                fill(f)
                f.flush()
                os.fsync(f.fileno())
            self._check_target()
            os.replace(self.part, self.path)
        except OSError as err:   # a full disk, a folder gone read-only: one line, nothing half
            self.discard()
            raise ConfigError(f"{_named(self.what, self.path)}: cannot be written: "
                              f"{err.strerror or err}") from None
        except BaseException:
            self.discard()
            raise
        os.close(self._fd)
        self._fd = None
        return self.path

    def write(self, data: bytes | str) -> Path:
        """`commit` of `data` (str as UTF-8)."""
        raw = data.encode("utf-8") if isinstance(data, str) else data
        return self.commit(lambda f: f.write(raw))

    def _check_target(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if stat.S_ISLNK(st.st_mode):
            raise ConfigError(f"{_named(self.what, self.path)}: is a symbolic link; expected a "
                              "regular file or a new name (a link is never replaced)")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{_named(self.what, self.path)}: is not a regular file (a "
                              "folder, FIFO, socket or device); expected a file name")

    def discard(self) -> None:
        """Give up: remove the part file and any folder made for it. Calling it again, or
        after `commit`, does nothing."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.part)
        os.close(self._fd)
        self._fd = None
        self._remove_made()

    def _remove_made(self) -> None:
        for f in self._made:       # innermost first; only if still empty
            with contextlib.suppress(OSError):
                f.rmdir()
        self._made = []

    def __enter__(self) -> OutputFile:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.discard()


def write_output(what: str | None, path: str | os.PathLike,
                 data: bytes | str | Callable[[IO[bytes]], Any]) -> Path:
    """Reserve and write one output file at once (`OutputFile`): bytes, str (UTF-8) or a
    function that writes into the binary file it is given."""
    with OutputFile(what, path) as out:
        return out.commit(data) if callable(data) else out.write(data)


def text_writer(fill: Callable[[IO[str]], Any]) -> Callable[[IO[bytes]], Any]:
    """`fill(text_file)` (UTF-8, newlines as written) as a `commit` function."""
    def run(f: IO[bytes]) -> None:
        text = io.TextIOWrapper(f, encoding="utf-8", newline="")
        fill(text)
        text.flush()
        text.detach()
    return run


@contextlib.contextmanager
def folder_lock(what: str, folder: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on an output folder while a command writes into it.

    The folder itself is locked (no lock file is left in it). A second campaign, tune or
    paper run into the same folder is refused with one line instead of interleaving its rows
    and files with the first's.
    """
    p = Path(folder)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as err:
        raise ConfigError(f"{what} = {str(p)!r}: cannot be opened as a folder: "
                          f"{err.strerror or err}") from None
    try:
        if not _lock(fd):
            raise ConfigError(f"{what} = {str(p)!r}: another autopilot command is writing into "
                              "this folder; expected a folder no other command is using")
        yield p
    finally:
        os.close(fd)


#: The hidden file in an output folder that lists, as glob patterns, the files autopilot's
#: folder commands (campaign, tune, paper) write there.
LEDGER_NAME = ".autopilot-outputs"


def claim_outputs(what: str, folder: str | os.PathLike, patterns: Iterable[str], *,
                  owned: bool = False) -> None:
    """Before a folder command writes anything: refuse a file it would replace that autopilot
    did not write there, then record its patterns in the folder's ledger.

    ``patterns`` are the names (globs such as ``fig*.png``) the command writes in
    ``folder``. A file matching one is the command's to replace only if the ledger lists a
    pattern it matches (a previous autopilot command wrote it), or ``owned`` (a campaign
    folder with its campaign.id, from before the ledger). `autopilot paper --out docs`
    would otherwise replace the user's own docs/REPORT.md.
    """
    p = Path(folder)
    ledger = p / LEDGER_NAME
    patterns = list(patterns)
    if not owned:
        listed = _ledger_lines(what, p, ledger.read_bytes() if ledger.is_file() else b"")
        for pattern in patterns:
            for o in sorted(p.glob(pattern)):
                if not any(fnmatch.fnmatchcase(o.name, mine) for mine in listed):
                    raise ConfigError(
                        f"{what} = {str(p)!r}: holds {o.name}, which no autopilot command wrote "
                        "there and this one would replace; expected a new or empty folder, or "
                        f"one autopilot wrote (move {o.name} away, or choose another --out)")
    try:
        # Two tunes of different controllers share a DIR: the ledger is extended under its
        # own lock, waited for (held for one read and one write).
        fd = os.open(ledger, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        raise ConfigError(f"{what} = {str(p)!r}: {LEDGER_NAME} cannot be opened "
                          f"({exc.strerror or exc}); choose another --out") from None
    with os.fdopen(fd, "r+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        listed = _ledger_lines(what, p, f.read())
        new = [pt for pt in patterns if pt not in listed]
        if new:
            f.write("".join(f"{ln}\n" for ln in new).encode("utf-8"))
            f.flush()
            os.fsync(f.fileno())


def _ledger_lines(what: str, folder: Path, data: bytes) -> list[str]:
    try:
        return [ln for ln in data.decode("utf-8").splitlines() if ln]
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} = {str(folder)!r}: {LEDGER_NAME} is damaged ({exc}); move "
                          "it away, or choose another --out") from None
