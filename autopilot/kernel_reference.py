"""The plain-Python reference of a module's numba kernels, from the same source.

A compiled kernel's ``py_func`` is plain Python, but it still calls the module's other
compiled kernels. `reference_of` gives copies of a module's kernels that call each other's
copies: what ``NUMBA_DISABLE_JIT=1`` would run, used to test compiled against Python bit for
bit (autopilot/controllers/fast.py and autopilot/estimation/kernels.py share it).
"""

from __future__ import annotations

import types
from typing import Any, Callable

from numba.core.registry import CPUDispatcher

__all__ = ["reference_of"]


def _pure_kernels(namespace: dict) -> dict:
    """Copies of the module's kernels as plain Python, each calling the others' copies."""
    pure: dict = dict(namespace)
    for name, obj in namespace.items():
        if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == namespace["__name__"]:
            f = obj.py_func
            pure[name] = types.FunctionType(f.__code__, pure, f.__name__, f.__defaults__,
                                            f.__closure__)
    return pure


def reference_of(namespace: dict) -> Callable[[Any], Any]:
    """`reference(kernel)` for the module whose globals are `namespace`: the kernel's plain
    Python copy (built once, on first use), or the object itself if it is not compiled."""
    cache: dict = {}

    def reference(kernel):
        if not cache:
            cache.update(_pure_kernels(namespace))
        return cache[kernel.__name__] if isinstance(kernel, CPUDispatcher) else kernel

    return reference
