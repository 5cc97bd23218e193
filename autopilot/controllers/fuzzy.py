"""Mamdani fuzzy inference of the fuzzy-PID gain corrections (paper section 3.2, Fig. 3-5, Table 3).

The inputs are the error e and its rate de, each already scaled by the caller onto the
normalised universe [-1, 1] (values beyond it are clipped: the outer sets NB and PB are open
shoulders). The outputs are the gain corrections dKp, dKi, dKd on the same universe, with the
same seven sets (Fig. 5). Inference: AND = min, implication = min (clip), aggregation = max,
centroid defuzzification.

The centroid is computed in closed form, not on a sampled output universe: the sets form a
trapezoid partition in which only neighbours overlap, so the aggregated set is piecewise
linear with kinks that can be located exactly on every ramp (`aggregated_centroid`). A sampled
universe converges to this value (error O(h**2) in the sampling step h, about 1e-4 at
h = 0.005); scikit-fuzzy is the oracle in the tests.

`FuzzySurface` precomputes the engine on a grid over (e, de) and looks it up by bilinear
interpolation in plain Python floats, for the frame loop.

The sets and rules as data (`Partition`, `RuleTable`, their parsers and checks, a profile's
`FuzzyConfig`) are `autopilot.fuzzy_sets`, below the profile that reads them; re-exported here.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from autopilot import fuzzy_sets
from autopilot.controllers import fast
from autopilot.errors import ConfigError
from autopilot.files import CacheWarning, default_cache_dir, write_npz
from autopilot.kernel_cache import sources_stamp
# The sets and rules as data live below the profile that reads them; re-exported here.
from autopilot.fuzzy_sets import (DEFAULT_GRID_POINTS, DEFAULT_PARTITION, GAINS, LABELS,
                                  FuzzyConfig, Partition, RuleTable, load_rule_table,
                                  parse_rule_table, partition_from_corners)

__all__ = [
    "LABELS",
    "GAINS",
    "Partition",
    "DEFAULT_PARTITION",
    "RuleTable",
    "parse_rule_table",
    "load_rule_table",
    "FuzzyEngine",
    "aggregated_centroid",
    "FuzzySurface",
    "DEFAULT_GRID_POINTS",
    "SURFACE_ERROR_BOUND",
    "FROM_SETTINGS",
    "surface_cache_dir",
    "surface_definition",
    "default_surface",
    "FuzzyConfig",
    "partition_from_corners",
    "config_engine",
    "config_surface",
]


class FuzzyEngine:
    """Exact Mamdani inference of (dKp, dKi, dKd) from normalised (e, de), vectorised.

    Rule strength ``w_ij = min(mu_i(e), mu_j(de))`` (AND = min); each output set is clipped at
    the largest strength among the rules concluding it (implication = min, aggregation = max);
    the output is the centroid of the aggregated set.

    The centroid is exact, in closed form (`aggregated_centroid`).

    Parameters
    ----------
    rules : RuleTable
        Table 3.
    partition : Partition
        Input sets of e (Fig. 4), and of de unless `de_partition` is given.
    de_partition : Partition, optional
        Input sets of de; the sets of e by default.
    output_partition : Partition, optional
        Output sets of dKp, dKi, dKd (Fig. 5); the sets of e by default.

    The rules' set names must be the partitions' (rows e, columns de, cells the outputs).
    """

    def __init__(
        self,
        rules: RuleTable,
        *,
        partition: Partition = DEFAULT_PARTITION,
        de_partition: Partition | None = None,
        output_partition: Partition | None = None,
    ) -> None:
        if not isinstance(rules, RuleTable):
            raise ConfigError(f"FuzzyEngine rules = {rules!r}; expected a RuleTable")
        for name, sets in (("partition", partition), ("de_partition", de_partition),
                           ("output_partition", output_partition)):
            if not isinstance(sets, Partition) and (sets is not None or name == "partition"):
                raise ConfigError(f"FuzzyEngine {name} = {sets!r}; expected a Partition")
        self.rules = rules
        self.partition = partition
        self.de_partition = partition if de_partition is None else de_partition
        self.output_partition = partition if output_partition is None else output_partition
        for name, sets, labels in (("e", self.partition, rules.e_labels),
                                   ("de", self.de_partition, rules.de_labels),
                                   ("output", self.output_partition, rules.out_labels)):
            if sets.labels != labels:
                raise ConfigError(
                    f"FuzzyEngine: the rules' {name} sets are {' '.join(labels)}; the "
                    f"partition's are {' '.join(sets.labels)}; expected the same names"
                )
        n_rules = self.partition.size * self.de_partition.size
        cons = rules.consequents().reshape(n_rules, len(GAINS))
        # Per output: rule order sorted by concluded set, so that one reduceat takes the max
        # strength of each set's rules.
        self._groups = []
        for o in range(len(GAINS)):
            order = np.argsort(cons[:, o], kind="stable")
            sets, starts = np.unique(cons[order, o], return_index=True)
            self._groups.append((order, sets, starts))
        self._coefficients = _centroid_coefficients(self.output_partition)
        single = _centroid_kernel(np.eye(self.output_partition.size), self._coefficients)
        #: Centroids of the first and the last output set (NB, PB) fired alone and fully: the
        #: bounds of every output for sets like the default ones (whose PB centroid lies on
        #: the PB plateau).
        self.output_range: tuple[float, float] = (float(single[0]), float(single[-1]))

    def strengths(self, e: ArrayLike, de: ArrayLike) -> NDArray[np.float64]:
        """Clip level of every output set.

        Parameters
        ----------
        e, de : (...) array_like
            Normalised error and error rate (broadcast together; clipped onto [-1, 1]).

        Returns
        -------
        (..., 3, m_out) ndarray
            ``W[..., o, k]``: the max strength of the rules concluding output set k for
            output ``GAINS[o]``; 0 when no rule fires it.
        """
        W, shape = self._strengths(e, de)
        return np.moveaxis(W, -1, 0).reshape(shape + (len(GAINS), self.output_partition.size))

    def evaluate(self, e: ArrayLike, de: ArrayLike) -> NDArray[np.float64]:
        """Gain corrections (dKp, dKi, dKd) at (e, de).

        Parameters
        ----------
        e, de : (...) array_like
            Normalised error and error rate (broadcast together; clipped onto [-1, 1]).

        Returns
        -------
        (..., 3) ndarray
            dKp, dKi, dKd, each within `output_range`.
        """
        W, shape = self._strengths(e, de)
        c = self._coefficients
        out = np.stack([_centroid_kernel(W[o], c) for o in range(len(GAINS))], axis=-1)
        return out.reshape(shape + (len(GAINS),))

    def _strengths(
        self, e: ArrayLike, de: ArrayLike
    ) -> tuple[NDArray[np.float64], tuple[int, ...]]:
        """Clip levels as a (3, m_out, M) array (inputs last: contiguous for the ufuncs)."""
        e, de = np.broadcast_arrays(np.asarray(e, dtype=float), np.asarray(de, dtype=float))
        for name, x in (("e", e), ("de", de)):
            bad = np.isnan(x)
            if bad.any():
                raise ConfigError(
                    f"FuzzyEngine: {name} has {int(bad.sum())} NaN value(s); expected numbers "
                    "(values beyond [-1, 1] are clipped)"
                )
        mu_e = self.partition.membership(e.reshape(-1)).T
        mu_de = self.de_partition.membership(de.reshape(-1)).T
        # AND = min (rule strengths, rows e-major like Table 3).
        w = np.minimum(mu_e[:, None, :], mu_de[None, :, :]).reshape(len(mu_e) * len(mu_de), -1)
        W = np.zeros((len(GAINS), self.output_partition.size, w.shape[1]))
        for o, (order, sets, starts) in enumerate(self._groups):
            # Aggregation = max over the rules that conclude the same set.
            W[o, sets] = np.maximum.reduceat(w[order], starts, axis=0)
        return W, e.shape


def aggregated_centroid(
    W: ArrayLike, *, partition: Partition = DEFAULT_PARTITION
) -> NDArray[np.float64]:
    """Centroid of the aggregated output set ``max_k min(W_k, mu_k(y))``, in closed form.

    On the plateau of set k the aggregated membership is ``W_k``; on the ramp ``[p, q]``
    from set k to set k + 1, with ``t = (y - p) / (q - p)``, it is
    ``max(min(A, 1 - t), min(B, t))`` (``A = W_k``, ``B = W_{k+1}``): a falling and a rising
    piece that cross once, so its area and first moment are sums of exact integrals of
    constants and linear pieces.

    Parameters
    ----------
    W : (..., m) array_like
        Clip level of each output set, in [0, 1], not all zero (m sets: 7 by default).
    partition : Partition
        The output sets.

    Returns
    -------
    (...) ndarray
        The centroid, in ``[-1, 1]``.

    Raises
    ------
    ConfigError
        W has the wrong shape, values outside [0, 1] or an all-zero row.
    """
    W = np.asarray(W, dtype=float)
    m = partition.size
    if W.ndim == 0 or W.shape[-1] != m:
        raise ConfigError(f"aggregated_centroid: W has shape {W.shape}; expected (..., {m})")
    flat = W.reshape(-1, m)
    if not ((flat >= 0.0) & (flat <= 1.0)).all():
        raise ConfigError("aggregated_centroid: W has values outside [0, 1]; expected clip levels")
    if not flat.any(axis=1).all():
        raise ConfigError(
            "aggregated_centroid: W has an all-zero row; the centroid of an empty set is undefined"
        )
    return _centroid_kernel(flat.T, _centroid_coefficients(partition)).reshape(W.shape[:-1])


def _centroid_coefficients(partition: Partition) -> tuple[NDArray[np.float64], ...]:
    """Plateau and ramp lengths and lever arms of `_centroid_kernel`."""
    plateaus = partition.plateaus
    ramps = partition.ramps
    Lp = plateaus[:, 1] - plateaus[:, 0]
    Lr = ramps[:, 1] - ramps[:, 0]
    return (Lp, Lp * plateaus.mean(axis=1), Lr, Lr * ramps[:, 0], Lr**2)


def _centroid_kernel(
    W: NDArray[np.float64], coefficients: tuple[NDArray[np.float64], ...]
) -> NDArray[np.float64]:
    """`aggregated_centroid` for (m, M) clip levels (inputs last: contiguous ufuncs) -> (M,)."""
    Lp, Lp_mid, Lr, Lr_p, Lr2 = coefficients
    area = Lp @ W
    moment = Lp_mid @ W
    A = W[:-1]
    B = W[1:]
    # The falling piece min(A, 1 - t) and the rising piece min(B, t) cross once, at the
    # level min(A, B, 1/2): at t = A, at t = 1 - B, or at t = 1/2 (ties give equal areas).
    ts = np.where(A < np.minimum(B, 0.5), A, np.where(B < np.minimum(A, 0.5), 1.0 - B, 0.5))
    # [0, ts]: min(A, 1 - t), flat at A up to t1 = 1 - A, then 1 - t.
    t1 = np.minimum(ts, 1.0 - A)
    s2 = ts * ts - t1 * t1
    s3 = ts**3 - t1**3
    a_t = A * t1 + (ts - t1) - 0.5 * s2
    m_t = 0.5 * A * t1 * t1 + 0.5 * s2 - s3 / 3.0
    # [ts, 1]: min(B, t), rising as t up to t2 = B, then flat at B.
    t2 = np.maximum(ts, B)
    a_t += 0.5 * (t2 * t2 - ts * ts) + B * (1.0 - t2)
    m_t += (t2**3 - ts**3) / 3.0 + 0.5 * B * (1.0 - t2 * t2)
    # Back to the universe: y = p + L t.
    area += Lr @ a_t
    moment += Lr_p @ a_t + Lr2 @ m_t
    return moment / area


#: Bound on |surface - exact engine| for the default partition, Table 3 and
#: `DEFAULT_GRID_POINTS`: the largest error found on 8 x 8 points inside every grid cell is
#: 0.0137 (dKd; 0.0079 for dKp and dKi), about 0.8 % of the output span; tested on random
#: inputs. A gain K0 + s dK is then within 0.015 s of the exact engine's.
SURFACE_ERROR_BOUND = 0.015


class _FromSettings:
    def __repr__(self) -> str:
        return "FROM_SETTINGS"


#: ``FuzzySurface(cache_dir=...)``'s default: `surface_cache_dir` (the notes above
#: `_code_stamp`).
FROM_SETTINGS: Any = _FromSettings()
#: Bumped when the file's layout changes.
SURFACE_FORMAT = 2
#: Bytes of surfaces kept, the most recently used (a default one is 3.9 MB, one of 2001 x
#: 2001 nodes 96 MB): a sweep over the sets stores each of its surfaces, and must not fill
#: the disk. The newest is kept whatever its size.
SURFACE_CACHE_BYTES = 256 * 2**20
_SURFACE_PREFIX = "fuzzy-surface-"
#: Environment variables that choose the arithmetic's kernels at run time (OpenBLAS's,
#: MKL's, NumPy's own dispatch): part of the platform's stamp.
_KERNEL_ENV = ("OPENBLAS_CORETYPE", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "MKL_DEBUG_CPU_TYPE",
               "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES")


class FuzzySurface:
    """The engine precomputed on an n x n grid over (e, de) in [-1, 1]**2, looked up bilinearly.

    Parameters
    ----------
    engine : FuzzyEngine
        Evaluated at every grid node.
    n : int
        Grid points per axis (step ``h = 2 / (n - 1)``). The surface is continuous but has
        kinks where min and max switch over, so the error against the engine is O(h):
        at most about 0.027 at n = 201 and 0.014 at n = 401 for Table 3 and the default
        partition, whose knots are grid lines when ``n - 1`` is a multiple of 40.
    cache_dir : path or None
        The folder of the surfaces' disk cache, whose files give the same values read instead
        of computed (the notes above `_code_stamp`); by default the user's, unless the
        cache is off (`surface_cache_dir`); None computes them and stores nothing.

    Attributes
    ----------
    values : (n, n, 3) ndarray, read-only
        ``values[i, j] = engine.evaluate(x[i], x[j])`` with ``x = linspace(-1, 1, n)``.
    table : (n * n, 3) ndarray, read-only
        The same values, a node's three gains side by side, as the compiled lookup reads them.
    inv_h : float
        ``(n - 1) / 2``, the grid's inverse step.
    output_range : tuple of float
        Smallest and largest grid value: bilinear interpolation stays within them, so every
        `lookup` does.
    """

    def __init__(self, engine: FuzzyEngine, *, n: int = DEFAULT_GRID_POINTS,
                 cache_dir: str | os.PathLike | None = FROM_SETTINGS) -> None:
        if not isinstance(n, int) or isinstance(n, bool) or n < 2:
            raise ConfigError(f"FuzzySurface n = {n!r}; expected an int >= 2")
        self.engine = engine
        self.n = n
        self.h = 2.0 / (n - 1)
        folder = surface_cache_dir() if cache_dir is FROM_SETTINGS else cache_dir
        path = _surface_path(engine, n, folder)
        values = _read_surface(path, engine, n) if path is not None else None
        #: Whether the values were read from the disk cache (else computed here).
        self.from_cache = values is not None
        if values is None:
            values = _compute_surface(engine, n)
            if path is not None:
                _write_surface(path, engine, n, values)
        values.flags.writeable = False
        self.values = values
        self.output_range: tuple[float, float] = (float(values.min()), float(values.max()))
        self.inv_h = (n - 1) / 2.0
        # (n * n, 3), C order: the table the compiled lookup reads (`fast.surface_lookup`).
        self.table = np.ascontiguousarray(values.reshape(n * n, len(GAINS)))

    def lookup(self, e: float, de: float) -> tuple[float, float, float]:
        """(dKp, dKi, dKd) at one normalised (e, de), clipped onto [-1, 1]; plain floats.

        The hot path's own lookup, `autopilot.controllers.fast.surface_lookup`.

        Raises
        ------
        ValueError
            For a NaN input.
        """
        out = fast.surface_lookup(self.table, 0, self.n, self.inv_h, float(e), float(de))
        if out[0] != out[0]:
            raise ValueError(f"FuzzySurface.lookup: e = {e!r}, de = {de!r}; expected numbers")
        return float(out[0]), float(out[1]), float(out[2])

    def evaluate(self, e: ArrayLike, de: ArrayLike) -> NDArray[np.float64]:
        """Vectorised bilinear lookup, the same interpolation as `lookup`.

        Parameters
        ----------
        e, de : (...) array_like
            Normalised inputs (broadcast together; clipped onto [-1, 1]).

        Returns
        -------
        (..., 3) ndarray
        """
        e, de = np.broadcast_arrays(np.asarray(e, dtype=float), np.asarray(de, dtype=float))
        last = self.n - 1
        x = np.clip((e + 1.0) * self.inv_h, 0.0, last)
        y = np.clip((de + 1.0) * self.inv_h, 0.0, last)
        i = np.minimum(x.astype(np.intp), last - 1)
        j = np.minimum(y.astype(np.intp), last - 1)
        fx = (x - i)[..., None]
        fy = (y - j)[..., None]
        v = self.values
        return (
            (1 - fx) * (1 - fy) * v[i, j]
            + (1 - fx) * fy * v[i, j + 1]
            + fx * (1 - fy) * v[i + 1, j]
            + fx * fy * v[i + 1, j + 1]
        )


def _compute_surface(engine: FuzzyEngine, n: int) -> NDArray[np.float64]:
    """``engine.evaluate`` at every node of the n x n grid, (n, n, 3), a chunk of rows at a
    time (`_chunks`)."""
    values = np.empty((n, n, len(GAINS)))
    for i, j in _chunks(n):
        values[i:j] = _chunk(engine, n, i, j)
    return values


def _chunks(n: int) -> list[tuple[int, int]]:
    """The grid's chunks of rows, [i, j): about 4096 nodes each, which keeps the
    intermediates in cache (measured fastest)."""
    rows = max(1, 4096 // n)
    return [(i, min(i + rows, n)) for i in range(0, n, rows)]


def _chunk(engine: FuzzyEngine, n: int, i: int, j: int) -> NDArray[np.float64]:
    """Rows i to j of the surface, computed as `_compute_surface` computes them."""
    x = np.linspace(-1.0, 1.0, n)
    return engine.evaluate(x[i:j, None], x[None, :])


# ----------------------------------------------------------------------- the surfaces' disk cache
# A surface costs about 0.5 s to compute (the default one, 401 x 401 nodes): a sixth of an
# `autopilot run`, paid again by every process that flies a fuzzy controller (each campaign
# worker, each command). So it is kept on disk, in the user's cache folder
# (`autopilot.files.default_cache_dir`, as a gain schedule built outside a campaign), one
# ``.npz`` a surface, named by the stamps of everything that determines its bits and holding
# them (SHA-256 digests):
#
# - the engine's definition: the rule table and the three partitions (their knots as exact
#   hex floats), and n;
# - the code that computes it: this module and autopilot.fuzzy_sets, as they were when this
#   module was imported (`_CODE`: a source edited since does not rename the running code's
#   surfaces);
# - what that code runs on (`_platform_stamp`): NumPy's version and build, the C library
#   (its pow), the CPU and its features, and the variables that choose BLAS's and NumPy's
#   kernels at run time (`_KERNEL_ENV`): BLAS sums the centroids with kernels that differ
#   from one CPU to another.
#
# What a key cannot name (another BLAS behind the same NumPy, say) a read still catches: the
# first and the last chunk of rows are computed again and must equal the file's, bit for bit
# (about 15 ms of the 0.5 s). A file that fails any of this or cannot be read (truncated,
# damaged, another format, definition, code or platform) is ignored with a CacheWarning and
# replaced; writes are whole or not at all (`write_npz`). A folder that cannot be made or
# named (no home) is not used, silently: the surface is computed, as without a cache. The
# folder keeps the most recently used surfaces, of any version of the code (two checkouts can
# share it), up to `SURFACE_CACHE_BYTES`, and a killed writer's temporary file goes after ten
# minutes. ``--no-cache`` (the settings' ``enabled=False``) computes and stores nothing. A
# campaign's folder is not used: nothing a campaign sets changes a surface, and in the user's
# folder every later run, campaign and tune on the machine reads it (a campaign's two workers
# would both compute it in a new one).


def _code_stamp() -> str | None:
    """SHA-256 of the computing code's source, or None where it is not there to read."""
    try:
        return sources_stamp((__file__, fuzzy_sets.__file__))
    except OSError:
        return None


