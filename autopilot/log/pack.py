"""The log's chunks packed, and written, by compiled kernels (issue 14): whole frames of CDR
messages written straight into the chunk's bytes.

`RunLogWriter.write_rows` fills a block of frames from a template that holds every byte
that is the same in each frame (opcodes, record lengths, channel ids, the CDR header), then
calls `pack_topic` once a data topic for the bytes that change: the message's sequence, its
two times and its values. A whole uncompressed chunk is `write_chunk`: the Chunk record's
head, the template, `pack_topic` a topic, the Message Index records, the CRC-32 (zlib's) and
the write (libc's), called through their addresses (`native_io`), so that the compiled frame
loop (`autopilot.frame.fly_truth`) writes its chunks where it flies, without returning to
Python a chunk. The layout is the writer's (`autopilot.log.writer._frame_layout`, MCAP's
Message record): at a message's offset, op (1 byte), record length (8), channel (2),
sequence (4), log time (8), publish time (8), the CDR header (4), the float64 values. The
stores are the machine's, little-endian as MCAP and CDR_LE require only on a little-endian
machine, so the writer packs with numpy elsewhere; the same bytes either way, and under
``NUMBA_DISABLE_JIT=1`` the same source runs through ``struct``, ``zlib`` and ``os.write``
(tests/test_frame.py).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
import zlib

import numpy as np
from llvmlite import ir
from numba import types
from numba.core.config import DISABLE_JIT
from numba.extending import intrinsic

from autopilot.kernel_cache import kernel

__all__ = ["pack_topic", "write_chunk", "chunk_bytes", "native_io", "times_in_order",
           "CHUNK_HEAD", "INDEX_HEAD", "CRC32", "WRITE", "ERRNO", "L_OFFSET", "L_CHANNEL",
           "L_LO", "L_HI", "W_LOGGED", "W_PER_CHUNK", "W_COPIED", "W_ERR", "W_DONE",
           "W_FD", "W_ON", "W_FRAME_BYTES", "W_SLOTS", "SEQUENCE", "LOG_TIME", "PUBLISH_TIME",
           "VALUES"]

#: Byte offsets of the changing fields inside a Message record.
SEQUENCE = 1 + 8 + 2
LOG_TIME = SEQUENCE + 4
PUBLISH_TIME = LOG_TIME + 8
VALUES = PUBLISH_TIME + 8 + 4


def _store_py(buf, pos, value):
    """`_store` as plain Python (``NUMBA_DISABLE_JIT=1`` runs `pack_topic` through it)."""
    fmt = "<d" if isinstance(value, (float, np.floating)) else \
        _PY_FORMATS.get(type(value), "<q")
    struct.pack_into(fmt, buf, pos, value)


_PY_FORMATS = {np.uint8: "<B", np.uint16: "<H", np.uint32: "<I"}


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


_PTR = ir.IntType(8).as_pointer()
_I32, _I64 = ir.IntType(32), ir.IntType(64)


def _at(context, builder, aryty, ary, pos):
    return builder.gep(context.make_array(aryty)(context, builder, ary).data, [pos])


@intrinsic
def _crc32(typingctx, fn, buf, pos, n):
    """zlib's ``crc32(0, buf + pos, n)`` at address fn."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(_I64, [_I64, _PTR, _I32]).as_pointer())
        return builder.call(f, [_I64(0), _at(context, builder, signature.args[1], args[1],
                                             args[2]), builder.trunc(args[3], _I32)])
    return types.int64(types.int64, buf, types.intp, types.intp), codegen


