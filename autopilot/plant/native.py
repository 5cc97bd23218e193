"""JSBSim's own C++ entry points, called from the compiled frame loop (issue 14).

A frame through JSBSim's Python API crosses from Python into C++ 22 times (17 property
reads, 4 command writes, ``run()``) and into numba once; those crossings, not the frame's
arithmetic, were the loop's cost. The jsbsim wheel exports the three C++ functions those
calls end in, ``SGPropertyNode::getDoubleValue() const``, ``SGPropertyNode::setDoubleValue
(double)`` and ``JSBSim::FGFDMExec::Run()``, and its Python objects hold the C++ pointers
they are called on. With their addresses, `autopilot.frame.fly_truth` and
`autopilot.frame.fly_sensed` fly whole chunks of frames in one call: the same C++
functions called in the same order with the same values as the Python loop
(`autopilot.loop`), so the same bits (tests/test_native.py compares the two loops' logs).

The pointers are read from the objects' memory, at the offsets of the jsbsim wheel this
project pins (1.3.3's ``python/jsbsim.pyx.in``: ``FGFDMExec`` holds ``baseptr`` and
``thisptr``, the same pointer, after the object header; ``FGPropertyNode`` its
``SGSharedPtr`` after the header and the Cython vtable). Before they are used, `bind`
checks what can be checked without calling through them: the jsbsim version, the object
sizes, the two FGFDMExec words equal, the word before each node's pointer the same in every
node (the class's vtable, where the layout puts it) and the pointers all different; then each
node's value read through its pointer must equal its Python read, bit for bit. That last
check calls C++ through the pointers, so it checks the values, not the layout: a wrong
layout would crash there rather than fall back, which is why the version comes first.
Anything else (another jsbsim, a platform whose library does not export the symbols,
``NUMBA_DISABLE_JIT``) gives None, and the loop flies through the Python API as before.

The linearisation's engine settling (`autopilot.plant.linearise`: 200 steps a finite
difference, each the initial conditions, the two commands, ``RunIC()`` and ``Run()``) goes the
same way: `bind_held` checks its nodes as `bind` does and `run_held` makes a settling's calls
in one compiled call, ``FGFDMExec::RunIC()`` the fourth entry point (tests/test_native.py
compares every property of the session and the models with the Python loop's).

One difference remains: the Python wrapper turns a C++ exception thrown by ``Run()`` or
``RunIC()`` into a Python one, and a compiled caller cannot. JSBSim throws there for
configuration errors met while a model loads (`autopilot.plant.session` loads and checks the
model before any of this), so a flight does not meet it, nor a settling, whose initial
conditions are a few feet and knots from the trim its session has just found; if one did,
the process would abort.
"""

from __future__ import annotations

import ctypes
import sys

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from autopilot.config import native_loop_enabled
from autopilot.kernel_cache import kernel

__all__ = ["bind", "bind_held", "run_held", "NativeJSBSim", "get_double", "set_double", "run",
           "RUN", "GET", "SET", "FDM", "WIND", "AP_SETPOINT", "AP_ELEVATOR", "READS", "WRITES",
           "SLOTS", "H_RUN", "H_RUN_IC", "H_SET", "H_FDM", "H_NODES", "CHECKED_VERSIONS"]

#: The jsbsim wheels whose object layout below was read from their source and checked.
CHECKED_VERSIONS = ("1.3.3",)
_HEAD = object.__basicsize__                     # the PyObject header: 16 bytes on 64-bit
_FDM_SIZE = _HEAD + 3 * 8                        # baseptr, thisptr, properties_cache
_FDM_WORDS = (_HEAD, _HEAD + 8)                  # baseptr and thisptr: the same FGFDMExec*
_NODE_SIZE = _HEAD + 2 * 8                       # the vtable, the SGSharedPtr
_NODE_WORD = _HEAD + 8
_SYMBOLS = {"get": "_ZNK14SGPropertyNode14getDoubleValueEv",
            "set": "_ZN14SGPropertyNode14setDoubleValueEd",
            "run": "_ZN6JSBSim9FGFDMExec3RunEv",
            "run_ic": "_ZN6JSBSim9FGFDMExec5RunICEv"}

