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
]

#: The seven fuzzy sets, negative big to positive big, in universe order (section 5).
LABELS: tuple[str, ...] = ("NB", "NM", "NS", "Z", "PS", "PM", "PB")
#: The three outputs of every rule, in the order of a Table 3 cell.
GAINS: tuple[str, ...] = ("Kp", "Ki", "Kd")

_N_SETS = len(LABELS)
_LABEL_INDEX = {label: k for k, label in enumerate(LABELS)}
_LABELS_TEXT = " ".join(LABELS)
_CORNER = "e\\de"


@dataclass(frozen=True)
class Partition:
    """Seven trapezoid sets NB..PB that tile the normalised universe [-1, 1] (Fig. 4, 5).

    Set k is 1 on its plateau ``[x[2k], x[2k+1]]`` and falls linearly to 0 across the ramps it
    shares with its neighbours, ``[x[2k-1], x[2k]]`` and ``[x[2k+1], x[2k+2]]``. Neighbouring
    sets cross at 0.5 and memberships sum to 1 everywhere. NB and PB are open shoulders: 1 from
    their plateau to the edge of the universe (and beyond, since inputs are clipped).

    Parameters
    ----------
    knots : (14,) tuple of float
        ``x[0] = -1 < x[1] <= ... <= x[13] = 1``; plateaus may be empty (a triangle), ramps
        may not.
    """

    knots: tuple[float, ...]

    def __post_init__(self) -> None:
        x = tuple(float(v) for v in self.knots)
        n = 2 * _N_SETS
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
    def plateaus(self) -> NDArray[np.float64]:
        """(7, 2) array: ``[start, end]`` of each set's plateau."""
        return np.asarray(self.knots).reshape(_N_SETS, 2)

    @property
    def ramps(self) -> NDArray[np.float64]:
        """(6, 2) array: ``[p, q]`` of the ramp from set k (falling) to set k + 1 (rising)."""
        return np.asarray(self.knots[1:-1]).reshape(_N_SETS - 1, 2)

    def trapezoid(self, k: int) -> tuple[float, float, float, float]:
        """Corners ``(a, b, c, d)`` of set k, as `skfuzzy.trapmf` takes them.

        The shoulders have ``a = b = -1`` (NB) and ``c = d = 1`` (PB).
        """
        x = self.knots
        a = x[2 * k - 1] if k > 0 else -1.0
        d = x[2 * k + 2] if k < _N_SETS - 1 else 1.0
        return (a, x[2 * k], x[2 * k + 1], d)

    def membership(self, x: ArrayLike) -> NDArray[np.float64]:
        """Membership of each set at x, clipped onto the universe.

        Parameters
        ----------
        x : (...) array_like
            Normalised values.

        Returns
        -------
        (..., 7) ndarray
            ``mu[..., k]`` is the membership of ``LABELS[k]``.
        """
        x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
        mu = np.empty(x.shape + (_N_SETS,))
        for k in range(_N_SETS):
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
            if k < _N_SETS - 1:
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
    """The 49 rules of Table 3.

    Parameters
    ----------
    cells : (7, 7, 3) nested tuple of str
        ``cells[i][j] = (Kp, Ki, Kd)``: the sets concluded by the rule
        "IF e is LABELS[i] AND de is LABELS[j]" (rows e, columns de, as in the paper).
    source : str
        Where the table came from, for error messages; not compared.
    """

    cells: tuple[tuple[tuple[str, str, str], ...], ...]
    source: str = field(default="<RuleTable>", compare=False)

    def __post_init__(self) -> None:
        cells = tuple(tuple(tuple(cell) for cell in row) for row in self.cells)
        if len(cells) != _N_SETS:
            raise ConfigError(
                f"{self.source}: expected 7 rows (e = {_LABELS_TEXT}); found {len(cells)}"
            )
        for i, row in enumerate(cells):
            if len(row) != _N_SETS:
                raise ConfigError(
                    f"{self.source}: row e={LABELS[i]}: expected 7 cells "
                    f"(de = {_LABELS_TEXT}); found {len(row)}"
                )
            for j, cell in enumerate(row):
                _check_cell(cell, f"{self.source}: row e={LABELS[i]}, column de={LABELS[j]}")
        object.__setattr__(self, "cells", cells)

    def consequents(self) -> NDArray[np.intp]:
        """(7, 7, 3) int array: set index (into `LABELS`) of (dKp, dKi, dKd) per rule."""
        return np.array(
            [[[_LABEL_INDEX[s] for s in cell] for cell in row] for row in self.cells],
            dtype=np.intp,
        )


