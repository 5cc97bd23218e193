"""The log's chunk packing as a compiled kernel (issue 14): whole frames of CDR messages
written straight into the chunk's bytes.

`RunLogWriter.write_rows` fills a block of frames from a template that holds every byte
that is the same in each frame (opcodes, record lengths, channel ids, the CDR header), then
calls `pack_topic` once a data topic for the bytes that change: the message's sequence, its
two times and its values. A whole chunk, as the frame loop writes them, is `pack_chunk`:
the template, `pack_topic` a topic and the message indexes, straight into the bytes that go to
disk. The layout is the writer's (`autopilot.log.writer._frame_layout`,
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

__all__ = ["pack_topic", "pack_chunk", "times_in_order", "SEQUENCE", "LOG_TIME", "PUBLISH_TIME", "VALUES"]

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
def pack_topic(block, at, frame_bytes, offset, t_ns, seq0, rows, index, index_at, base):
    """Frames 0 .. m - 1 of one topic into ``block`` (uint8, the template's bytes already in
    it from byte ``at``, m x frame_bytes): frame i's message at ``at + i * frame_bytes +
    offset`` gets sequence ``seq0 + i``, log and publish time ``t_ns[i]`` and the values of
    ``rows[i]``; the chunk's message index entries, (t_ns[i], the message's offset in the
    chunk, ``base`` being the block's), go to ``index`` (uint8) from byte ``index_at`` as
    int64 pairs. The caller checks the sizes; nothing here does."""
    m = t_ns.shape[0]
    nf = rows.shape[1]
    for i in range(m):
        b = i * frame_bytes + offset
        t = t_ns[i]
        _store(index, index_at + 16 * i, t)
        _store(index, index_at + 16 * i + 8, np.int64(base + b))
        b += at
        _store(block, b + SEQUENCE, np.uint32(seq0 + i))
        _store(block, b + LOG_TIME, t)
        _store(block, b + PUBLISH_TIME, t)
        v = b + VALUES
        for j in range(nf):
            _store(block, v + 8 * j, rows[i, j])


@njit(cache=True)
def pack_chunk(out, at, template, copy, frame_bytes, offsets, t_ns, seq0, rows, index_at,
               index_stride):
    """A whole chunk of m frames (`RunLogWriter.write_rows`' common case) into ``out``: the
    template's first ``copy`` frames at byte ``at`` (0 when the m frames' constant bytes are
    there already), then every topic's fields by `pack_topic` (``rows[c]`` is topic c's, at
    ``offsets[c]`` in a frame), topic c's message index entries from byte ``index_at + c *
    index_stride``. The record heads around them are the writer's."""
    size = copy * frame_bytes
    out[at:at + size] = template[:size]
    for c in range(len(rows)):
        pack_topic(out, at, frame_bytes, offsets[c], t_ns, seq0, rows[c], out,
                   index_at + c * index_stride, 0)


@njit(cache=True)
def times_in_order(t_ns):
    """Whether the int64 times are non-negative and never decrease."""
    if t_ns.shape[0] and t_ns[0] < 0:
        return False
    for i in range(1, t_ns.shape[0]):
        if t_ns[i] < t_ns[i - 1]:
            return False
    return True