#: The layout of a run's ``jsb`` array (int64): the three functions' addresses, the
#: FGFDMExec, the nodes the loop reads (`autopilot.loop._READ`, in order) and writes
#: (elevator, throttle, aileron, rudder commands), then the nodes of the optional parts
#: (0: not flown): the vertical wind of a gust, and jsbsim-ap's altitude setpoint and
#: elevator command.
RUN, GET, SET, FDM = range(4)
READS = 4
N_READS = 17
WRITES = READS + N_READS
WIND = WRITES + 4
AP_SETPOINT = WIND + 1
AP_ELEVATOR = WIND + 2
SLOTS = WIND + 3

#: The layout of `bind_held`'s array (int64): ``FGFDMExec::Run()``, ``FGFDMExec::RunIC()``,
#: ``SGPropertyNode::setDoubleValue``, the FGFDMExec, then the nodes `run_held` writes.
H_RUN, H_RUN_IC, H_SET, H_FDM, H_NODES = range(5)


def _word(obj, offset: int) -> int:
    return ctypes.c_void_p.from_address(id(obj) + offset).value or 0


def _functions() -> dict[str, int] | None:
    """The functions' addresses in the loaded jsbsim library, or None."""
    import jsbsim

    if jsbsim.__version__ not in CHECKED_VERSIONS or sys.maxsize <= 2 ** 32 or _HEAD != 16:
        return None
    try:
        lib = ctypes.CDLL(jsbsim._jsbsim.__file__)
        return {k: ctypes.cast(lib[name], ctypes.c_void_p).value for k, name in _SYMBOLS.items()}
    except (OSError, AttributeError, KeyError):
        return None


_FUNCTIONS: dict[str, int] | None | bool = False   # not looked up yet


class NativeJSBSim:
    """One run's ``jsb`` array and the Python objects whose pointers it holds (kept alive:
    a node's C++ object lives as long as its wrapper)."""

    def __init__(self, jsb: np.ndarray, keep: list) -> None:
        self.jsb = jsb
        self._keep = keep


def bind(fdm, reads, writes, *, wind=None, ap_setpoint=None,
         ap_elevator=None) -> NativeJSBSim | None:
    """The run's ``jsb`` array for these FGPropertyNode objects, or None when the native
    loop is not available here or a check fails (the loop then uses the Python API).

    ``AUTOPILOT_NATIVE=0`` in the environment turns it off (for comparisons;
    `autopilot.config.native_loop_enabled`).
    """
    if len(reads) != N_READS or len(writes) != 4 or (ap_setpoint is None) != (ap_elevator is None):
        return None
    nodes = list(reads) + list(writes) + [wind, ap_setpoint, ap_elevator]
    found = _pointers(fdm, nodes)
    if found is None:
        return None
    fn, this, ptrs = found
    jsb = np.zeros(SLOTS, dtype=np.int64)
    jsb[RUN], jsb[GET], jsb[SET], jsb[FDM] = fn["run"], fn["get"], fn["set"], this
    jsb[READS:] = ptrs
    return NativeJSBSim(jsb, [fdm, *nodes])


def bind_held(fdm, nodes) -> NativeJSBSim | None:
    """`run_held`'s array for these FGPropertyNode objects (`H_RUN` ... `H_NODES`), or None
    where `bind` would give None (the caller then makes the same calls through the Python
    API)."""
    nodes = list(nodes)
    if not nodes or any(nd is None for nd in nodes):
        return None
    found = _pointers(fdm, nodes)
    if found is None:
        return None
    fn, this, ptrs = found
    jsb = np.zeros(H_NODES + len(ptrs), dtype=np.int64)
    jsb[H_RUN], jsb[H_RUN_IC], jsb[H_SET], jsb[H_FDM] = fn["run"], fn["run_ic"], fn["set"], this
    jsb[H_NODES:] = ptrs
    return NativeJSBSim(jsb, [fdm, *nodes])