@intrinsic
def _write(typingctx, fn, fd, buf, pos, n):
    """libc's ``write(fd, buf + pos, n)`` at address fn: bytes written, or -1."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(_I64, [_I32, _PTR, _I64]).as_pointer())
        return builder.call(f, [builder.trunc(args[1], _I32),
                                _at(context, builder, signature.args[2], args[2], args[3]),
                                args[4]])
    return types.int64(types.int64, types.int64, buf, types.intp, types.intp), codegen


@intrinsic
def _errno(typingctx, fn):
    """The thread's errno, through libc's ``__errno_location()`` at address fn."""
    def codegen(context, builder, signature, args):
        f = builder.inttoptr(args[0], ir.FunctionType(_I32.as_pointer(), []).as_pointer())
        return builder.sext(builder.load(builder.call(f, [])), _I64)
    return types.int64(types.int64), codegen


_PY_ERRNO = [0]


def _crc32_py(fn, buf, pos, n):
    return zlib.crc32(memoryview(buf)[pos:pos + n])


def _write_py(fn, fd, buf, pos, n):
    try:
        return os.write(fd, memoryview(buf)[pos:pos + n])
    except OSError as exc:
        _PY_ERRNO[0] = exc.errno or 5
        return -1


def _errno_py(fn):
    return _PY_ERRNO[0]


if DISABLE_JIT:
    _store = _store_py  # noqa: F811
    _crc32, _write, _errno = _crc32_py, _write_py, _errno_py  # noqa: F811


def native_io() -> np.ndarray | None:
    """``io`` for `write_chunk`: the three functions' addresses in this process (zlib's
    library, the one Python's zlib module is linked to, and libc), checked by a CRC of a
    probe taken both ways; zeros under ``NUMBA_DISABLE_JIT``; None where they are not
    found (the writer then packs its chunks in Python, `RunLogWriter._close_chunk`)."""
    global _IO
    if _IO is not False:
        return _IO
    _IO = None
    if DISABLE_JIT:
        _IO = np.zeros(3, dtype=np.int64)
        return _IO
    try:
        libz = ctypes.CDLL(ctypes.util.find_library("z") or "libz.so.1")
        libc = ctypes.CDLL(None)
        addr = [ctypes.cast(f, ctypes.c_void_p).value
                for f in (libz.crc32, libc.write, libc.__errno_location)]
    except (OSError, AttributeError):
        return None
    if not all(addr):
        return None
    io = np.array(addr, dtype=np.int64)
    probe = np.frombuffer(bytes(range(256)) * 5, dtype=np.uint8)
    if _probe_crc(io, probe) != zlib.crc32(probe.tobytes()):
        return None
    _IO = io
    return io


_IO: np.ndarray | None | bool = False      # not looked up yet


@kernel
def _probe_crc(io, buf):
    return _crc32(io[CRC32], buf, 0, buf.shape[0])


@kernel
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


#: A Chunk record's head, uncompressed: opcode, record length, start and end time, records'
#: size, their CRC-32, the compression name's length (0: none), the records' length.
CHUNK_HEAD = 1 + 8 + 8 + 8 + 8 + 4 + 4 + 8
#: A Message Index record's head: opcode, record length, channel id, the pairs' byte length.
INDEX_HEAD = 1 + 8 + 2 + 4
_CHUNK_OP, _INDEX_OP = 0x06, 0x07            # mcap.opcode.Opcode.CHUNK, MESSAGE_INDEX
_EINTR = 4
#: The layout of ``io`` (int64): the addresses of zlib's ``crc32`` and libc's ``write`` and
#: ``__errno_location``, or zeros where `write_chunk` runs as Python (``NUMBA_DISABLE_JIT``).
CRC32, WRITE, ERRNO = range(3)
#: The slots of a writer's state ``wl`` (int64) that the frame loop and `write_chunk` share
#: (`autopilot.log.writer.RunLogWriter.direct`): the frames on disk, a full chunk's frames,
#: the frames whose constant bytes the chunk buffer holds, a failed write's errno and the
#: bytes it wrote, the file descriptor, whether the loop writes the chunks, a frame's bytes.
W_LOGGED, W_PER_CHUNK, W_COPIED, W_ERR, W_DONE, W_FD, W_ON, W_FRAME_BYTES = range(8)
W_SLOTS = 8
#: Columns of a chunk's layout ``lay`` (int64, a row a topic): the message's offset in a
#: frame, its channel id, and the first and last + 1 columns of its values in ``src``.
L_OFFSET, L_CHANNEL, L_LO, L_HI = range(4)


@kernel
def chunk_bytes(m, frame_bytes, ntopics):
    """The bytes `write_chunk` writes for m frames: the Chunk record, then a Message Index
    record a topic."""
    return CHUNK_HEAD + m * frame_bytes + ntopics * (INDEX_HEAD + 16 * m)


@kernel
def write_chunk(out, template, copy, frame_bytes, lay, t_ns, seq0, src, row0, fd, io):
    """A whole uncompressed chunk of m frames packed into ``out`` and written to the file
    descriptor ``fd``: (0, bytes written), or (errno, bytes written before the error).

    The same bytes as `RunLogWriter._close_chunk` writes for these frames: the Chunk record
    (its head, then the messages: the template's bytes, copied only when ``copy``, as they
    stay in ``out`` from one chunk to the next, and each topic's fields by `pack_topic` from
    rows ``row0 .. row0 + m - 1`` of ``src``, sequences from ``seq0``), then each topic's
    Message Index record. The CRC-32 is zlib's and the write libc's, called through ``io``,
    so the frame loop writes its chunks without leaving compiled code (``autopilot.frame``);
    a write cut short by a signal goes on where it stopped."""
    m = t_ns.shape[0]
    size = m * frame_bytes
    at = CHUNK_HEAD
    stride = INDEX_HEAD + 16 * m
    index_at = at + size
    if copy:
        out[at:index_at] = template[:size]
    for c in range(lay.shape[0]):
        ia = index_at + c * stride
        _store(out, ia, np.uint8(_INDEX_OP))
        _store(out, ia + 1, np.int64(stride - 9))
        _store(out, ia + 9, np.uint16(lay[c, L_CHANNEL]))
        _store(out, ia + 11, np.uint32(16 * m))
        pack_topic(out, at, frame_bytes, lay[c, L_OFFSET], t_ns, seq0,
                   src[row0:row0 + m, lay[c, L_LO]:lay[c, L_HI]], out, ia + INDEX_HEAD, 0)
    crc = _crc32(io[CRC32], out, at, size)
    _store(out, 0, np.uint8(_CHUNK_OP))
    _store(out, 1, np.int64(CHUNK_HEAD - 9 + size))
    _store(out, 9, t_ns[0])
    _store(out, 17, t_ns[m - 1])
    _store(out, 25, np.int64(size))
    _store(out, 33, np.uint32(crc))
    _store(out, 37, np.uint32(0))
    _store(out, 41, np.int64(size))
    total = index_at + lay.shape[0] * stride
    done = 0
    while done < total:
        r = _write(io[WRITE], fd, out, done, total - done)
        if r > 0:
            done += r
            continue
        e = _errno(io[ERRNO]) if r < 0 else 5     # a write of nothing: EIO
        if e != _EINTR:
            return e, done
    return 0, total


@kernel
def times_in_order(t_ns):
    """Whether the int64 times are non-negative and never decrease."""
    if t_ns.shape[0] and t_ns[0] < 0:
        return False
    for i in range(1, t_ns.shape[0]):
        if t_ns[i] < t_ns[i - 1]:
            return False
    return True
