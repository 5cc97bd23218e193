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
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from autopilot.controllers import fast
from autopilot.errors import ConfigError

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
    "default_surface",
    "FuzzyConfig",
    "partition_from_corners",
]

#: The seven fuzzy sets, negative big to positive big, in universe order (section 5).
LABELS: tuple[str, ...] = ("NB", "NM", "NS", "Z", "PS", "PM", "PB")
#: The three outputs of every rule, in the order of a Table 3 cell.
GAINS: tuple[str, ...] = ("Kp", "Ki", "Kd")

_CORNER = "e\\de"


@dataclass(frozen=True)
class Partition:
    """Trapezoid sets, by default the seven NB..PB, that tile the normalised universe [-1, 1]
    (Fig. 4, 5).

    Set k is 1 on its plateau ``[x[2k], x[2k+1]]`` and falls linearly to 0 across the ramps it
    shares with its neighbours, ``[x[2k-1], x[2k]]`` and ``[x[2k+1], x[2k+2]]``. Neighbouring
    sets cross at 0.5 and memberships sum to 1 everywhere. The first and the last set are open
    shoulders: 1 from their plateau to the edge of the universe (and beyond, since inputs are
    clipped).

    Parameters
    ----------
    knots : (2 m,) tuple of float
        ``x[0] = -1 < x[1] <= ... <= x[2m - 1] = 1``; plateaus may be empty (a triangle), ramps
        may not.
    labels : (m,) tuple of str
        The sets' names in universe order, m >= 2 (default `LABELS`, m = 7).
    """

    knots: tuple[float, ...]
    labels: tuple[str, ...] = LABELS

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        if len(labels) < 2 or not all(isinstance(v, str) and v for v in labels) \
                or len(set(labels)) != len(labels):
            raise ConfigError(f"Partition labels = {labels!r}: expected at least 2 distinct names")
        object.__setattr__(self, "labels", labels)
        x = tuple(float(v) for v in self.knots)
        n = 2 * len(labels)
        if len(x) != n:
            raise ConfigError(f"Partition knots: expected {n} values; found {len(x)}")
        if not all(math.isfinite(v) for v in x):
            raise ConfigError(f"Partition knots: expected finite values; found {x}")
        if x[0] != -1.0 or x[-1] != 1.0:
            raise ConfigError(
                f"Partition knots: expected the first -1 and the last 1; found {x[0]} and {x[-1]}"
            )
        for k in range(n - 1):
            # Even k: a plateau [x[k], x[k+1]] (may be empty); odd k: a ramp (must not be).
            if x[k + 1] < x[k] or (k % 2 == 1 and x[k + 1] == x[k]):
                kind = "ramp" if k % 2 else "plateau"
                raise ConfigError(
                    f"Partition knots: {kind} [{x[k]}, {x[k + 1]}] (knots {k}, {k + 1}) is "
                    "reversed or empty; expected increasing knots with non-empty ramps"
                )
        object.__setattr__(self, "knots", x)

    @property
    def size(self) -> int:
        """The number of sets, m."""
        return len(self.labels)

    @property
    def plateaus(self) -> NDArray[np.float64]:
        """(m, 2) array: ``[start, end]`` of each set's plateau."""
        return np.asarray(self.knots).reshape(self.size, 2)

    @property
    def ramps(self) -> NDArray[np.float64]:
        """(m - 1, 2) array: ``[p, q]`` of the ramp from set k (falling) to set k + 1 (rising)."""
        return np.asarray(self.knots[1:-1]).reshape(self.size - 1, 2)

    def trapezoid(self, k: int) -> tuple[float, float, float, float]:
        """Corners ``(a, b, c, d)`` of set k, as `skfuzzy.trapmf` takes them.

        The shoulders have ``a = b = -1`` (the first set) and ``c = d = 1`` (the last).
        """
        x = self.knots
        a = x[2 * k - 1] if k > 0 else -1.0
        d = x[2 * k + 2] if k < self.size - 1 else 1.0
        return (a, x[2 * k], x[2 * k + 1], d)

    def membership(self, x: ArrayLike) -> NDArray[np.float64]:
        """Membership of each set at x, clipped onto the universe.

        Parameters
        ----------
        x : (...) array_like
            Normalised values.

        Returns
        -------
        (..., m) ndarray
            ``mu[..., k]`` is the membership of ``labels[k]``.
        """
        x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
        m = self.size
        mu = np.empty(x.shape + (m,))
        for k in range(m):
            a, b, c, d = self.trapezoid(k)
            xp, fp = [], []
            if k > 0:
                xp.append(a)
                fp.append(0.0)
            xp.append(b)
            fp.append(1.0)
            if c > b:
                xp.append(c)
                fp.append(1.0)
            if k < m - 1:
                xp.append(d)
                fp.append(0.0)
            # np.interp holds the end values outside xp: that is the open shoulder of NB / PB.
            mu[..., k] = np.interp(x, xp, fp)
        return mu


