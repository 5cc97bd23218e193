"""numba's disk cache for a kernel that calls kernels of other modules, never stale.

numba keys a cached kernel on its own source file only: a kernel that calls a kernel of
another module would be served the old machine code after that module changed. A kernel
decorated with `cache_on_sources` is keyed instead on the contents of its own file and of
every file of the package whose kernels it can reach (its globals, their modules' kernels,
and so on), so a change anywhere along the chain recompiles it.

So is every cached kernel it reaches that itself reaches another file. A kernel in the
middle of a chain (``frame_truth`` -> ``frame._control`` -> ``tecs.tecs_step``) is compiled
from its own cache when the top one recompiles: keyed by numba on frame.py alone, it served
the machine code of an older tecs.py to a freshly compiled frame.

Every kernel of the package is declared with `kernel`: ``numba.njit(cache=True)`` whose disk
cache is best effort. A cache that cannot be written (a full disk, a quota, RLIMIT_FSIZE) or
read (a damaged index) costs a compilation, not the run: numba raises the error out of the
call that compiles the kernel, and a first run on a full disk ended in that traceback instead
of the log's one-line error. A kernel whose file has no folder numba can cache in (a read-only
install and home), which numba refuses at import, is compiled uncached. The first such
failure in a process is one note on stderr.
"""

from __future__ import annotations

import hashlib
import inspect
import sys
import types
from pathlib import Path

from numba import njit
from numba.core.caching import (CompileResultCacheImpl, FunctionCache, IndexDataCacheFile,
                                 InTreeCacheLocator, NullCache)
from numba.core.registry import CPUDispatcher

__all__ = ["cache_on_sources", "kernel", "kernel_sources", "sources_stamp"]

_PACKAGE = __name__.split(".")[0]


class _HealingIndex(IndexDataCacheFile):
    """numba's index and data files of a kernel, where an index that cannot be read counts as
    empty instead of raising, so the next save writes it anew (numba reads the index again
    before every save: a damaged one was never replaced)."""

    def _load_index(self):
        try:
            return super()._load_index()
        except Exception as e:      # unreadable, or not the pickle numba wrote
            _note(f"'{self._index_path}' cannot be read ({_reason(e)})")
            return {}


class BestEffortCache(FunctionCache):
    """numba's cache of a kernel, whose failures to read or write its files are not errors:
    the kernel compiled in memory runs either way."""

    def __init__(self, py_func):
        super().__init__(py_func)
        made = self._cache_file     # numba's own, rebuilt as the healing kind
        self._cache_file = _HealingIndex(cache_path=self._cache_path,
                                         filename_base=self._impl.filename_base,
                                         source_stamp=made._source_stamp)

    def load_overload(self, sig, target_context):
        try:
            return super().load_overload(sig, target_context)
        except Exception as e:      # a data file that cannot be read: compile instead
            _note(f"'{self._cache_path}' cannot be read ({_reason(e)})")
            return None

    def save_overload(self, sig, data):
        try:
            super().save_overload(sig, data)
        except Exception as e:
            _note(f"'{self._cache_path}' cannot be written ({_reason(e)})")


def kernel(fn):
    """``numba.njit(cache=True)`` with a `BestEffortCache`; with no cache at all (and the
    note) where numba finds no folder it can write for the kernel's file. Under
    ``NUMBA_DISABLE_JIT=1`` the plain function."""
    dispatcher = njit(fn)
    if isinstance(dispatcher, CPUDispatcher):
        try:
            dispatcher._cache = BestEffortCache(dispatcher.py_func)   # njit(cache=True)'s step
        except RuntimeError as e:
            if "no locator available" not in str(e):
                raise
            _note(f"has no folder it can write for '{inspect.getfile(fn)}'")
    return dispatcher


_noted = []     # the process's one note, for the first failure of any kernel's cache


def _note(what: str) -> None:
    """One line on stderr, the first time in the process; never an error itself (a stderr
    on the same full disk, or closed)."""
    if _noted:
        return
    _noted.append(what)
    line = f"autopilot: note: numba's kernel cache {what}; kernels are compiled instead"
    try:
        if sys.stderr is not None:
            print(line.replace("\r", "\\r").replace("\n", "\\n"), file=sys.stderr)
    except (OSError, ValueError):
        pass


def _reason(e: Exception) -> str:
    return e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__


def _package_file(obj) -> str | None:
    name = getattr(obj, "__module__", None) if not isinstance(obj, types.ModuleType) else obj.__name__
    if not name or name.split(".")[0] != _PACKAGE:
        return None
    try:
        return inspect.getfile(obj)
    except TypeError:
        return None


def _reach(dispatcher) -> tuple[set[str], list]:
    """(the package's source files, the package's kernels) reachable from the kernel."""
    seen: set[str] = set()
    kernels = []
    done: set[int] = set()
    todo = [dispatcher]
    while todo:
        obj = todo.pop()
        if id(obj) in done:
            continue
        done.add(id(obj))
        if isinstance(obj, CPUDispatcher):
            f = _package_file(obj.py_func)
            if f is None:
                continue
            seen.add(f)
            kernels.append(obj)
            todo.extend(v for v in obj.py_func.__globals__.values()
                        if isinstance(v, (CPUDispatcher, types.ModuleType)))
        elif isinstance(obj, types.ModuleType):
            f = _package_file(obj)
            if f is None:
                continue
            seen.add(f)
            todo.extend(v for v in vars(obj).values() if isinstance(v, CPUDispatcher))
    return seen, kernels


def kernel_sources(dispatcher) -> tuple[str, ...]:
    """The source files of this package that the kernel's machine code can depend on:
    its own, and those of every kernel and module of the package reachable from it."""
    return tuple(sorted(_reach(dispatcher)[0]))


def sources_stamp(files) -> str:
    """SHA-256 over the files' names and contents, in the order given."""
    h = hashlib.sha256()
    for f in files:
        h.update(str(Path(f).name).encode() + b"\0")
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def cache_on_sources(dispatcher):
    """Give a `kernel` a disk cache keyed on `kernel_sources` (applied
    above ``@kernel``, after the imports of every module the kernel calls into). Under
    ``NUMBA_DISABLE_JIT=1`` the plain function is returned as it is."""
    if not isinstance(dispatcher, CPUDispatcher) or isinstance(dispatcher._cache, NullCache):
        return dispatcher           # the plain function, or a kernel with nowhere to cache
    _key_on_sources(dispatcher, kernel_sources(dispatcher))
    # The cached kernels it reaches that reach another file: compiled from their own cache
    # when this one recompiles, they must not be keyed on their own file alone.
    for k in _reach(dispatcher)[1]:
        if k is dispatcher or isinstance(k._cache, NullCache) or hasattr(k, "kernel_sources"):
            continue
        reach = kernel_sources(k)
        if len(reach) > 1:
            _key_on_sources(k, reach)
    return dispatcher


def _key_on_sources(dispatcher, sources: tuple[str, ...]) -> None:
    class Locator(InTreeCacheLocator):
        def get_source_stamp(self):
            return sources_stamp(sources)

    class Impl(CompileResultCacheImpl):
        # Ours first; numba's own where __pycache__ is not writable (an installed package,
        # whose files do not change without a reinstall).
        _locator_classes = [Locator, *CompileResultCacheImpl._locator_classes]

    class Cache(BestEffortCache):
        _impl_class = Impl

    dispatcher._cache = Cache(dispatcher.py_func)
    dispatcher.kernel_sources = sources