#: The running code's stamp, taken at import.
_CODE = _code_stamp()


def surface_cache_dir() -> Path | None:
    """The surfaces' folder, the user's (``surfaces/`` in `autopilot.files.default_cache_dir`),
    or None: the cache off in this thread (`autopilot.plant.cache.settings`), or no folder to
    name (no home)."""
    # Settings exist only once that module is imported: not imported, they are the defaults.
    cache = sys.modules.get("autopilot.plant.cache")
    if cache is not None and not cache.current_settings()[0]:
        return None
    home = default_cache_dir()
    return home / "surfaces" if home is not None else None


@functools.lru_cache(maxsize=1)
def _platform_stamp() -> str:
    """SHA-256 of what the computing code runs on (see above)."""
    import platform

    import llvmlite.binding as llvm

    config = getattr(np.__config__, "CONFIG", {})
    try:
        features = llvm.get_host_cpu_features().flatten()
    except RuntimeError:        # LLVM cannot list them here: the CPU's name alone
        features = ""
    doc = {"format": SURFACE_FORMAT, "numpy": np.__version__, "machine": platform.machine(),
           "build": config.get("Build Dependencies", {}), "libc": platform.libc_ver(),
           "cpu": llvm.get_host_cpu_name(), "features": features,
           "env": {k: os.environ.get(k) for k in _KERNEL_ENV}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def surface_definition(engine: FuzzyEngine, n: int) -> str:
    """The engine's sets and rules and the grid, as the text the cache's key hashes."""
    def sets(p: Partition) -> dict[str, Any]:
        return {"labels": list(p.labels), "knots": [float(k).hex() for k in p.knots]}

    r = engine.rules
    return json.dumps({"n": n, "e": sets(engine.partition), "de": sets(engine.de_partition),
                       "output": sets(engine.output_partition),
                       "rules": {"e": list(r.e_labels), "de": list(r.de_labels),
                                 "out": list(r.out_labels),
                                 "cells": [[list(c) for c in row] for row in r.cells]}},
                      sort_keys=True)


def _surface_path(engine: FuzzyEngine, n: int, folder: str | os.PathLike | None) -> Path | None:
    """The surface's file in ``folder``, or None: no folder, one this process cannot write,
    or no source to stamp the code with."""
    if folder is None or _CODE is None:
        return None
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(folder, os.W_OK | os.X_OK):
        return None
    key = hashlib.sha256((_platform_stamp() + surface_definition(engine, n)).encode()).hexdigest()
    return folder / f"{_SURFACE_PREFIX}{_CODE[:16]}-{key[:32]}.npz"


def _read_surface(path: Path, engine: FuzzyEngine, n: int) -> NDArray[np.float64] | None:
    """The stored values, or None: no file, or one that is not this surface's (warned)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["format"][0]) != SURFACE_FORMAT:
                raise ValueError(f"format {int(z['format'][0])}, expected {SURFACE_FORMAT}")
            if str(z["definition"][()]) != surface_definition(engine, n):
                raise ValueError("another surface's sets, rules or grid")
            if str(z["code"][()]) != _CODE or str(z["platform"][()]) != _platform_stamp():
                raise ValueError("another version of the code's, or another platform's")
            values = z["values"]
        if values.dtype != np.float64 or values.shape != (n, n, len(GAINS)):
            raise ValueError(f"values: expected float64 {(n, n, len(GAINS))} but found "
                             f"{values.dtype} {values.shape}")
        chunks = _chunks(n)
        for i, j in {chunks[0], chunks[-1]}:
            if _chunk(engine, n, i, j).tobytes() != values[i:j].tobytes():
                raise ValueError(f"rows {i} to {j - 1} are not what this process computes")
    except FileNotFoundError:  # not stored yet (or just pruned by another process)
        return None
    except Exception as exc:   # noqa: BLE001 - any unreadable file is recomputed, never fatal
        warnings.warn(f"fuzzy surface cache: ignoring unreadable {path} "
                      f"({type(exc).__name__}: {exc}); recomputing", CacheWarning, stacklevel=3)
        return None
    with contextlib.suppress(OSError):        # used: the last to be pruned
        os.utime(path)
    return np.ascontiguousarray(values)       # np.load's own array: C order as stored


def _write_surface(path: Path, engine: FuzzyEngine, n: int, values: NDArray[np.float64]) -> None:
    """Store the values, then prune the folder (see above)."""
    write_npz(path, {"format": np.array([SURFACE_FORMAT]), "values": values,
                     "definition": np.array(surface_definition(engine, n)),
                     "code": np.array(_CODE), "platform": np.array(_platform_stamp())},
              what="fuzzy surface cache")
    _prune(path)


def _prune(newest: Path) -> None:
    """Keep the most recently used surfaces up to `SURFACE_CACHE_BYTES` (``newest`` always),
    and remove temporary files older than ten minutes (a writer killed mid-write)."""
    now = time.time()
    used = []
    for f in newest.parent.glob(f"{_SURFACE_PREFIX}*.npz"):
        with contextlib.suppress(OSError):     # gone already: another process pruned it
            st = f.stat()
            if f != newest:
                used.append((st.st_mtime_ns, f.name, st.st_size, f))
    for f in newest.parent.glob(f".{_SURFACE_PREFIX}*.npz"):
        with contextlib.suppress(OSError):
            if now - f.stat().st_mtime > 600:
                f.unlink()
    try:
        total = newest.stat().st_size
    except OSError:
        return
    for _, _, size, f in sorted(used, reverse=True):
        total += size
        if total > SURFACE_CACHE_BYTES:
            with contextlib.suppress(OSError):
                f.unlink()


@functools.lru_cache(maxsize=1)
def default_surface() -> FuzzySurface:
    """Table 3 on `DEFAULT_PARTITION` at `DEFAULT_GRID_POINTS`, built once a process."""
    return FuzzySurface(FuzzyEngine(load_rule_table()))


def config_engine(config: FuzzyConfig) -> FuzzyEngine:
    """The exact engine of a profile's [fuzzy] sets and rules."""
    return FuzzyEngine(config.rules, partition=config.e, de_partition=config.de,
                       output_partition=config.output)


@functools.lru_cache(maxsize=8)
def config_surface(config: FuzzyConfig) -> FuzzySurface:
    """The precomputed surface of a profile's [fuzzy] table, built once a process per table."""
    return FuzzySurface(config_engine(config), n=config.grid_points)