#: The sets of Fig. 4 and 5 as designed here (the figures are not in the paper text): narrow
#: near zero and wider outwards, "designed around the Zero value to guarantee the control
#: sensitivity at a small deviation" (section 5). Z is 1 on |x| <= 0.05; PS on [0.15, 0.25];
#: PM on [0.40, 0.55]; PB from 0.75; ramps 0.10, 0.15 and 0.20 wide; symmetric about 0.
DEFAULT_PARTITION = Partition(
    knots=(
        -1.0, -0.75, -0.55, -0.40, -0.25, -0.15, -0.05,
        0.05, 0.15, 0.25, 0.40, 0.55, 0.75, 1.0,
    )
)  # fmt: skip


@dataclass(frozen=True)
class RuleTable:
    """The rules of Table 3: one per (e set, de set), 7 x 7 = 49 in the paper.

    Parameters
    ----------
    cells : (m_e, m_de, 3) nested tuple of str
        ``cells[i][j] = (Kp, Ki, Kd)``: the sets concluded by the rule
        "IF e is e_labels[i] AND de is de_labels[j]" (rows e, columns de, as in the paper).
    source : str
        Where the table came from, for error messages; not compared.
    e_labels, de_labels, out_labels : tuple of str
        The set names of e (rows), de (columns) and the outputs (cells); `LABELS` by default.
    """

    cells: tuple[tuple[tuple[str, str, str], ...], ...]
    source: str = field(default="<RuleTable>", compare=False)
    e_labels: tuple[str, ...] = LABELS
    de_labels: tuple[str, ...] = LABELS
    out_labels: tuple[str, ...] = LABELS

    def __post_init__(self) -> None:
        for name in ("e_labels", "de_labels", "out_labels"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        rows_, cols_ = self.e_labels, self.de_labels
        cells = tuple(tuple(tuple(cell) for cell in row) for row in self.cells)
        if len(cells) != len(rows_):
            raise ConfigError(
                f"{self.source}: expected {len(rows_)} rows (e = {' '.join(rows_)}); "
                f"found {len(cells)}"
            )
        for i, row in enumerate(cells):
            if len(row) != len(cols_):
                raise ConfigError(
                    f"{self.source}: row e={rows_[i]}: expected {len(cols_)} cells "
                    f"(de = {' '.join(cols_)}); found {len(row)}"
                )
            for j, cell in enumerate(row):
                _check_cell(cell, f"{self.source}: row e={rows_[i]}, column de={cols_[j]}",
                            self.out_labels)
        object.__setattr__(self, "cells", cells)

    def consequents(self) -> NDArray[np.intp]:
        """(m_e, m_de, 3) int array: set index (into `out_labels`) of (dKp, dKi, dKd) per rule."""
        index = {label: k for k, label in enumerate(self.out_labels)}
        return np.array(
            [[[index[s] for s in cell] for cell in row] for row in self.cells],
            dtype=np.intp,
        )


def _check_cell(cell: tuple[str, ...], where: str, labels: tuple[str, ...] = LABELS) -> None:
    text = ",".join(cell)
    if len(cell) != len(GAINS):
        raise ConfigError(
            f"{where}: cell '{text}' must be 'Kp,Ki,Kd' (three labels separated by commas)"
        )
    for label in cell:
        if label not in labels:
            raise ConfigError(
                f"{where}: cell '{text}' has unknown label '{label}'; "
                f"expected one of {' '.join(labels)}"
            )


def parse_rule_table(
    text: str,
    *,
    source: str = "<string>",
    e_labels: tuple[str, ...] = LABELS,
    de_labels: tuple[str, ...] = LABELS,
    out_labels: tuple[str, ...] = LABELS,
) -> RuleTable:
    """Parse a rule table laid out like the paper's Table 3.

    The layout (see ``autopilot/data/table3.txt``): a header ``e\\de NB NM NS Z PS PM PB``
    (the de sets), then one row ``<e label> <cell> x m_de`` per e set, in order, each cell
    ``Kp,Ki,Kd`` (output sets) without spaces. ``#`` starts a comment; blank lines are ignored.

    Parameters
    ----------
    text : str
        The file's contents.
    source : str
        Name used in error messages (the file path).
    e_labels, de_labels, out_labels : tuple of str
        The set names the rows, the columns and the cells must use (default `LABELS`).

    Returns
    -------
    RuleTable

    Raises
    ------
    ConfigError
        The message names the source, the line and, for a cell, the row and column.
    """
    cols_text = " ".join(de_labels)
    lines = [
        (n, line.split("#", 1)[0].split()) for n, line in enumerate(text.splitlines(), start=1)
    ]
    lines = [(n, tokens) for n, tokens in lines if tokens]
    if not lines:
        raise ConfigError(f"{source}: no table found; expected a header '{_CORNER} {cols_text}'")
    n, header = lines[0]
    if header != [_CORNER, *de_labels]:
        raise ConfigError(
            f"{source}, line {n}: header must be '{_CORNER} {cols_text}'; "
            f"found '{' '.join(header)}'"
        )
    rows = lines[1:]
    if len(rows) != len(e_labels):
        raise ConfigError(
            f"{source}: expected {len(e_labels)} rows (e = {' '.join(e_labels)}); "
            f"found {len(rows)}"
        )
    cells = []
    for i, (n, tokens) in enumerate(rows):
        if tokens[0] != e_labels[i]:
            raise ConfigError(
                f"{source}, line {n}: row {i + 1} must be e={e_labels[i]}; found '{tokens[0]}'"
            )
        if len(tokens) != 1 + len(de_labels):
            raise ConfigError(
                f"{source}, line {n}, row e={e_labels[i]}: expected {len(de_labels)} cells "
                f"(de = {cols_text}); found {len(tokens) - 1}"
            )
        row = []
        for j, token in enumerate(tokens[1:]):
            cell = tuple(token.split(","))
            _check_cell(cell, f"{source}, line {n}, row e={e_labels[i]}, column de={de_labels[j]}",
                        out_labels)
            row.append(cell)
        cells.append(tuple(row))
    return RuleTable(cells=tuple(cells), source=source, e_labels=tuple(e_labels),
                     de_labels=tuple(de_labels), out_labels=tuple(out_labels))


def load_rule_table(path: str | Path | None = None, **labels: tuple[str, ...]) -> RuleTable:
    """Read a rule table file; by default the package's ``data/table3.txt`` (Table 3).

    Parameters
    ----------
    path : str or Path, optional
        A file in the layout `parse_rule_table` describes.
    **labels
        ``e_labels``, ``de_labels``, ``out_labels`` as `parse_rule_table` takes them.

    Raises
    ------
    ConfigError
        The file is missing or malformed; the message names the file.
    """
    if path is None:
        resource = resources.files("autopilot").joinpath("data/table3.txt")
        return parse_rule_table(resource.read_text(encoding="utf-8"), source=str(resource),
                                **labels)
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the rule table ({exc})") from None
    return parse_rule_table(text, source=str(path), **labels)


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


#: Grid points per axis of the default surface: step 0.005 on [-1, 1], so every knot of
#: `DEFAULT_PARTITION` (multiples of 0.05) is a grid line.
DEFAULT_GRID_POINTS = 401
#: Bound on |surface - exact engine| for the default partition, Table 3 and
#: `DEFAULT_GRID_POINTS`: the largest error found on 8 x 8 points inside every grid cell is
#: 0.0137 (dKd; 0.0079 for dKp and dKi), about 0.8 % of the output span; tested on random
#: inputs. A gain K0 + s dK is then within 0.015 s of the exact engine's.
SURFACE_ERROR_BOUND = 0.015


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

    def __init__(self, engine: FuzzyEngine, *, n: int = DEFAULT_GRID_POINTS) -> None:
        if not isinstance(n, int) or isinstance(n, bool) or n < 2:
            raise ConfigError(f"FuzzySurface n = {n!r}; expected an int >= 2")
        self.engine = engine
        self.n = n
        self.h = 2.0 / (n - 1)
        x = np.linspace(-1.0, 1.0, n)
        values = np.empty((n, n, len(GAINS)))
        # Chunks of about 4096 nodes keep the intermediates in cache (measured fastest).
        rows = max(1, 4096 // n)
        for i in range(0, n, rows):
            values[i : i + rows] = engine.evaluate(x[i : i + rows, None], x[None, :])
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


@functools.lru_cache(maxsize=1)
def default_surface() -> FuzzySurface:
    """Table 3 on `DEFAULT_PARTITION` at `DEFAULT_GRID_POINTS`, built once a process."""
    return FuzzySurface(FuzzyEngine(load_rule_table()))


def _show(values) -> str:
    """A TOML-like list as a user wrote it (ints as ints), for messages."""
    return "[" + ", ".join(f"{v:g}" if isinstance(v, float) else repr(v) for v in values) + "]"


def partition_from_corners(sets: object, corners: object, *, where: str) -> Partition:
    """The `Partition` of named trapezoids ``(a, b, c, d)``, checked as a profile gives them.

    The sets must tile the universe [-1, 1] as `Partition` does: the first starts as an open
    shoulder at -1 (``a = b = -1``), the last ends as one at 1 (``c = d = 1``), each corner
    list is ordered, and each set rises over its left neighbour's falling ramp (``a, b`` of
    set k + 1 are ``c, d`` of set k), so memberships sum to 1 with no gap, and only
    neighbours overlap, in order.

    Parameters
    ----------
    sets : list of str
        The set names, in universe order (at least 2, distinct; no spaces, commas or '#':
        they are the tokens of the rules file).
    corners : list of (4,) list of float
        ``[a, b, c, d]`` of each set, as `skfuzzy.trapmf` takes them.
    where : str
        ``"<profile>: fuzzy.e"``: the prefix of every message (file and table).

    Raises
    ------
    ConfigError
        One line naming ``where``, the key (``.sets`` or ``.corners[k]``), the value and what
        was expected.
    """
    if (not isinstance(sets, (list, tuple)) or len(sets) < 2
            or not all(isinstance(v, str) for v in sets)):
        raise ConfigError(f"{where}.sets = {sets!r}: expected a list of at least 2 set names")
    for v in sets:
        if not v or any(ch.isspace() or ch in ",#" for ch in v) or v == _CORNER:
            raise ConfigError(f"{where}.sets = {list(sets)!r}: set name {v!r}: expected a name "
                              "without spaces, commas or '#' (the rules file's cells are "
                              "'Kp,Ki,Kd')")
    if len(set(sets)) != len(sets):
        dup = next(v for v in sets if list(sets).count(v) > 1)
        raise ConfigError(f"{where}.sets = {list(sets)!r}: {dup!r} appears twice; expected "
                          "distinct names")
    m = len(sets)
    if not isinstance(corners, (list, tuple)) or len(corners) != m:
        raise ConfigError(f"{where}.corners = {corners!r}: expected {m} lists [a, b, c, d], one "
                          f"per set of {where}.sets ({' '.join(sets)})")
    x: list[tuple[float, float, float, float]] = []
    for k, c in enumerate(corners):
        key = f"{where}.corners[{k}]"
        if (not isinstance(c, (list, tuple)) or len(c) != 4
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c)
                or not all(math.isfinite(v) for v in c)):
            raise ConfigError(f"{key} = {c!r}: expected 4 finite numbers [a, b, c, d] "
                              f"(set {sets[k]})")
        a, b, cc, d = (float(v) for v in c)
        if not a <= b <= cc <= d:
            raise ConfigError(f"{key} = {_show(c)}: expected ordered corners a <= b <= c <= d "
                              f"(set {sets[k]})")
        x.append((a, b, cc, d))
    if x[0][:2] != (-1.0, -1.0):
        raise ConfigError(f"{where}.corners[0] = {_show(corners[0])}: expected the first set "
                          f"({sets[0]}) to start at the edge of the universe, a = b = -1 (an "
                          "open shoulder: the sets must cover [-1, 1])")
    if x[-1][2:] != (1.0, 1.0):
        raise ConfigError(f"{where}.corners[{m - 1}] = {_show(corners[-1])}: expected the last "
                          f"set ({sets[-1]}) to end at the edge of the universe, c = d = 1 (an "
                          "open shoulder: the sets must cover [-1, 1])")
    for k in range(m - 1):
        (_, b0, c0, d0), (a1, b1, _, _) = x[k], x[k + 1]
        key = f"{where}.corners[{k + 1}]"
        expected = (f"expected {sets[k + 1]} to rise over {sets[k]}'s falling ramp, a, b = "
                    f"{c0:g}, {d0:g}")
        if c0 == d0:
            raise ConfigError(f"{where}.corners[{k}] = {_show(corners[k])}: {sets[k]} drops from "
                              f"1 to 0 at {c0:g}; expected a falling ramp c < d that "
                              f"{sets[k + 1]} rises over")
        if a1 < b0:
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: overlap out of order: "
                              f"{sets[k + 1]} starts at {a1:g}, before {sets[k]}'s plateau "
                              f"starts at {b0:g}; expected the sets in universe order, each "
                              f"overlapping only its neighbours ({expected})")
        if a1 >= d0:
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: a gap between {sets[k]} and "
                              f"{sets[k + 1]}: {sets[k]} is 0 from {d0:g}, {sets[k + 1]} rises "
                              f"from {a1:g}; {expected}")
        if (a1, b1) != (c0, d0):
            kind = ("overlap out of order" if a1 < c0 or b1 < d0 else "a gap")
            raise ConfigError(f"{key} = {_show(corners[k + 1])}: {kind} between {sets[k]} and "
                              f"{sets[k + 1]}: the ramps [{c0:g}, {d0:g}] and [{a1:g}, {b1:g}] "
                              f"differ, so the memberships would not sum to 1; {expected}")
    knots = tuple(v for (_, b, c, _) in x for v in (b, c))
    return Partition(knots=knots, labels=tuple(sets))