def _check_cell(cell: tuple[str, ...], where: str) -> None:
    text = ",".join(cell)
    if len(cell) != len(GAINS):
        raise ConfigError(
            f"{where}: cell '{text}' must be 'Kp,Ki,Kd' (three labels separated by commas)"
        )
    for label in cell:
        if label not in _LABEL_INDEX:
            raise ConfigError(
                f"{where}: cell '{text}' has unknown label '{label}'; "
                f"expected one of {_LABELS_TEXT}"
            )


def parse_rule_table(text: str, *, source: str = "<string>") -> RuleTable:
    """Parse a rule table laid out like the paper's Table 3.

    The layout (see ``autopilot/data/table3.txt``): a header ``e\\de NB NM NS Z PS PM PB``,
    then seven rows ``<e label> <cell> x 7`` in the order NB..PB, each cell ``Kp,Ki,Kd``
    without spaces. ``#`` starts a comment; blank lines are ignored.

    Parameters
    ----------
    text : str
        The file's contents.
    source : str
        Name used in error messages (the file path).

    Returns
    -------
    RuleTable

    Raises
    ------
    ConfigError
        The message names the source, the line and, for a cell, the row and column.
    """
    lines = [
        (n, line.split("#", 1)[0].split()) for n, line in enumerate(text.splitlines(), start=1)
    ]
    lines = [(n, tokens) for n, tokens in lines if tokens]
    if not lines:
        raise ConfigError(f"{source}: no table found; expected a header '{_CORNER} {_LABELS_TEXT}'")
    n, header = lines[0]
    if header != [_CORNER, *LABELS]:
        raise ConfigError(
            f"{source}, line {n}: header must be '{_CORNER} {_LABELS_TEXT}'; "
            f"found '{' '.join(header)}'"
        )
    rows = lines[1:]
    if len(rows) != _N_SETS:
        raise ConfigError(f"{source}: expected 7 rows (e = {_LABELS_TEXT}); found {len(rows)}")
    cells = []
    for i, (n, tokens) in enumerate(rows):
        if tokens[0] != LABELS[i]:
            raise ConfigError(
                f"{source}, line {n}: row {i + 1} must be e={LABELS[i]}; found '{tokens[0]}'"
            )
        if len(tokens) != 1 + _N_SETS:
            raise ConfigError(
                f"{source}, line {n}, row e={LABELS[i]}: expected 7 cells "
                f"(de = {_LABELS_TEXT}); found {len(tokens) - 1}"
            )
        row = []
        for j, token in enumerate(tokens[1:]):
            cell = tuple(token.split(","))
            _check_cell(cell, f"{source}, line {n}, row e={LABELS[i]}, column de={LABELS[j]}")
            row.append(cell)
        cells.append(tuple(row))
    return RuleTable(cells=tuple(cells), source=source)