def _pointers(fdm, nodes: list) -> tuple[dict[str, int], int, list[int]] | None:
    """(the functions' addresses, the FGFDMExec's C++ pointer, each node's: 0 for None) after
    the checks of `bind`, or None."""
    global _FUNCTIONS
    import jsbsim
    from numba.core.config import DISABLE_JIT

    if not native_loop_enabled() or DISABLE_JIT:
        return None
    if _FUNCTIONS is False:
        _FUNCTIONS = _functions()
    fn = _FUNCTIONS
    if not fn:
        return None
    if not isinstance(fdm, jsbsim.FGFDMExec) or jsbsim.FGFDMExec.__basicsize__ != _FDM_SIZE \
            or jsbsim.FGPropertyNode.__basicsize__ != _NODE_SIZE:
        return None
    this = [_word(fdm, off) for off in _FDM_WORDS]
    if not this[0] or this[0] != this[1] or this[0] % 8:
        return None
    ptrs = []
    vtables = set()
    for nd in nodes:
        if nd is None:
            ptrs.append(0)
            continue
        if type(nd) is not jsbsim.FGPropertyNode:
            return None
        vtables.add(_word(nd, _HEAD))      # the word before the pointer: the class's vtable
        p = _word(nd, _NODE_WORD)
        if not p or p % 8:
            return None
        ptrs.append(p)
    named = [p for p in ptrs if p]
    if len(set(named)) != len(named) or len(vtables) != 1 or 0 in vtables:
        return None
    get = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_void_p)(fn["get"])
    for nd, p in zip(nodes, ptrs):
        if nd is not None:
            a, b = np.float64(get(p)), np.float64(nd.get_double_value())
            if a.tobytes() != b.tobytes():
                return None
    return fn, this[0], ptrs


# -- the calls, for numba: the addresses are arguments, so the machine code caches ----------

_PTR = ir.IntType(8).as_pointer()


@intrinsic
def get_double(typingctx, fn, node):
    """``SGPropertyNode::getDoubleValue() const`` at address fn, on the node at address node."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(ir.DoubleType(), [_PTR]).as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], _PTR)])
    return types.float64(types.int64, types.int64), codegen


@intrinsic
def set_double(typingctx, fn, node, value):
    """``SGPropertyNode::setDoubleValue(double)``: its bool, as 0 or 1."""
    def codegen(context, builder, signature, args):
        fty = ir.FunctionType(ir.IntType(8), [_PTR, ir.DoubleType()])
        f = builder.inttoptr(args[0], fty.as_pointer())
        ok = builder.call(f, [builder.inttoptr(args[1], _PTR), args[2]])
        return builder.zext(ok, ir.IntType(64))
    return types.int64(types.int64, types.int64, types.float64), codegen


@intrinsic
def run(typingctx, fn, fdm):
    """``JSBSim::FGFDMExec::Run()``: its bool, as 0 or 1."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(ir.IntType(8), [_PTR]).as_pointer())
        return builder.zext(builder.call(f, [builder.inttoptr(args[1], _PTR)]), ir.IntType(64))
    return types.int64(types.int64, types.int64), codegen


@kernel
def run_held(jsb, values, steps):
    """``steps`` times: write ``values`` to `bind_held`'s nodes in order, ``RunIC()``,
    ``Run()``, their results unread: the calls that ``fdm[name] = value`` for each,
    ``fdm.run_ic()`` and ``fdm.run()`` end in through the Python API (its
    ``SetPropertyValue`` is the node's ``setDoubleValue``), for the linearisation's engine
    settling (`autopilot.plant.linearise`). A value for each node, or ValueError: the
    nodes' pointers are read unchecked."""
    n = values.size
    if n != jsb.size - H_NODES:
        raise ValueError("run_held: expected one value for each of bind_held's nodes")
    for _ in range(steps):
        for i in range(n):
            set_double(jsb[H_SET], jsb[H_NODES + i], values[i])
        run(jsb[H_RUN_IC], jsb[H_FDM])
        run(jsb[H_RUN], jsb[H_FDM])