@dataclass(frozen=True)
class FuzzyConfig:
    """The fuzzy inference an aircraft profile's ``[fuzzy]`` table gives (aircraft/*.toml).

    Parameters
    ----------
    e, de, output : Partition
        The sets of the error, of its rate and of the three gain corrections (Fig. 4, 5).
    rules : RuleTable
        Table 3 or the profile's ``fuzzy.rules`` file, in those sets' names.
    grid_points : int
        Points per axis of the precomputed surface the frame loop reads.
    rules_path : str or None
        The rules file as resolved (None: the package's Table 3); not compared.
    rules_text : str or None
        That file's contents, for the log and the caches' keys; not compared.
    """

    e: Partition = DEFAULT_PARTITION
    de: Partition = DEFAULT_PARTITION
    output: Partition = DEFAULT_PARTITION
    rules: RuleTable = field(default_factory=load_rule_table)
    grid_points: int = DEFAULT_GRID_POINTS
    rules_path: str | None = field(default=None, compare=False)
    rules_text: str | None = field(default=None, compare=False)

    def engine(self) -> FuzzyEngine:
        """The exact engine of these sets and rules."""
        return FuzzyEngine(self.rules, partition=self.e, de_partition=self.de,
                           output_partition=self.output)

    def surface(self) -> FuzzySurface:
        """The precomputed surface, built once a process per configuration."""
        return _config_surface(self)


@functools.lru_cache(maxsize=8)
def _config_surface(config: FuzzyConfig) -> FuzzySurface:
    return FuzzySurface(config.engine(), n=config.grid_points)