def load_rule_table(path: str | Path | None = None) -> RuleTable:
    """Read a rule table file; by default the package's ``data/table3.txt`` (Table 3).

    Parameters
    ----------
    path : str or Path, optional
        A file in the layout `parse_rule_table` describes.

    Raises
    ------
    ConfigError
        The file is missing or malformed; the message names the file.
    """
    if path is None:
        resource = resources.files("autopilot").joinpath("data/table3.txt")
        return parse_rule_table(resource.read_text(encoding="utf-8"), source=str(resource))
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the rule table ({exc})") from None
    return parse_rule_table(text, source=str(path))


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
        Input sets of e and de (Fig. 4).
    output_partition : Partition, optional
        Output sets of dKp, dKi, dKd (Fig. 5); the input sets by default.
    """

    def __init__(
        self,
        rules: RuleTable,
        *,
        partition: Partition = DEFAULT_PARTITION,
        output_partition: Partition | None = None,
    ) -> None:
        if not isinstance(rules, RuleTable):
            raise ConfigError(f"FuzzyEngine rules = {rules!r}; expected a RuleTable")
        for name, sets in (("partition", partition), ("output_partition", output_partition)):
            if not isinstance(sets, Partition) and (sets is not None or name == "partition"):
                raise ConfigError(f"FuzzyEngine {name} = {sets!r}; expected a Partition")
        self.rules = rules
        self.partition = partition
        self.output_partition = partition if output_partition is None else output_partition
        cons = rules.consequents().reshape(_N_SETS * _N_SETS, len(GAINS))
        # Per output: rule order sorted by concluded set, so that one reduceat takes the max
        # strength of each set's rules.
        self._groups = []
        for o in range(len(GAINS)):
            order = np.argsort(cons[:, o], kind="stable")
            sets, starts = np.unique(cons[order, o], return_index=True)
            self._groups.append((order, sets, starts))
        self._coefficients = _centroid_coefficients(self.output_partition)
        single = _centroid_kernel(np.eye(_N_SETS), self._coefficients)
        #: Centroids of NB and of PB fired alone and fully: the bounds of every output for
        #: sets like the default ones (whose PB centroid lies on the PB plateau).
        self.output_range: tuple[float, float] = (float(single[0]), float(single[-1]))

    def strengths(self, e: ArrayLike, de: ArrayLike) -> NDArray[np.float64]:
        """Clip level of every output set.

        Parameters
        ----------
        e, de : (...) array_like
            Normalised error and error rate (broadcast together; clipped onto [-1, 1]).

        Returns
        -------
        (..., 3, 7) ndarray
            ``W[..., o, k]``: the max strength of the rules concluding ``LABELS[k]`` for
            output ``GAINS[o]``; 0 when no rule fires it.
        """
        W, shape = self._strengths(e, de)
        return np.moveaxis(W, -1, 0).reshape(shape + (len(GAINS), _N_SETS))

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
        """Clip levels as a (3, 7, M) array (inputs last: contiguous for the ufuncs)."""
        e, de = np.broadcast_arrays(np.asarray(e, dtype=float), np.asarray(de, dtype=float))
        for name, x in (("e", e), ("de", de)):
            bad = np.isnan(x)
            if bad.any():
                raise ConfigError(
                    f"FuzzyEngine: {name} has {int(bad.sum())} NaN value(s); expected numbers "
                    "(values beyond [-1, 1] are clipped)"
                )
        mu_e = self.partition.membership(e.reshape(-1)).T
        mu_de = self.partition.membership(de.reshape(-1)).T
        # AND = min (rule strengths, rows e-major like Table 3).
        w = np.minimum(mu_e[:, None, :], mu_de[None, :, :]).reshape(_N_SETS * _N_SETS, -1)
        W = np.zeros((len(GAINS), _N_SETS, w.shape[1]))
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
    W : (..., 7) array_like
        Clip level of each output set, in [0, 1], not all zero.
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
    if W.ndim == 0 or W.shape[-1] != _N_SETS:
        raise ConfigError(f"aggregated_centroid: W has shape {W.shape}; expected (..., 7)")
    flat = W.reshape(-1, _N_SETS)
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
    """`aggregated_centroid` for (7, M) clip levels (inputs last: contiguous ufuncs) -> (M,)."""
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
