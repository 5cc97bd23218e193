"""The log's chunk packing as a compiled kernel (issue 14): whole frames of CDR messages
written straight into the chunk's bytes.

`RunLogWriter.write_rows` fills a block of frames from a template that holds every byte
that is the same in each frame (opcodes, record lengths, channel ids, the CDR header), then
calls `pack_topic` once a data topic for the bytes that change: the message's sequence, its
two times and its values. The layout is the writer's (`autopilot.log.writer._frame_layout`,
MCAP's Message record): at a message's offset, op (1 byte), record length (8), channel (2),
sequence (4), log time (8), publish time (8), the CDR header (4), the float64 values. The
stores are the machine's, little-endian as MCAP and CDR_LE require only on a little-endian
machine, so the writer packs with numpy elsewhere; the same bytes either way, and under
``NUMBA_DISABLE_JIT=1`` the same source runs through ``struct`` (tests/test_frame.py).
"""

from __future__ import annotations

import struct

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core.config import DISABLE_JIT
from numba.extending import intrinsic

__all__ = ["pack_topic", "SEQUENCE", "LOG_TIME", "PUBLISH_TIME", "VALUES"]

#: Byte offsets of the changing fields inside a Message record.
SEQUENCE = 1 + 8 + 2
LOG_TIME = SEQUENCE + 4
PUBLISH_TIME = LOG_TIME + 8
VALUES = PUBLISH_TIME + 8 + 4


def _store_py(buf, pos, value):
    """`_store` as plain Python (``NUMBA_DISABLE_JIT=1`` runs `pack_topic` through it)."""
    fmt = "<d" if isinstance(value, (float, np.floating)) else \
        "<I" if isinstance(value, np.uint32) else "<q"
    struct.pack_into(fmt, buf, pos, value)


@intrinsic
def _store(typingctx, buf, pos, value):
    """Store ``value`` (its own machine type) at byte ``pos`` of the uint8 array ``buf``,
    unaligned: a Message's fields sit at odd offsets."""
    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        ty = context.get_value_type(signature.args[2])
        store = builder.store(args[2], builder.bitcast(ptr, ty.as_pointer()))
        store.align = 1
        return context.get_dummy_value()
    return types.none(buf, types.intp, value), codegen


if DISABLE_JIT:
    _store = _store_py  # noqa: F811


@njit(cache=True)
def pack_topic(block, frame_bytes, offset, t_ns, seq0, rows, index, base):
    """Frames 0 .. m - 1 of one topic into ``block`` (uint8, m x frame_bytes, the template's
    bytes already in it): frame i's message at ``i * frame_bytes + offset`` gets sequence
    ``seq0 + i``, log and publish time ``t_ns[i]`` and the values of ``rows[i]``; ``index``
    (m, 2) int64 gets the chunk's message index entries, (t_ns[i], its offset in the chunk,
    ``base`` being the block's). The caller checks the sizes; nothing here does."""
    m = t_ns.shape[0]
    nf = rows.shape[1]
    for i in range(m):
        b = i * frame_bytes + offset
        index[i, 0] = t_ns[i]
        index[i, 1] = base + b
        _store(block, b + SEQUENCE, np.uint32(seq0 + i))
        t = t_ns[i]
        _store(block, b + LOG_TIME, t)
        _store(block, b + PUBLISH_TIME, t)
        v = b + VALUES
        for j in range(nf):
            _store(block, v + 8 * j, rows[i, j])
